"""``fjsac-identify``: fit the arm's uncertain parameters to a logged closed-loop run.

Replays the logged run through the simulator (same gains, path, reference
model) and fits the named parameters by Levenberg–Marquardt on JAX's
forward-mode Jacobian (:mod:`fjsac_jax.identify`), or by CMA-ES on the same
residual (``--method cmaes``). Writes a plant file of the fitted arm, the
estimates with standard errors and correlations, a report and a figure.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from fjsac_jax.params import add_plant_option, plant_from_option
from fjsac_jax.paths import add_path_option

from .common import jsonable, log, run_cli, versions

#: Parameters fitted unless ``--fit`` names others.
DEFAULT_FIT = ["k1", "k2", "payload"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-identify``."""
    from fjsac_jax.identify import FIT_PARAMETERS

    p = argparse.ArgumentParser(
        prog="fjsac-identify",
        description="Identify your arm from a logged run under known gains: replay it in closed loop through the "
        "simulator and fit the named parameters (Levenberg-Marquardt on JAX's Jacobian), with standard errors.",
    )
    p.add_argument("--log", required=True, metavar="FILE.csv",
                   help="the logged run: a header row, a column t [s] from 0 strictly increasing (at most 1 kHz), and "
                   "any of x, y [m], q1, q2, qm1, qm2 [rad], tau1, tau2 [N·m]")
    p.add_argument("--gains", help="the gains the run used (JSON; default: the paper's for --controller)")
    p.add_argument("--controller", choices=("DSAC", "DMSAC"), default="DSAC")
    add_path_option(p)
    p.add_argument("--beta", type=float, default=0.0, help="reference-model velocity feed-in of the run")
    add_plant_option(p)
    p.add_argument("--fit", nargs="+", default=DEFAULT_FIT, metavar="NAME",
                   help=f"parameters to fit (default {' '.join(DEFAULT_FIT)}): {', '.join(FIT_PARAMETERS)}; "
                   "stiffness in N·m/rad and payload in kg, inertias and masses as factors on the --plant values")
    p.add_argument("--method", choices=("lm", "cmaes"), default="lm",
                   help="'lm' (default): Levenberg-Marquardt on the forward-mode Jacobian over windows growing "
                   "to the whole log; 'cmaes': pycma on the same residual (needs the compare extra)")
    p.add_argument("--start", choices=("auto", "plant"), default="auto",
                   help="'auto' (default): start from a linear least-squares fit of the equations of motion to the "
                   "smoothed log (needs qm1, qm2, tau1, tau2 and q1, q2 or x, y; then one fit to the whole log), "
                   "else from the --plant values with windows growing to the whole log; 'plant': always the latter")
    p.add_argument("--budget-seconds", type=float, default=300.0, help="CMA-ES time budget (default 300 s)")
    p.add_argument("--seed", type=int, default=0, help="CMA-ES seed")
    p.add_argument("--out", default="results/identify", help="output folder (default results/identify)")
    return p


def _inputs(args: argparse.Namespace):
    """Everything the fit needs, read and checked before anything is written."""
    import fjsac_jax as fj
    from fjsac_jax.identify import check_fit_names
    from fjsac_jax.logs import load_log

    names = check_fit_names(args.fit)
    base = plant_from_option(args.plant)
    if args.gains:
        gains, controller = fj.load_gains(args.gains)
        if controller != args.controller:
            raise ValueError(f"{args.gains} holds {controller} gains, not --controller {args.controller}")
    else:
        gains = fj.paper_gains(args.controller)
    run_log = load_log(args.log)
    trajectory = fj.path_from_option(args.path, float(run_log.t[-1]), base)
    if args.method == "cmaes" and not args.budget_seconds > 0:
        raise ValueError(f"--budget-seconds must be > 0, got {args.budget_seconds}")
    return names, base, gains, run_log, trajectory


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Fit, then write plant.json, identification.json / .md and fit.png."""
    import fjsac_jax as fj
    from fjsac_jax.gains import write_json_atomic
    from fjsac_jax.identify import make_problem, plant_with, start_values

    t_start = time.perf_counter()
    names, base, gains, run_log, trajectory = _inputs(args)
    log(f"{run_log.source}: {len(run_log.t)} samples over {run_log.t[-1]:g} s of {', '.join(run_log.columns)}; "
        f"fitting {', '.join(names)} by {'Levenberg-Marquardt' if args.method == 'lm' else 'CMA-ES'}")
    problem = make_problem(base, names, run_log, gains, args.controller, trajectory, args.beta)
    start = start_values(base, names)
    from fjsac_jax.identify import WINDOWS, EquationErrorStart, equation_error_start

    if args.start == "auto":
        first = equation_error_start(base, names, run_log, start)
        if first.used:
            log("equation-error start (" + first.reason + "): " +
                ", ".join(f"{n} {v:.5g}" for n, v in zip(names, first.values, strict=True)))
        else:
            log(f"no equation-error start ({first.reason}); starting from the --plant values")
    else:
        first = EquationErrorStart(start, False, "--start plant", 0.0)
    # From the equation-error estimate one fit to the whole log converges (measured on logs of arms far from
    # the start); from the plant values the log is taken in growing windows.
    windows = () if first.used else WINDOWS
    if args.method == "lm":
        from fjsac_jax.identify import fit

        result = fit(problem, first.values, windows=windows, progress=log)
        history = [{"seconds": None, "values": s["values"], "window_end_s": s["window_end_s"]}
                   for s in result.stages]
    else:
        result, history = _fit_cmaes(problem, first.values, args.budget_seconds, args.seed)
    fitted = fj.validate_plant(fj.PlantParams(*(np.asarray(a) for a in plant_with(base, names, result.values))))
    report = _report_dict(args, names, base, fitted, start, result, history, run_log,
                          time.perf_counter() - t_start)
    report["equation_error_start"] = {"used": first.used, "how": first.reason, "seconds": first.seconds,
                                      "values": dict(zip(names, np.asarray(first.values, float).tolist(),
                                                         strict=True))}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fj.save_plant(out / "plant.json", fitted)
    write_json_atomic(out / "identification.json", jsonable(report))
    _markdown(out / "identification.md", report)
    _figure(out / "fit.png", problem, start, result.values, run_log)
    for name in result.undetermined:
        log(f"warning: the log does not determine {name} (standard error {report['estimates'][name]['std_error']:.3g}"
            f" against a value of {report['estimates'][name]['value']:.4g}); keep it uncertain when you tune")
    return report


def _fit_cmaes(problem, start: np.ndarray, budget: float, seed: int):
    """CMA-ES on the whole-log cost in the fit's coordinates (each generation one vmapped batch)."""
    try:
        import cma
    except ImportError:
        raise ValueError("--method cmaes needs pycma: pip install 'fjsac-jax[compare]' (or pip install cma)") from None
    from fjsac_jax.identify import from_internal, to_internal

    t0 = time.perf_counter()
    names, replay = problem.names, problem.replay
    u0 = to_internal(names, start)
    sim0, _ = (np.asarray(a) for a in problem.columns(u0))
    noise = np.sqrt(np.mean((sim0 - replay.measured) ** 2, axis=0))  # re-estimated as the fit improves
    lower = [0.0 if n == "payload" else -np.inf for n in names]
    es = cma.CMAEvolutionStrategy(u0, 0.3, {"bounds": [lower, [np.inf] * len(names)], "seed": seed + 1,
                                            "verbose": -9})
    best_u, best_cost, history, generation = u0, math.inf, [], 0
    while time.perf_counter() - t0 < budget and not es.stop():
        pop = np.asarray(es.ask(), float)
        sims, diverged = (np.asarray(a) for a in problem.batch_columns(pop))
        costs = np.sum(((sims - replay.measured[None]) / noise) ** 2, axis=(1, 2))
        costs = np.where(diverged | ~np.isfinite(costs), 1e30, costs)
        es.tell(list(pop), costs.tolist())
        i = int(np.argmin(costs))
        if costs[i] < best_cost:
            best_u, best_cost = pop[i], float(costs[i])
        generation += 1
        if generation % 5 == 0:
            sim_b, _ = (np.asarray(a) for a in problem.columns(best_u))
            noise = np.maximum(np.sqrt(np.mean((sim_b - replay.measured) ** 2, axis=0)), 1e-12)
            best_cost = float(np.sum(((sim_b - replay.measured) / noise) ** 2))
        history.append({"seconds": time.perf_counter() - t0, "generation": generation,
                        "values": np.asarray(from_internal(names, best_u)).tolist()})
    # Standard errors at CMA-ES's point from the same Jacobian (one forward-mode pass).
    from fjsac_jax.identify import fit

    result = fit(problem, np.asarray(from_internal(names, best_u)), windows=(), max_iterations=0)
    return result._replace(seconds=time.perf_counter() - t0, iterations=generation), history


def _report_dict(args, names, base, fitted, start, result, history, run_log, seconds: float) -> dict[str, Any]:
    import fjsac_jax as fj
    from fjsac_jax.identify import FIT_PARAMETERS

    estimates = {}
    for i, name in enumerate(names):
        _, unit = FIT_PARAMETERS[name]
        physical = _physical(name, base)
        estimates[name] = {"value": float(result.values[i]), "std_error": float(result.std_errors[i]), "unit": unit,
                           "start": float(start[i]),
                           # Factors refer to the --plant value: these are the physical ones.
                           "physical_value": None if physical is None else float(result.values[i] * physical[0]),
                           "physical_std_error": None if physical is None else float(result.std_errors[i] *
                                                                                     physical[0]),
                           "physical_unit": None if physical is None else physical[1],
                           "determined": name not in result.undetermined}
    return {"log": run_log.source, "samples": len(run_log.t), "duration_s": float(run_log.t[-1]),
            "columns": list(run_log.columns), "method": args.method, "fit": names, "estimates": estimates,
            "correlation": result.correlation.tolist(), "noise": result.noise, "residual_rms": result.residual_rms,
            "undetermined": result.undetermined, "condition_number": result.condition,
            "iterations": result.iterations, "fit_seconds": result.seconds, "seconds": seconds,
            "stages": result.stages, "history": history, "seed": args.seed if args.method == "cmaes" else None,
            "start_plant": {"file": args.plant, "values": fj.plant_to_dict(base)},
            "fitted_plant": fj.plant_to_dict(fitted), "gains": args.gains or "paper", "controller": args.controller,
            "path": args.path, "beta": args.beta, "versions": versions()}


def _physical(name: str, base) -> tuple[float, str] | None:
    """For a factor parameter, the --plant value it multiplies and its unit."""
    if name == "motor_inertia":
        return float(np.sqrt(np.prod(np.asarray(base.motor_inertias)))), "kg·m²"
    if name in ("motor_inertia1", "motor_inertia2"):
        return float(np.asarray(base.motor_inertias)[int(name[-1]) - 1]), "kg·m²"
    if name in ("link_mass1", "link_mass2"):
        return float(np.asarray(base.link_masses)[int(name[-1]) - 1]), "kg"
    return None


def _markdown(path: Path, report: dict[str, Any]) -> None:
    from fjsac_jax.identify import FIT_PARAMETERS

    lines = [f"# Identification from {report['log']}", "",
             f"{report['samples']} samples over {report['duration_s']:g} s of {', '.join(report['columns'])}, "
             f"replayed in closed loop ({report['controller']}, gains {report['gains']}, path {report['path']}, "
             f"β = {report['beta']:g}); method {report['method']}, {report['iterations']} "
             f"{'Jacobian evaluations' if report['method'] == 'lm' else 'generations'}, {report['seconds']:.1f} s "
             "in all.", ""]
    first = report["equation_error_start"]
    lines += [f"Started from a linear least-squares fit of the equations of motion to the smoothed log "
              f"({first['how']}, {first['seconds']:.1f} s), then fitted to the whole log." if first["used"] else
              f"Started from the --plant values ({first['how']}), the log taken in windows growing to the whole run.",
              "", "| parameter | --plant value | equation-error estimate | estimate | standard error | unit | "
              "determined by the log |", "|---|---|---|---|---|---|---|"]
    for name, e in report["estimates"].items():
        ee = f"{first['values'][name]:.5g}" if first["used"] else "—"
        lines.append(f"| {name} ({FIT_PARAMETERS[name][0]}) | {e['start']:.5g} | {ee} | {e['value']:.5g} | "
                     f"{e['std_error']:.3g} | {e['unit']} | {'yes' if e['determined'] else '**no**'} |")
    if report["undetermined"]:
        lines += ["", f"**Not determined by this log:** {', '.join(report['undetermined'])} (standard error above "
                  "the value, or a near-singular Jacobian). Keep them uncertain when you tune "
                  "(`fjsac-tune --uncertain-from identification.json` does)."]
    names = list(report["estimates"])
    lines += ["", "## Correlation of the estimates", "", "| | " + " | ".join(names) + " |",
              "|---|" + "---|" * len(names)]
    for name, row in zip(names, report["correlation"], strict=True):
        lines.append(f"| {name} | " + " | ".join(f"{v:+.2f}" for v in row) + " |")
    lines += ["", "## Residuals", "", "| column | estimated noise | residual RMS |", "|---|---|---|"]
    from fjsac_jax.logs import LOG_COLUMNS

    for column, rms in report["residual_rms"].items():
        unit = LOG_COLUMNS[column][1]
        lines.append(f"| {column} | {report['noise'][column]:.3g} {unit} | {rms:.3g} {unit} |")
    lines += ["", "The fitted arm is in `plant.json` (`--plant plant.json` in every command)."]
    path.write_text("\n".join(lines) + "\n")


def _figure(path: Path, problem, start: np.ndarray, values: np.ndarray, run_log) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fjsac_jax.identify import to_internal
    from fjsac_jax.logs import LOG_COLUMNS
    from tuning.plots import save_figure

    names, replay = problem.names, problem.replay
    sims = {label: np.asarray(problem.columns(to_internal(names, v))[0]) for label, v in
            (("starting model", start), ("fitted", values))}
    cols = replay.columns
    fig, axes = plt.subplots(len(cols), 1, figsize=(11, 2.1 * len(cols) + 0.8), sharex=True, squeeze=False)
    for i, c in enumerate(cols):
        ax = axes[i, 0]
        ax.plot(replay.t, replay.measured[:, i], ".", ms=1.5, color="0.5", label="measured")
        ax.plot(replay.t, sims["starting model"][:, i], "C0-", lw=0.9, label="starting model")
        ax.plot(replay.t, sims["fitted"][:, i], "C3-", lw=1.0, label="fitted")
        what, unit, _ = LOG_COLUMNS[c]
        ax.set_ylabel(f"{c} [{unit}]")
        ax.set_title(what, fontsize=9)
        if i == 0:
            ax.legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    return run_cli("fjsac-identify", build_parser(), run, argv, show="identification.md")


if __name__ == "__main__":
    raise SystemExit(main())
