"""``fjsac-identify``: fit the arm's uncertain parameters to a logged run.

Identify your arm from a logged run: fit the named parameters (default k1, k2, payload, and the
transmission's stiffening, damping and bearing friction where the log supports them) by multiple
shooting on the logged signals, with standard errors that hold for a real loop's log, check the
stated loop by replaying it, and analyse the residuals.

By default the fit is multiple shooting on the link side (:mod:`fjsac_jax.shooting`):
the logged motor angles drive the links, so the noise, disturbances and torque
limits of the loop the arm ran cannot bias it, and its standard errors come from
the windows as independent clusters. ``--method replay`` fits the closed-loop replay instead
(:mod:`fjsac_jax.identify`; right for an ideal loop, biased by noise in the loop),
``--method cmaes`` the same replay by CMA-ES. Beside the fit, the closed loop
(the gains, the path and the loop flags) is replayed on the fitted arm as a check
of the stated loop (``--delay auto`` picks the delay by it), and the residuals
are analysed for whiteness and correlation with the torque. Writes a plant file,
the estimates with standard errors, a report and two figures.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from .common import command_parser, help_text, jsonable, log, run_cli, versions
from .flags import add_path_option, add_plant_option, plant_from_option

#: Parameters fitted unless ``--fit`` names others.
DEFAULT_FIT = ["k1", "k2", "payload"]
#: The §1b terms the default fit tests per joint on the link side (by multiple shooting on the link
#: equations), then at the motor (the motor equation by instrumental variables, the desired path's motor
#: rates the instrument: the whole arm driven by the logged torques took a disturbance for friction). The
#: motor's viscous friction is not among them: on a 100 Hz log of a 500 Hz loop it trades off against the
#: interpolated torque and the K_v loop (docs/identification.md), so it is fitted only when named.
LINK_TERMS = ("stiffness_cubic", "joint_damping", "link_viscous")
MOTOR_TERMS = ("motor_coulomb",)
#: A fit whose cluster-robust standard errors exceed the white-residual ones by this factor says so.
COLOURED = 3.0
#: Fewer windows than this make the cluster-robust standard errors rough; the report says so.
FEW_WINDOWS = 10


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-identify``."""
    from ..identify import FIT_PARAMETERS
    from ..selection import Z_KEEP, Z_KEEP_MOTOR
    from ..shooting import WINDOW_S

    p = command_parser("fjsac-identify", help_text(__doc__), out="results/identify")
    p.add_argument("--log", required=True, metavar="FILE.csv",
                   help="the logged run: a header row, a column t [s] from 0 strictly increasing (at most 1 kHz), and "
                   "any of x, y [m], q1, q2, qm1, qm2 [rad], tau1, tau2 [N·m] (the torques the motors received)")
    p.add_argument("--gains", help="the gains the run used (JSON; default: the paper's for --controller)")
    p.add_argument("--controller", choices=("DSAC", "DMSAC"), default="DSAC")
    add_path_option(p)
    p.add_argument("--beta", type=float, default=0.0, help="reference-model velocity feed-in of the run")
    add_plant_option(p)
    p.add_argument("--fit", nargs="+", default=None, metavar="NAME",
                   help=f"parameters to fit (default {' '.join(DEFAULT_FIT)}, then the transmission's terms the log "
                   f"supports, see --select): {', '.join(FIT_PARAMETERS)}; stiffness in N·m/rad and payload in kg, "
                   "inertias and masses as factors on the --plant values, the transmission's terms (SPEC §1b) in "
                   "their units; a bare loss name ties both joints")
    p.add_argument("--select", choices=("auto", "link", "all", "none"), default="auto",
                   help="'auto' (default): without --fit, also test the transmission's terms per joint and keep "
                   f"those whose estimate is at least {Z_KEEP:g} standard errors above 0 (backward "
                   "selection; the statistics are in the report): the link side's (stiffness_cubic, joint_damping, "
                   "link_viscous) by multiple shooting, then the motors' Coulomb friction from the motor equation "
                   f"with the desired path's motor rates as the instrument, kept from {Z_KEEP_MOTOR:g} (so a "
                   "disturbance at the motors is not taken for friction); 'link': the link side's only; 'all': "
                   "the same as 'auto'; 'none': fit "
                   "exactly the --fit names")
    p.add_argument("--method", choices=("auto", "shooting", "replay", "cmaes"), default="auto",
                   help="'shooting': multiple shooting, the logged motor angles driving the links (the motor "
                   "inertias need the whole arm, driven by the logged torques); 'replay': Levenberg-Marquardt on the "
                   "closed-loop replay of the whole log (consistent only for a loop without noise or disturbances, "
                   "and then the more precise); 'auto' (default): shooting, then the replay from its estimate where "
                   "the replay explains the log down to its sensor noise; 'cmaes': pycma on the replay (needs the "
                   "compare extra)")
    p.add_argument("--window", type=float, default=WINDOW_S, metavar="S",
                   help=f"shooting window [s] (default {WINDOW_S:g})")
    p.add_argument("--start", choices=("auto", "plant"), default="auto",
                   help="'auto' (default): start from a linear least-squares fit of the equations of motion to the "
                   "smoothed log (needs qm1, qm2, tau1, tau2 and q1, q2 or x, y), else from the --plant values; "
                   "'plant': always the latter (the replay then takes the log in windows growing to the whole run)")
    g = p.add_argument_group("the loop the arm ran (for the closed-loop replay; default: the ideal loop of SPEC §6)")
    g.add_argument("--control-rate", type=float, metavar="HZ",
                   help="the controller ran at HZ with a zero-order hold (1/HZ a whole number of 1 ms steps)")
    g.add_argument("--delay", default="0", metavar="N|auto",
                   help="its measurement delay in control periods, or 'auto': try 0-4 and keep the one whose "
                   "replay fits the log best (default 0)")
    g.add_argument("--torque-limit", metavar="L or L1,L2", help="the motors clipped |τ_i| at L_i [N·m]")
    g.add_argument("--log-start", type=float, default=0.0, metavar="T",
                   help="where on the run the log's first sample sits [s] (a log cut from a run that started at "
                   "rest on the path at 0; default 0)")
    p.add_argument("--budget-seconds", type=float, default=300.0, help="CMA-ES time budget (default 300 s)")
    p.add_argument("--seed", type=int, default=0, help="CMA-ES seed")
    return p


def _replay_loop(args: argparse.Namespace, dt: float = 1e-3):
    """The loop flags as a :class:`~fjsac_jax.LoopSpec` (the delay 0 for 'auto'), and whether the delay is 'auto'."""
    from .flags import loop_from_args

    auto = args.delay == "auto"
    try:
        delay = 0 if auto else int(args.delay)
    except ValueError:
        raise ValueError(f"--delay must be a whole number of control periods >= 0 or 'auto', got {args.delay!r}") \
            from None
    flags = argparse.Namespace(noise=None, disturbance=None, torque_limit=args.torque_limit,
                               control_rate=args.control_rate, delay=delay, seed=0)
    loop, _ = loop_from_args(flags, dt)
    return loop, auto


def _inputs(args: argparse.Namespace):
    """Everything the fit needs, read and checked before anything is written."""
    import fjsac_jax as fj

    from ..identify import check_fit_names
    from ..logs import load_log
    from ..shooting import check_subsystem

    names = check_fit_names(DEFAULT_FIT if args.fit is None else args.fit)
    base = plant_from_option(args.plant)
    if args.gains:
        gains, controller = fj.load_gains(args.gains)
        if controller != args.controller:
            raise ValueError(f"{args.gains} holds {controller} gains, not --controller {args.controller}")
    else:
        gains = fj.paper_gains(args.controller)
    loop, auto = _replay_loop(args)
    if not (math.isfinite(args.log_start) and args.log_start >= 0):
        raise ValueError(f"--log-start must be a time >= 0 s, got {args.log_start}")
    run_log = load_log(args.log)._replace(start=float(args.log_start))
    trajectory = fj.path_from_option(args.path, run_log.start + float(run_log.t[-1]), base)
    if args.method == "cmaes" and not args.budget_seconds > 0:
        raise ValueError(f"--budget-seconds must be > 0, got {args.budget_seconds}")
    method = args.method
    if method in ("auto", "shooting"):
        if not (math.isfinite(args.window) and args.window > 0):
            raise ValueError(f"--window must be a time > 0 s, got {args.window}")
        try:
            check_subsystem(_subsystem(names), names, run_log.columns)
        except ValueError as exc:
            if method == "shooting":
                raise
            log(f"no multiple shooting: {exc}; fitting the closed-loop replay")
            method = "replay"
    from ..identify import LoggedRun

    return names, base, LoggedRun(run_log, gains, args.controller, trajectory, args.beta, loop), auto, method


def _subsystem(names: list[str]) -> str:
    from ..named import motor_side

    return "arm" if motor_side(names) else "link"


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Fit, check the loop, analyse the residuals, then write plant.json, identification.json / .md and figures."""
    import fjsac_jax as fj

    from ..identify import plant_with, start_values
    from ..loopcheck import rate_warnings

    t_start = time.perf_counter()
    names, base, run, auto, method = _inputs(args)
    run_log, loop = run.log, run.loop
    warnings = rate_warnings(run_log, loop, 1e-3)
    for w in warnings:
        log(f"warning: {w}")
    shown = len(warnings)
    _announce(args, names, run_log, method)
    candidates = _candidates(args, names, method)
    start = start_values(base, names + candidates)
    first = _first_estimate(args, base, names + candidates, run_log, start)
    if auto and method in ("replay", "cmaes"):  # the replay's delay first, on the starting estimate
        loop = loop.replace(delay=_pick_delay(base, names, first.values, run._replace(loop=loop))[1])
    if candidates:
        names, fit, start, first = _fit_selected(args, names, candidates, base, run_log, method, start, first,
                                                 run.trajectory)
    else:
        fit = _fit(args, method, names, base, run._replace(loop=loop), first)
    check, picked = _loop_check(base, names, fit["values"], run._replace(loop=loop), auto)
    if method in ("auto", "shooting"):  # the replay's fits keep the delay they were fitted with
        loop = picked
    # The whole arm's shooting fit can be biased by its interpolated torque (see _consistent_estimate), and then
    # its replay looks worse than the loop was: the replay is tried for it regardless, its residuals deciding.
    explains = method == "auto" and _replay_explains(check, loop, fit)
    if method == "auto" and (explains or fit.get("subsystem") == "arm"):
        log("the closed-loop replay leaves no more than the sensor noise in the positions: refining by the replay"
            if explains else "trying the closed-loop replay (the whole arm's fit interpolates the logged torque)")
        shot = fit
        refined = _fit(args, "replay", names, base, run._replace(loop=loop),
                       first._replace(values=shot["values"], used=True))
        from ..loopcheck import replay_rejected

        plot = refined["plot"]
        tested, consistent = _consistent_estimate(args, names, base, run_log, shot)
        reason = replay_rejected(tested, consistent, np.asarray(refined["values"])[[names.index(n) for n in tested]],
                                 plot["measured"] - plot["fitted"], plot["columns"])
        if reason:
            log(f"keeping multiple shooting: {reason}")
            fit["replay_rejected"] = reason
        else:
            refined["selection"] = shot.get("selection")
            fit = refined
            fit["shooting_estimate"] = {n: {"value": float(v), "std_error": float(e)} for n, v, e in
                                        zip(names, shot["values"], shot["std_errors"], strict=True)}
            check, loop = _loop_check(base, names, fit["values"], run._replace(loop=loop), False)
    warnings += _trust(method, names, fit, check, loop, auto)
    fitted = fj.validate_plant(fj.PlantParams(*(np.asarray(a) for a in plant_with(base, names, fit["values"]))))
    report = _report_dict(args, names, base, fitted, start, fit, run._replace(loop=loop), check, warnings, first)
    report["seconds"] = time.perf_counter() - t_start
    _write(Path(args.out), fitted, report, fit)
    for w in warnings[shown:]:
        log(f"warning: {w}")
    return report


def _announce(args, names: list[str], run_log, method: str) -> None:
    """One line: the log, what is fitted and how."""
    shooting = f"multiple shooting ({_subsystem(names)} side, {args.window:g} s windows)"
    how = {"auto": shooting + ", then the closed-loop replay if it explains the log", "shooting": shooting,
           "replay": "Levenberg-Marquardt on the closed-loop replay", "cmaes": "CMA-ES on the closed-loop replay"}
    log(f"{run_log.source}: {len(run_log.t)} samples over {run_log.t[-1]:g} s of {', '.join(run_log.columns)}; "
        f"fitting {', '.join(names)} by {how[method]}")


def _write(out: Path, fitted, report: dict[str, Any], fit: dict[str, Any]) -> None:
    """plant.json, identification.json / .md and the two figures."""
    import fjsac_jax as fj

    from ..files import write_json_atomic

    out.mkdir(parents=True, exist_ok=True)
    fj.save_plant(out / "plant.json", fitted)
    write_json_atomic(out / "identification.json", jsonable(report))
    _markdown(out / "identification.md", report)
    _figure(out / "fit.png", fit["plot"], fit["noise"])
    _residual_figure(out / "residuals.png", fit["analysis"])


def _candidates(args, names: list[str], method: str, stems=LINK_TERMS) -> list[str]:
    """The §1b terms to test, per joint, with the default --fit on multiple shooting (none otherwise)."""
    from ..named import PARAMETERS

    if args.select == "none" or args.fit is not None or method not in ("auto", "shooting"):
        return []
    return [f"{stem}{j}" for stem in stems for j in (1, 2)
            if not any(PARAMETERS[n].field == PARAMETERS[f"{stem}{j}"].field for n in names)]


def _fit_selected(args, names, candidates, base, run_log, method, start, first, trajectory):
    """The fit with the terms the log supports: ``(names, fit, start, first)`` for the kept names.

    ``trajectory``: the desired path, whose motor rates are the motor side's instrument.
    """
    from ..identify import start_values

    tested = names + candidates
    names, fit = _select(args, names, candidates, base, run_log, first)
    keep = [tested.index(n) for n in names]
    start, first = start[keep], first._replace(values=np.asarray(first.values)[keep])
    linked = len(names)
    names, fit = _select_motor(args, names, fit, base, run_log, method, trajectory)
    start = np.concatenate([start, start_values(base, names[linked:])])
    first = first._replace(values=np.concatenate([first.values, fit["values"][linked:]]))
    return names, fit, start, first


def _shooter(args, base, run_log, first, tested):
    """``fit(names, start)`` for :func:`fjsac_jax.selection.select_terms`: multiple shooting on ``base``.

    A name the start does not give starts from ``first`` (the estimate for ``tested``, in its order).
    """
    started = dict(zip(tested, np.asarray(first.values, float).tolist(), strict=True))

    def shoot(fitted, begin):
        values = np.asarray([begin.get(n, started[n]) for n in fitted])
        result = _fit_shooting(args, fitted, base, run_log, first._replace(values=values), program=tested)
        return SimpleNamespace(values=result["values"], std_errors=result["std_errors"], full=result)

    return shoot


def _select(args, names, candidates, base, run_log, first):
    """Backward selection of the candidate terms by multiple shooting; returns ``(names, fit)``."""
    from ..selection import select_terms

    shoot = _shooter(args, base, run_log, first, names + candidates)
    kept, tests, result = select_terms(shoot, names, candidates, progress=log)
    log("link-side transmission terms kept: " + (", ".join(kept) if kept else "none"))
    fit = result.full
    fit["selection"] = tests
    return names + kept, fit


def _select_motor(args, names, fit, base, run_log, method, trajectory):
    """The motors' Coulomb friction tested per joint by instrumental variables, the link side as fitted.

    :func:`fjsac_jax.identify.motor_friction_iv` (the motor equation with the desired path's motor
    rate as the instrument, so a disturbance at the motors that the loop's feedback puts into the motor
    rate is not taken for friction); a joint's F_c is kept where it is at least :data:`Z_KEEP_MOTOR` standard
    errors above 0. Returns ``(names, fit)`` with the kept terms appended (their standard errors
    conditional on the link side's estimates).
    """
    import fjsac_jax as fj

    from ..identify import motor_friction_iv, plant_with
    from ..named import PARAMETERS
    from ..selection import Z_KEEP_MOTOR, wald_z

    candidates = _candidates(args, names, method, MOTOR_TERMS) if args.select in ("auto", "all") else []
    if not candidates or not {"tau1", "tau2"} <= set(run_log.columns):
        return names, fit
    link = fj.validate_plant(fj.PlantParams(*(np.asarray(a) for a in plant_with(base, names, fit["values"]))))
    estimate = motor_friction_iv(link, run_log, trajectory)
    if estimate is None:
        log("the motors' friction is not tested: the log lacks q_m or τ, or the path moves a motor too little to "
            "tell friction from the rest")
        return names, fit
    tests, kept, values, errors = [], [], [], []
    for name in candidates:
        (j,) = PARAMETERS[name].joints  # each candidate is one joint's
        value, se = float(estimate.values[j]), float(estimate.std_errors[j])
        z = wald_z(value, se)
        tests.append({"name": name, "value": value, "std_error": se, "z": z, "kept": z >= Z_KEEP_MOTOR})
        if z >= Z_KEEP_MOTOR:
            kept.append(name)
            values.append(value)
            errors.append(se)
    log("motors' Coulomb friction by instrumental variables (z = estimate / standard error, kept from "
        f"{Z_KEEP_MOTOR:g}): " + ", ".join(f"{t['name']} {t['value']:.4g} ± {t['std_error']:.2g} (z {t['z']:.1f})"
                                      for t in tests) + f"; kept: {', '.join(kept) if kept else 'none'}")
    fit["selection"] = fit["selection"] + tests
    if kept:
        count = len(names)
        for key, extra in (("values", values), ("std_errors", errors), ("white_std_errors", errors)):
            fit[key] = np.concatenate([np.asarray(fit[key], float), np.asarray(extra, float)])
        corr = np.eye(count + len(kept))
        corr[:count, :count] = fit["correlation"]
        fit["correlation"] = corr
        fit["motor_side"] = {"method": "instrumental variables (the desired path's motor rates)",
                             "instrument_correlation": estimate.instrument_correlation.tolist(),
                             "seconds": estimate.seconds}
    return names + kept, fit


def _consistent_estimate(args, names, base, run_log, shot):
    """The names and ``(values, std_errors)`` of an estimate the replay's is tested against (a Hausman-type test).

    The link side's shooting fit is consistent whatever the loop did; the whole arm's is not where the
    logged torque changed between the log's samples (it interpolates its input), which biased the motor
    inertias by a fifth on a 100 Hz log of the ideal 1 kHz loop. So for a fit that needs the whole arm
    the test is on the link side's parameters, fitted again on the link side from the whole arm's values.
    """
    from ..named import PARAMETERS

    if _subsystem(names) == "link":
        return names, (shot["values"], shot["std_errors"])
    link = [n for n in names if PARAMETERS[n].side == "link"]
    if not link:
        return [], (np.zeros(0), np.zeros(0))
    start = np.asarray(shot["values"])[[names.index(n) for n in link]]
    from ..identify import EquationErrorStart

    again = _fit_shooting(args, link, base, run_log, EquationErrorStart(start, True, "the whole arm's fit", 0.0))
    return link, (again["values"], again["std_errors"])


def _first_estimate(args, base, names, run_log, start):
    from ..identify import EquationErrorStart, equation_error_start

    if args.start == "plant":
        return EquationErrorStart(start, False, "--start plant", 0.0)
    first = equation_error_start(base, names, run_log, start)
    if first.used:
        log("equation-error start (" + first.reason + "): " +
            ", ".join(f"{n} {v:.5g}" for n, v in zip(names, first.values, strict=True)))
    else:
        log(f"no equation-error start ({first.reason}); starting from the --plant values")
    return first


def _fit(args, method, names, base, run, first) -> dict[str, Any]:
    """A method's fit as one dict: values, standard errors, residuals and what the figures need."""
    if method in ("auto", "shooting"):
        return _fit_shooting(args, names, base, run.log, first)
    from ..identify import WINDOWS, fit, make_problem, to_internal

    run_log = run.log
    problem = make_problem(base, names, run)
    if method == "replay":
        # From the equation-error estimate one fit to the whole log converges; from the plant values the log is
        # taken in growing windows.
        result = fit(problem, first.values, windows=() if first.used else WINDOWS, progress=log)
        history = [{"seconds": None, "values": s["values"], "window_end_s": s["window_end_s"]} for s in result.stages]
    else:
        result, history = _fit_cmaes(problem, first.values, args.budget_seconds, args.seed)
    sim = np.asarray(problem.columns(to_internal(names, result.values))[0])
    start_sim = np.asarray(problem.columns(to_internal(names, first.values))[0])
    res = sim - problem.replay.measured
    analysis = _analysis(res[None], np.ones((1, len(run_log.t))), problem.replay.columns, run_log, len(run_log.t), 1)
    return {"method": method, "values": result.values, "std_errors": result.std_errors,
            "white_std_errors": result.white_std_errors,
            "correlation": result.correlation, "noise": result.noise, "residual_rms": result.residual_rms,
            "undetermined": result.undetermined, "condition": result.condition, "iterations": result.iterations,
            "seconds": result.seconds, "windows": None, "history": history, "stages": result.stages,
            "analysis": analysis,
            "plot": {"t": run_log.t, "columns": problem.replay.columns, "measured": problem.replay.measured,
                     "start": start_sim, "fitted": sim}}


def _fit_shooting(args, names, base, run_log, first, program=None) -> dict[str, Any]:
    """Multiple shooting of ``names`` (the fit as one dict).

    ``program``: the parameters its compiled programs take (a selection's every candidate, so that
    its fits of fewer share them), the others held at ``base``'s values.
    """
    from ..identify import UNDETERMINED, to_internal
    from ..named import undetermined
    from ..shooting import fit_shooting, make_shooting_problem, make_windows

    sub = _subsystem(names)
    hold = sub == "arm" and args.control_rate is not None and float(np.median(np.diff(run_log.t))) <= \
        1.0 / args.control_rate + 1e-9
    windows = make_windows(base, run_log, 1e-3, args.window, sub, hold)
    problem = make_shooting_problem(base, names, windows, 1e-3, program)
    result = fit_shooting(problem, first.values, progress=log)
    size = windows.measured.shape[1]
    loose = undetermined(names, result.values, result.std_errors, UNDETERMINED)
    analysis = _analysis(result.residuals, windows.mask, windows.columns, run_log, size, windows.measured.shape[0])
    fitted = np.asarray(problem.predict(to_internal(names, result.values), result.delta))
    started = np.asarray(problem.predict(to_internal(names, first.values), np.zeros_like(result.delta)))
    count = len(run_log.t)

    def series(a):  # windows back to the log's samples (NaN at each window's end, so lines break there)
        flat = a.reshape(-1, a.shape[-1]).copy()
        flat[size - 1::size] = np.nan
        return flat[:count]

    t = (windows.t0[:, None] + (run_log.t[1] - run_log.t[0]) * np.arange(size)[None]).reshape(-1)[:count]
    measured = windows.measured.reshape(-1, windows.measured.shape[-1])[:count]
    return {"method": "shooting", "values": result.values, "std_errors": result.std_errors,
            "white_std_errors": result.white_std_errors,
            "correlation": result.correlation, "noise": result.noise, "residual_rms": result.residual_rms,
            "undetermined": loose, "condition": result.condition, "iterations": result.evaluations,
            "seconds": result.seconds, "windows": int(windows.measured.shape[0]), "window_s": args.window,
            "subsystem": sub, "history": [], "stages": [], "analysis": analysis,
            "plot": {"t": t, "columns": windows.columns, "measured": measured, "start": series(started),
                     "fitted": series(fitted)}}


def _analysis(residuals, mask, columns, run_log, size: int, count: int) -> dict[str, Any]:
    """The residual analysis against the logged torques (the arm's input), windowed like the fit."""
    from ..residuals import correlation_analysis, window_series

    if "tau1" in run_log.columns and "tau2" in run_log.columns:
        tau = np.stack([run_log.columns["tau1"], run_log.columns["tau2"]], axis=1)
        inputs, input_names = window_series(tau, size, count), ["tau1", "tau2"]
    else:
        inputs, input_names = np.zeros(residuals.shape[:2] + (0,)), []
    return correlation_analysis(residuals, mask, list(columns), inputs, input_names)


def _replay_explains(check, loop, fit) -> bool:
    from ..loopcheck import replay_explains

    return replay_explains(check, loop.delay, fit["noise"])


def _pick_delay(base, names, values, run):
    from ..loopcheck import AUTO_DELAYS, replay_check

    check = replay_check(base, names, values, run, AUTO_DELAYS)
    shown = ", ".join(f"{c['delay']}: " + ("diverged" if c["diverged"] else f"{c['score']:.3f}")
                      for c in check["candidates"])
    log(f"--delay auto, replay score per delay (lower fits better): {shown} -> delay {check['best']}")
    return check, check["best"]


def _loop_check(base, names, values, run, auto):
    """The closed-loop replay on the fitted arm: each candidate delay with ``auto``, else the stated one."""
    from ..loopcheck import AUTO_DELAYS, replay_check

    stated = run.loop
    if auto:
        check, best = _pick_delay(base, names, values, run)
        return check, stated.replace(delay=best)
    # The neighbouring delays too: a stated delay that the log contradicts is warned about.
    near = tuple(d for d in AUTO_DELAYS if abs(d - stated.delay) <= 1)
    delays = near if stated.delay in near else (stated.delay,)
    log("the closed-loop replay on the fitted arm, delay " + ", ".join(map(str, delays)) + " period(s)"
        + (" (the stated one and its neighbours)" if len(delays) > 1 else ""))
    return replay_check(base, names, values, run, delays), stated


def _trust(method, names, fit, check, loop, auto) -> list[str]:
    """Plain warnings where the fit or the stated loop is not to be trusted."""
    from ..named import PARAMETERS

    out = list(fit["analysis"]["flags"])
    stated = [c for c in check["candidates"] if c["delay"] == loop.delay][0]
    best = min(check["candidates"], key=lambda c: c["score"])
    if not auto and best["delay"] != loop.delay and best["score"] < stated["score"] - 0.05:
        friction = "" if any(PARAMETERS[n].field == "motor_coulomb" for n in names) else (
            "; friction at the motors, which the fit did not include, looks the same to the replay (the default "
            "--select auto tests it)")
        out.append(f"the closed-loop replay fits the log better with --delay {best['delay']} than with the stated "
                   f"--delay {loop.delay} (score {best['score']:.3f} against {stated['score']:.3f}); check the loop "
                   f"flags (--delay auto tries 0-4){friction}")
    if stated["diverged"]:
        out.append("the closed-loop replay of the stated loop diverges on the fitted arm: the gains, the path or "
                   "the loop flags are not the ones the log was made with")
    ratio = np.asarray(fit["std_errors"]) / np.maximum(np.asarray(fit["white_std_errors"]), 1e-300)
    if fit["method"] == "shooting" and np.max(ratio) > COLOURED:
        out.append(f"the residuals are far from white noise (standard errors {np.max(ratio):.1f}x those white "
                   "noise would give): the errors account for it, but look at residuals.png")
    if fit["windows"] is not None and fit["windows"] < FEW_WINDOWS:
        out.append(f"the standard errors rest on {fit['windows']} windows of {fit['window_s']:g} s: rough; a longer "
                   f"log (at least {FEW_WINDOWS} windows) makes them reliable")
    if fit.get("subsystem") == "arm" and not _replay_explains(check, loop, fit):
        out.append("the whole-arm fit (the motor inertias need it) takes the logged torque as the motors' whole "
                   "input: a disturbance at the motors, which the replay check suggests the loop had, biases it")
    if method in ("replay", "cmaes") and not _replay_explains(check, loop, fit):
        out.append("the closed-loop replay is consistent only for a log from a loop without noise or disturbances; "
                   "for a real loop's log the default --method shooting is (docs/identification.md)")
    for name in fit["undetermined"]:
        out.append(f"the log does not determine {name}: keep it uncertain when you tune")
    return out


def _fit_cmaes(problem, start: np.ndarray, budget: float, seed: int):
    """CMA-ES on the whole-log cost in the fit's coordinates (each generation one vmapped batch)."""
    try:
        import cma
    except ImportError:
        raise ValueError("--method cmaes needs pycma: pip install 'fjsac-jax[compare]' (or pip install cma)") from None
    from ..named import from_internal, internal_lower, to_internal

    t0 = time.perf_counter()
    names, replay = problem.names, problem.replay
    u0 = to_internal(names, start)
    sim0, _ = (np.asarray(a) for a in problem.columns(u0))
    noise = np.sqrt(np.mean((sim0 - replay.measured) ** 2, axis=0))  # re-estimated as the fit improves
    lower = internal_lower(names).tolist()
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
    from ..identify import fit

    result = fit(problem, np.asarray(from_internal(names, best_u)), windows=(), max_iterations=0)
    return result._replace(seconds=time.perf_counter() - t0, iterations=generation), history


def _report_dict(args, names, base, fitted, start, fit, run, check, warnings, first) -> dict[str, Any]:
    """The report's JSON (its ``seconds`` set by the caller)."""
    import fjsac_jax as fj

    from ..identify import FIT_PARAMETERS
    from ..selection import Z_KEEP, Z_KEEP_MOTOR

    estimates = {}
    for i, name in enumerate(names):
        _, unit = FIT_PARAMETERS[name]
        physical = _physical(name, base)
        value, se = float(fit["values"][i]), float(fit["std_errors"][i])
        estimates[name] = {"value": value, "std_error": se, "white_noise_std_error": float(fit["white_std_errors"][i]),
                           "unit": unit, "start": float(start[i]),
                           # Factors refer to the --plant value: these are the physical ones.
                           "physical_value": None if physical is None else value * physical[0],
                           "physical_std_error": None if physical is None else se * physical[0],
                           "physical_unit": None if physical is None else physical[1],
                           "determined": name not in fit["undetermined"]}
    analysis = {k: v for k, v in fit["analysis"].items()}
    run_log, loop = run.log, run.loop
    return {"log": run_log.source, "samples": len(run_log.t), "duration_s": float(run_log.t[-1]),
            "columns": list(run_log.columns), "method": args.method, "method_used": fit["method"],
            "shooting_estimate": fit.get("shooting_estimate"), "replay_rejected": fit.get("replay_rejected"),
            "selection": None if fit.get("selection") is None else {
                "threshold_z": Z_KEEP, "threshold_z_motor": Z_KEEP_MOTOR, "terms": fit["selection"]},
            "shooting": None if fit["method"] != "shooting" else {
                "subsystem": fit["subsystem"], "window_s": fit["window_s"], "windows": fit["windows"]},
            "fit": names, "estimates": estimates,
            "correlation": np.asarray(fit["correlation"]).tolist(), "noise": fit["noise"],
            "residual_rms": fit["residual_rms"], "undetermined": fit["undetermined"],
            "condition_number": fit["condition"], "iterations": fit["iterations"], "fit_seconds": fit["seconds"],
            "seconds": None, "stages": fit["stages"], "history": fit["history"],
            "seed": args.seed if args.method == "cmaes" else None,
            "loop": {"control_rate_hz": loop.control_rate_hz(run.dt), "delay": loop.delay,
                     "delay_auto": args.delay == "auto", "torque_limit": loop.torque_limit and list(loop.torque_limit),
                     "description": loop.describe(run.dt), "log_start_s": run_log.start},
            "loop_check": check, "residual_analysis": analysis, "warnings": warnings,
            "trusted": not warnings,
            "equation_error_start": {"used": first.used, "how": first.reason, "seconds": first.seconds,
                                     "values": dict(zip(names, np.asarray(first.values, float).tolist(),
                                                        strict=True))},
            "start_plant": {"file": args.plant, "values": fj.plant_to_dict(base)},
            "fitted_plant": fj.plant_to_dict(fitted), "gains": args.gains or "paper", "controller": args.controller,
            "path": args.path, "beta": args.beta, "versions": versions()}


def _physical(name: str, base) -> tuple[float, str] | None:
    """For a factor parameter, the --plant value it multiplies and its unit."""
    from ..named import PARAMETERS, physical_value

    units = {"motor_inertias": "kg·m²", "link_masses": "kg"}
    p = PARAMETERS[name]
    return (physical_value(base, name), units[p.field]) if p.factor else None


def _describe_loop(stated: dict[str, Any]) -> str:
    auto = " (the delay picked by --delay auto)" if stated["delay_auto"] else ""
    start = f", log from t = {stated['log_start_s']:g} s of the run" if stated["log_start_s"] else ""
    return f"{stated['description']}{auto}{start}"


def _markdown(path: Path, report: dict[str, Any]) -> None:
    from ..identify import FIT_PARAMETERS

    sh = report["shooting"]
    method = _method_text(report)
    lines = [f"# Identification from {report['log']}", "",
             f"{report['samples']} samples over {report['duration_s']:g} s of {', '.join(report['columns'])}; "
             f"{method}; {report['seconds']:.1f} s in all.", "",
             f"The loop the log was made on: {report['controller']}, gains {report['gains']}, path {report['path']}, "
             f"β = {report['beta']:g}, {_describe_loop(report['loop'])}.", ""]
    if report["replay_rejected"]:
        lines += [f"The closed-loop replay was tried as the fit and not kept: {report['replay_rejected']}.", ""]
    if report["warnings"]:
        lines += ["## Warnings", ""] + [f"* {w}" for w in report["warnings"]] + [""]
    else:
        lines += ["No warnings: the residuals look like sensor noise and the stated loop explains the log.", ""]
    first = report["equation_error_start"]
    se_note = ("cluster-robust over the windows (they hold for coloured residuals), at least the white-noise ones"
               if sh else "cluster-robust over 4 s blocks of the log, at least the white-noise ones")
    lines += ["| parameter | --plant value | equation-error start | estimate | standard error | unit | "
              "determined by the log |", "|---|---|---|---|---|---|---|"]
    for name, e in report["estimates"].items():
        ee = f"{first['values'][name]:.5g}" if first["used"] else "—"
        lines.append(f"| {name} ({FIT_PARAMETERS[name][0]}) | {e['start']:.5g} | {ee} | {e['value']:.5g} | "
                     f"{e['std_error']:.3g} | {e['unit']} | {'yes' if e['determined'] else '**no**'} |")
    lines += ["", f"Standard errors: {se_note}."]
    lines.append("White-noise standard errors for comparison: " + ", ".join(
        f"{n} {e['white_noise_std_error']:.3g}" for n, e in report["estimates"].items()) + ".")
    if report["shooting_estimate"]:
        lines.append("Multiple shooting alone gave " + ", ".join(
            f"{n} {e['value']:.5g} ± {e['std_error']:.3g}" for n, e in report["shooting_estimate"].items()) + ".")
    lines += _selection_table(report)
    names = list(report["estimates"])
    lines += ["", "## Correlation of the estimates", "", "| | " + " | ".join(names) + " |",
              "|---|" + "---|" * len(names)]
    for name, row in zip(names, report["correlation"], strict=True):
        lines.append(f"| {name} | " + " | ".join(f"{v:+.2f}" for v in row) + " |")
    lines += _residual_table(report)
    lines += _replay_table(report)
    lines += ["", "The fitted arm is in `plant.json` (`--plant plant.json` in every command)."]
    path.write_text("\n".join(lines) + "\n")


def _method_text(report: dict[str, Any]) -> str:
    """How the fit was made, in a sentence."""
    sh = report["shooting"]
    if sh:
        side = ("link side (the logged motor angles drive the links)" if sh["subsystem"] == "link" else
                "whole arm (the logged torques drive it)")
        method = f"multiple shooting on the {side}, {sh['windows']} windows of {sh['window_s']:g} s"
    elif report["shooting_estimate"]:
        method = ("multiple shooting, then Levenberg-Marquardt on the closed-loop replay (the replay explains the "
                  "log down to its sensor noise, so the loop ran without noise that matters)")
    else:
        method = {"replay": "Levenberg-Marquardt on the closed-loop replay",
                  "cmaes": "CMA-ES on the closed-loop replay"}[report["method"]]
    return method


def _selection_table(report: dict[str, Any]) -> list[str]:
    """The transmission terms tested beside the default fit, with their Wald statistics."""
    selection = report.get("selection")
    if not selection:
        return []
    lines = ["", "## Transmission terms tested (SPEC §1b)", "",
             f"A term is kept where its estimate is at least {selection['threshold_z']:g} standard errors above 0 "
             f"({selection.get('threshold_z_motor', selection['threshold_z']):g} for the motors' friction; "
             "z = estimate / standard error). The link side's are fitted beside the parameters "
             "above by multiple shooting, and those that fall short are dropped and the rest refitted; the "
             "motors' Coulomb friction (motor_coulomb) is then estimated per joint from the motor equation, the "
             "link side as fitted, with the desired path's motor rates as the instrument (a disturbance at the "
             "motors is not taken for friction).", "",
             "| term | estimate | standard error | z | kept |", "|---|---|---|---|---|"]
    for t in selection["terms"]:
        lines.append(f"| {t['name']} | {t['value']:.4g} | {t['std_error']:.3g} | {t['z']:.1f} | "
                     f"{'**yes**' if t['kept'] else 'no'} |")
    return lines


def _residual_table(report: dict[str, Any]) -> list[str]:
    """The residual table: noise, RMS, whiteness and cross-correlation with the torque per column."""
    from ..logs import LOG_COLUMNS

    lines: list[str] = []
    lines += ["", "## Residuals of the fit", "", "| column | estimated noise | residual RMS | autocorrelation, lags "
              "1-25 outside the 99 % bound | largest cross-correlation with the torque, input leading (bound) |",
              "|---|---|---|---|---|"]
    analysis = report["residual_analysis"]
    for column, rms in report["residual_rms"].items():
        unit = LOG_COLUMNS[column][1]
        entry = analysis["columns"].get(column)
        cross = "—"
        if entry and entry["cross"]:
            lags = np.asarray(analysis["cross_lags"])
            parts = []
            for u, c in entry["cross"].items():
                values = np.where(lags > 0, np.abs(c["correlation"]), 0.0)
                k = int(np.argmax(values))
                parts.append(f"{u}: {c['correlation'][k]:+.3f} at {lags[k]} (±{c['bound']:.3f})")
            cross = "; ".join(parts)
        outside = "—" if entry is None else f"{entry['autocorrelation_outside']} of {len(analysis['lags']) - 1}"
        lines.append(f"| {column} | {report['noise'][column]:.3g} {unit} | {rms:.3g} {unit} | {outside} | {cross} |")
    return lines


def _replay_table(report: dict[str, Any]) -> list[str]:
    """The closed-loop replay of the stated loop on the fitted arm, per candidate delay."""
    lines: list[str] = []
    lines += ["", "`residuals.png` draws the correlations with their bounds.", "",
              "## The closed-loop replay on the fitted arm", "",
              "The stated gains, path and loop replayed without noise from rest, RMS residual per column "
              "(a loop that ran with noise leaves some the replay cannot remove; a wrong delay leaves more). "
              "Score: the mean log of the column RMS, lower is better.", ""]
    cols = list(report["loop_check"]["candidates"][0]["residual_rms"])
    lines += ["| delay | score | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for c in report["loop_check"]["candidates"]:
        mark = " (used)" if c["delay"] == report["loop"]["delay"] else ""
        score = "diverged" if c["diverged"] else f"{c['score']:.3f}"
        lines.append(f"| {c['delay']}{mark} | {score} | " + " | ".join(
            f"{c['residual_rms'][k]:.3g}" for k in cols) + " |")
    return lines


def _figure(path: Path, plot: dict[str, Any], noise: dict[str, float]) -> None:
    """Per column: what the starting and the fitted model leave of the measurement, against the sensor noise."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..logs import LOG_COLUMNS
    from .common import save_figure

    cols = plot["columns"]
    fig, axes = plt.subplots(len(cols), 1, figsize=(11, 2.1 * len(cols) + 0.8), sharex=True, squeeze=False)
    for i, c in enumerate(cols):
        ax = axes[i, 0]
        start = plot["measured"][:, i] - plot["start"][:, i]
        fitted = plot["measured"][:, i] - plot["fitted"][:, i]
        ax.plot(plot["t"], start, "C0-", lw=0.6, alpha=0.7, label="measured − starting model")
        ax.plot(plot["t"], fitted, "C3-", lw=0.6, label="measured − fitted model")
        sigma = noise.get(c)
        if sigma:
            ax.axhspan(-2 * sigma, 2 * sigma, color="0.85", zorder=0, label="± 2 × the estimated sensor noise")
        finite = fitted[np.isfinite(fitted)]
        span = 6 * float(np.std(finite)) if finite.size else 1.0
        ax.set_ylim(-span, span)
        what, unit, _ = LOG_COLUMNS[c]
        ax.set_ylabel(f"{c} [{unit}]")
        ax.set_title(f"{what}: residual", fontsize=9)
        if i == 0:
            ax.legend(fontsize=8, loc="upper right", ncol=3)
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    save_figure(fig, path)


def _residual_figure(path: Path, analysis: dict[str, Any]) -> None:
    """Per column: the residual's autocorrelation and its cross-correlation with each torque, with the 99 % bounds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .common import save_figure

    cols = list(analysis["columns"])
    lags, cross_lags = np.asarray(analysis["lags"]), np.asarray(analysis["cross_lags"])
    fig, axes = plt.subplots(len(cols), 2, figsize=(11, 1.9 * len(cols) + 0.9), squeeze=False, sharex="col")
    for i, c in enumerate(cols):
        entry = analysis["columns"][c]
        ax = axes[i, 0]
        ax.bar(lags[1:], np.asarray(entry["autocorrelation"])[1:], color="C0", width=0.7)
        ax.axhspan(-entry["autocorrelation_bound"], entry["autocorrelation_bound"], color="0.85", zorder=0)
        ax.set_ylabel(c)
        ax.set_ylim(-1, 1)
        ax = axes[i, 1]
        for j, (u, v) in enumerate(entry["cross"].items()):
            ax.plot(cross_lags, v["correlation"], f"C{j + 1}.-", ms=3, lw=0.8, label=u)
            ax.axhline(v["bound"], color=f"C{j + 1}", ls=":", lw=0.8)
            ax.axhline(-v["bound"], color=f"C{j + 1}", ls=":", lw=0.8)
        ax.axvline(0, color="0.6", lw=0.6)
        ax.set_ylim(-1, 1)
        if i == 0:
            axes[i, 0].set_title("autocorrelation of the residual (99 % bound shaded)", fontsize=9)
            ax.set_title("cross-correlation with the torque (lag > 0: torque leads; 99 % bounds dotted)", fontsize=9)
            if entry["cross"]:
                ax.legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("lag [samples]")
    axes[-1, 1].set_xlabel("lag [samples]")
    fig.tight_layout()
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    return run_cli("fjsac-identify", build_parser(), run, argv, show="identification.md")


if __name__ == "__main__":
    raise SystemExit(main())
