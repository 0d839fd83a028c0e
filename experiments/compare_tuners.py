"""``fjsac-compare``: gradient tuning head-to-head with the black-box tuners.

Compare the Optax gradient tuner with CMA-ES, Optuna (TPE), random search and finite-difference
gradients on the same loss, budget and simulator.

Every method minimises ``fjsac-tune``'s default loss for the controller (the
same train and guard members, weights and aggregation, built by
:func:`tuning.members.build_members`), from the same starting gains, in the same
log-space parametrisation and bounds, on the same jitted, vmapped simulator,
under the same wall-clock budget (compilation included; the gradient methods
run their step-size schedule over the budget, so every method uses all of
it). Cost is counted in closed-loop rollouts of the full horizon; a gradient
counts as its measured cost ``(t_grad / t_forward) × batch``.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from fjsac_jax.commands.common import command_parser, help_text, jsonable, log, run_cli, versions
from fjsac_jax.commands.flags import add_cpu_devices_option, add_loop_options, add_plant_option

METHODS = ("gradient", "adam", "cmaes", "optuna", "random", "finite_difference")
#: What each method key runs (the report's legend).
METHOD_DESCRIPTIONS = {
    "gradient": "a population of Adam chains on gradients through the simulator (fjsac-tune --method population)",
    "adam": "one Adam chain with backtracking (fjsac-tune --method adam)",
    "cmaes": "CMA-ES (pycma), each generation one vmapped batch (fjsac-tune --method cmaes)",
    "optuna": "Optuna TPE, one trial at a time",
    "random": "Gaussian random search around the start, batches of 16",
    "finite_difference": "forward-difference gradients feeding the same Adam",
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-compare``."""
    p = command_parser("fjsac-compare", help_text(__doc__), out="results/compare")
    p.add_argument("--budget-seconds", type=float, default=80.0, help="wall-clock budget per method and seed")
    p.add_argument("--seeds", type=int, default=3, help="seeds per method (default 3)")
    p.add_argument("--methods", nargs="*", default=list(METHODS), choices=METHODS)
    p.add_argument("--controller", choices=("DSAC", "DMSAC"), default="DSAC")
    p.add_argument("--duration", type=float, default=60.0, help="horizon in s")
    p.add_argument("--eval-k", default="150:900:25", help="held-out stiffness values ('A:B:N' or a list)")
    add_plant_option(p)
    add_loop_options(p)
    p.add_argument("--warm", action="store_true",
                   help="keep the persistent compilation cache on (a repeat run's warm start); by default every "
                   "method and seed starts with cold caches and pays its own compilation")
    p.add_argument("--quick", action="store_true",
                   help="tiny run for tests (fjsac-tune --quick's 20 s horizon and train k, 1 seed, 1.5 s budget)")
    add_cpu_devices_option(p)
    return p


class Budget:
    """Records (seconds, best loss so far, rollouts) as a method evaluates θ's."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.t0 = time.perf_counter()
        self.best, self.best_theta, self.rollouts = math.inf, None, 0.0
        self.curve: list[list[float]] = []

    def elapsed(self) -> float:
        """Seconds since the method started."""
        return time.perf_counter() - self.t0

    def done(self) -> bool:
        """Whether the budget is spent."""
        return self.elapsed() >= self.seconds

    def report(self, losses: np.ndarray, thetas: np.ndarray, rollouts: float, valid: np.ndarray) -> None:
        """Account for evaluated θ's (invalid = a diverged member) and their cost."""
        self.rollouts += rollouts
        losses = np.where(valid & np.isfinite(losses), losses, np.inf)
        i = int(np.argmin(losses))
        if losses[i] < self.best:
            self.best, self.best_theta = float(losses[i]), np.asarray(thetas[i])
        self.curve.append([self.elapsed(), self.best, self.rollouts])


def _batched_loss(objective, weights):
    """``evaluate(thetas) -> (losses, valid)`` on the program CMA-ES in ``fjsac-tune`` uses too."""
    from tuning.optimizer import batched_loss

    dtype = np.asarray(objective.parametrization.init()).dtype
    host = type(weights)(*(np.asarray(w, dtype) for w in weights))  # as the tuning loops pass them

    def evaluate(thetas: np.ndarray):
        # Looked up on every call: a cold run clears the objective's cache and compiles it again.
        loss, (terms, _member) = batched_loss(objective)(np.asarray(thetas, dtype), host)
        diverged = np.asarray(terms.diverged).reshape(len(thetas), -1).max(axis=1) > 0
        return np.asarray(loss, float), ~diverged

    return evaluate


def run_tuner(objective, weights, budget: Budget, seed: int, method: str, cost: float) -> None:
    """A method of :func:`tuning.run_tuning` ("population", "adam" or "cmaes") under the budget.

    Exactly as ``fjsac-tune --method M --time-budget B`` runs it: the gradient methods'
    step-size schedule spans the budget. ``cost`` is one step's cost in rollouts.
    """
    from tuning.optimizer import RunIO, run_tuning
    from tuning.spec import OptimiserSpec

    def on_iteration(row):
        losses = np.asarray(row.get("chain_loss", [row["loss"]]), float)
        valid = ~np.asarray(row.get("chain_rejected", [row["rejected"]]), bool)
        budget.report(losses, np.full((len(losses), 1), np.nan), cost, valid)

    optimiser = OptimiserSpec.of(method, iterations=10**6, time_budget=budget.seconds)
    res = run_tuning(objective, optimiser, seed=seed, weights=weights, timed_schedule=method != "cmaes",
                     io=RunIO(on_iteration=on_iteration, progress=False))
    budget.best_theta = res.best_theta
    if res.best_loss < budget.best:  # the single chain's last update, evaluated after the loop
        budget.best = res.best_loss
        budget.curve.append([budget.elapsed(), budget.best, budget.rollouts])


def run_optuna(evaluate, theta0, lower, upper, budget: Budget, seed: int, members: int) -> None:
    """Optuna TPE, one trial at a time (its natural mode), the start enqueued first."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    names = [f"p{i}" for i in range(len(theta0))]
    study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=seed))
    study.enqueue_trial({n: float(v) for n, v in zip(names, theta0, strict=True)})
    while not budget.done():
        trial = study.ask()
        theta = np.array([trial.suggest_float(n, float(lo), float(hi)) for n, lo, hi in
                          zip(names, lower, upper, strict=True)])
        losses, valid = evaluate(theta[None])
        study.tell(trial, float(losses[0]) if np.isfinite(losses[0]) else 1e12)
        budget.report(losses, theta[None], members, valid)


def run_random(evaluate, theta0, lower, upper, budget: Budget, seed: int, members: int, batch: int = 16) -> None:
    """Gaussian random search around the start (σ = 0.3 in log units), batches of 16."""
    rng = np.random.default_rng(seed)
    first = True
    while not budget.done():
        pop = np.clip(np.asarray(theta0) + 0.3 * rng.standard_normal((batch, len(theta0))), lower, upper)
        if first:
            pop[0], first = np.asarray(theta0), False
        losses, valid = evaluate(pop)
        budget.report(losses, pop, members * batch, valid)


def run_finite_difference(evaluate, theta0, lower, upper, budget: Budget, seed: int, members: int,
                          step: float = 1e-3) -> None:
    """Forward differences (MATLAB's default) feeding the same Adam as the gradient tuner."""
    import jax.numpy as jnp
    import optax

    from tuning.optimizer import make_schedule

    n = len(theta0)
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(make_schedule(0.2, 60)))
    theta = np.asarray(theta0, float)
    state = tx.init(jnp.asarray(theta))
    while not budget.done():
        pts = np.vstack([theta[None], theta[None] + step * np.eye(n)])
        losses, valid = evaluate(pts)
        budget.report(losses[:1], pts[:1], members * (n + 1), valid[:1])
        if not (valid.all() and np.all(np.isfinite(losses))):
            break
        grad = (losses[1:] - losses[0]) / step
        updates, state = tx.update(jnp.asarray(grad), state, jnp.asarray(theta))
        theta = np.clip(theta + np.asarray(updates), lower, upper)


def _measure_costs(objective, weights, members: int, chains: int = 4, repeats: int = 3) -> dict[str, float]:
    """Seconds (after compilation) of a forward batch, a gradient and a population step, in rollouts.

    The gradient is timed as one step of the single-chain method (a value_and_grad plus
    Adam's few element-wise operations), with the same compiled updates the tuners use.
    """
    import jax

    from tuning.optimizer import adam_update, population_update
    from tuning.population import initial_state

    theta = np.asarray(objective.parametrization.init())
    weights = type(weights)(*(np.asarray(w, theta.dtype) for w in weights))  # as the tuners pass them
    optimizer, update = population_update(objective, chains)
    state = initial_state(theta, optimizer, 0.5, chains, 0)
    adam, step = adam_update(objective)
    adam_state = jax.tree_util.tree_map(np.asarray, adam.init(theta))
    calls = {
        "forward": lambda: objective.loss_jit(theta, weights),
        "gradient": lambda: step(theta, adam_state, weights, np.asarray(0.1, theta.dtype)),
        "population": lambda: update(state.thetas, state.opt_state, weights, np.full(chains, 0.1), None,
                                     objective.data),
    }
    seconds = {}
    for name, call in calls.items():
        jax.block_until_ready(call())
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(call())
            times.append(time.perf_counter() - t0)
        seconds[name] = float(np.median(times))
    return {"seconds": seconds, "chains": chains, "gradient_over_forward": seconds["gradient"] / seconds["forward"],
            "gradient": seconds["gradient"] / seconds["forward"] * members,
            "population": seconds["population"] / seconds["forward"] * members}


def time_to_reach(curve: list[list[float]], target: float) -> float:
    """First wall-clock time at which the best-so-far loss is ≤ target (inf if never)."""
    for seconds, best, _ in curve:
        if best <= target + 1e-12:
            return seconds
    return math.inf


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run every method over the seeds and write compare.json / compare.png / report.md."""
    import jax

    from fjsac_jax.files import write_json_atomic
    from tuning import tune_spec
    from tuning.losses import LossWeights
    from tuning.objective import make_objective
    from tuning.run import setup

    quick = args.quick
    budget_s = 1.5 if quick else args.budget_seconds
    seeds = 1 if quick else args.seeds
    if budget_s <= 0 or seeds < 1:
        raise ValueError("--budget-seconds must be > 0 and --seeds >= 1")
    methods = _installed(args.methods)
    # fjsac-tune's default loss for this controller: its members, weights, parametrisation and bounds
    # (on a realistic loop its one-stage loss: a curriculum is two losses in turn, not one to compare on).
    spec = tune_spec(controller=args.controller, duration=args.duration, quick=quick, plant=args.plant,
                     noise=args.noise, disturbance=args.disturbance, torque_limit=args.torque_limit,
                     control_rate=args.control_rate, delay=args.delay, seed=args.seed, ideal_first="0")
    # fjsac-tune's start: the paper's gains, K_v under a sampled loop's limit.
    cfg, _, _, start, param, members = setup(spec)
    objective = make_objective(param, members.train, cfg, guards=members.guards,
                               aggregation=spec.loss.aggregation())
    n_members = len(members.table)
    weights = LossWeights(*(jax.numpy.asarray(w, float) for w in LossWeights(**spec.loss.weights)))
    costs = _measure_costs(objective, weights, n_members, repeats=1 if quick else 3)
    log(f"{n_members} members; a gradient costs {costs['gradient_over_forward']:.2f} forward batches "
        f"({costs['gradient']:.1f} rollouts); a population step of {costs['chains']} chains "
        f"{costs['population'] / n_members:.2f} ({costs['population']:.1f} rollouts)")
    cold = not (quick or args.warm)
    if cold:  # nothing from an earlier process either
        jax.config.update("jax_enable_compilation_cache", False)
    runners = _runners(objective, weights, param, costs, n_members)
    results = _run_methods(runners, methods, seeds, budget_s, quick, objective, param, args.controller)
    log("held-out check of every final gain set (held-out stiffness values and paths)")
    held = members.held_out
    paper_summary = _check_held_out(results, start, held, cfg.replace(save_every=1))
    out = {"budget_seconds": budget_s, "seeds": seeds, "loss": {"paths": spec.members.paths,
           "train_k": spec.members.train_k, "guard_k": spec.members.guard_k, "tie": spec.parametrisation.tie,
           "weights": spec.loss.weights, "members": n_members}, "eval_paths": held.paths,
           "eval_k": spec.members.eval_k, "duration": spec.loss.duration, "costs": costs,
           "gradient_cost_rollouts": costs["gradient"], "gradient_over_forward": costs["gradient_over_forward"],
           "methods": results, "paper_heldout": paper_summary, "verdict": _verdict(results), "cold_caches": cold,
           "warm_cache": bool(args.warm), "versions": versions()}
    path = Path(args.out)
    path.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path / "compare.json", jsonable(out))
    _plot(path / "compare.png", results)
    _report(path / "report.md", out)
    return out


def _installed(requested: list[str]) -> list[str]:
    """The requested methods whose packages are installed (the others are skipped with a line)."""
    available = {"cmaes": "cma", "optuna": "optuna"}
    methods = []
    for m in requested:
        if m in available and importlib.util.find_spec(available[m]) is None:
            log(f"skipping {m}: package {available[m]!r} not installed (pip install '.[compare]')")
            continue
        methods.append(m)
    return methods


def _runners(objective, weights, param, costs: dict[str, Any], n_members: int) -> dict[str, Any]:
    """Each method as ``run(budget, seed)`` on the same objective, start and bounds."""
    theta0 = np.asarray(param.init())
    lower, upper = param.theta_bounds()
    evaluate = _batched_loss(objective, weights)
    return {
        "gradient": lambda b, s: run_tuner(objective, weights, b, s, "population", costs["population"]),
        "adam": lambda b, s: run_tuner(objective, weights, b, s, "adam", costs["gradient"]),
        "cmaes": lambda b, s: run_tuner(objective, weights, b, s, "cmaes", n_members * _cma_popsize(theta0.size)),
        "optuna": lambda b, s: run_optuna(evaluate, theta0, lower, upper, b, s, n_members),
        "random": lambda b, s: run_random(evaluate, theta0, lower, upper, b, s, n_members),
        "finite_difference": lambda b, s: run_finite_difference(evaluate, theta0, lower, upper, b, s, n_members),
    }


def _run_methods(runners, methods, seeds: int, budget_s: float, quick: bool, objective, param,
                 controller: str) -> dict[str, Any]:
    """Every method for every seed under the budget: curves, final gains and losses."""
    import jax

    from fjsac_jax.gains import gains_to_dict

    theta0 = np.asarray(param.init())
    results: dict[str, Any] = {m: {"curves": [], "final_gains": [], "final_loss": [], "seconds_used": []}
                               for m in methods}
    # Seed-major order spreads the VM's drift in speed evenly over the methods. Every run starts
    # with empty in-memory caches (jax.clear_caches()), so it traces and compiles (cold) or loads
    # from the persistent cache (--warm) inside its budget, as a fresh fjsac-tune would. --quick
    # (a smoke test of the outputs) keeps the caches.
    for seed in range(seeds):
        for method in methods:
            log(f"{method}, seed {seed}: {budget_s:g} s budget")
            if not quick:
                jax.clear_caches()
                objective.cache.clear()
            budget = Budget(budget_s)
            runners[method](budget, seed)
            theta = budget.best_theta if budget.best_theta is not None else theta0
            gains = param.to_gains(jax.numpy.asarray(theta))
            results[method]["curves"].append(budget.curve)
            results[method]["final_gains"].append(gains_to_dict(gains, controller))
            results[method]["final_loss"].append(budget.best)
            results[method]["seconds_used"].append(budget.curve[-1][0] if budget.curve else 0.0)
            log(f"  best loss {budget.best:.4f} after {budget.rollouts:.0f} rollouts; first point after "
                f"{budget.curve[0][0] if budget.curve else float('nan'):.1f} s")
    return results


def _check_held_out(results: dict[str, Any], start, held, eval_cfg) -> dict[str, Any] | None:
    """Each method's final gains on the held-out members (into ``results``); the start's summary per path."""
    import fjsac_jax as fj
    from tuning.evaluate import compare_held_out, held_out_metrics

    paper_per = held_out_metrics(start, held, eval_cfg)
    paper_summary = None
    for entry in results.values():
        evals = []
        for g in entry["final_gains"]:
            gains, _ = fj.gains_from_dict(g)
            checked = compare_held_out(paper_per, held_out_metrics(gains, held, eval_cfg), held)
            paper_summary = {p["path"]: p["paper"]["summary"] for p in checked["paths"]}
            evals.append({p["path"]: {"summary": p["tuned"]["summary"], "ratios": p["ratios"],
                                      "stable_from": p["tuned"]["edge"]["stable_from"]} for p in checked["paths"]})
        entry["heldout"] = {"per_seed": evals, "median": _median_heldout(evals)}
    return paper_summary


def _cma_popsize(n: int) -> int:
    """The default population size of pycma for n parameters, 4 + ⌊3 ln n⌋."""
    return 4 + int(3 * math.log(n))


def _median_heldout(evals: list[dict[str, Any]]) -> dict[str, Any]:
    """Per path, the median over seeds of each summary value and ratio."""
    out = {}
    for path in evals[0]:
        out[path] = {}
        for part in ("summary", "ratios"):
            out[path][part] = {k: float(np.median([e[path][part][k] for e in evals])) for k in evals[0][path][part]}
    return out


def _verdict(results: dict[str, Any]) -> dict[str, Any]:
    if "gradient" not in results:
        return {}
    grad_curves = results["gradient"]["curves"]
    verdict = {}
    for method, entry in results.items():
        if method == "gradient":
            continue
        target = float(np.median(entry["final_loss"]))
        t_other = float(np.median([time_to_reach(c, loss)
                                   for c, loss in zip(entry["curves"], entry["final_loss"], strict=True)]))
        t_grad = float(np.median([time_to_reach(c, target) for c in grad_curves]))
        verdict[method] = {"their_median_final_loss": target, "their_time_to_final_s": t_other,
                           "gradient_time_to_reach_s": t_grad,
                           "speedup": t_other / t_grad if t_grad > 0 and math.isfinite(t_grad) else 0.0,
                           "gradient_final_loss": float(np.median(results["gradient"]["final_loss"]))}
    return verdict


def _plot(path: Path, results: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for i, (method, entry) in enumerate(results.items()):
        for col, ax in ((0, axes[0]), (2, axes[1])):
            grid = np.geomspace(1e-1, max(max(c[-1][col] for c in entry["curves"] if c), 1.0), 80)
            ys = []
            for c in entry["curves"]:
                arr = np.asarray(c)
                if arr.size == 0:
                    continue
                idx = np.searchsorted(arr[:, col], grid, side="right") - 1
                ys.append(np.where(idx >= 0, arr[np.maximum(idx, 0), 1], np.nan))
            ys = np.asarray(ys)
            with warnings.catch_warnings():  # grid points before a method's first evaluation are all-NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                med, lo, hi = np.nanmedian(ys, axis=0), np.nanmin(ys, axis=0), np.nanmax(ys, axis=0)
            ax.plot(grid, med, color=f"C{i}", label=method)
            ax.fill_between(grid, lo, hi, color=f"C{i}", alpha=0.2)
    for ax, label in ((axes[0], "wall-clock seconds"), (axes[1], "closed-loop rollouts")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("best loss so far")
        ax.legend(fontsize=8)
    axes[0].set_title("median and range over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _median_final(out: dict[str, Any], method: str) -> float:
    return float(np.median(out["methods"][method]["final_loss"]))


def _worst_ratio(median: dict[str, Any], key: str) -> float:
    values = [p["ratios"][key] for p in median.values() if not np.isnan(p["ratios"][key])]
    return max(values) if values else float("nan")


def _report(path: Path, out: dict[str, Any]) -> None:
    costs = out["costs"]
    methods = out["methods"]
    loss = out["loss"]
    caches = ("every run starts with cold caches and pays its compilation" if out["cold_caches"] else
              "warm persistent compilation cache (--warm): each run loads its programs" if out["warm_cache"]
              else "--quick: caches kept warm between runs")
    lines = ["# Gradient tuning vs black-box tuners", "",
             f"fjsac-tune's default loss for the controller: paths {', '.join(loss['paths'])}, train k "
             f"{[round(k, 1) for k in loss['train_k']]} (+ guards {[round(k, 1) for k in loss['guard_k']]}), "
             f"{loss['members']} members, tie {loss['tie'] or 'none'}; the same start (paper gains), "
             f"parametrisation, bounds and simulator; {out['budget_seconds']:g} s per method and seed, compilation "
             f"included ({caches}), {out['seeds']} seeds, run seed by seed. The gradient methods run their "
             f"step-size schedule over the budget. After compilation a gradient costs "
             f"{costs['gradient_over_forward']:.2f} forward batches ({costs['gradient']:.1f} rollouts) and a "
             f"population step of {costs['chains']} chains {costs['population']:.1f} rollouts.", "",
             f"Held out: {', '.join(out['eval_paths'])}, each at {len(out['eval_k'])} stiffness values; ratios are "
             "tuned / paper gains, the worst over the paths (median over seeds).", "",
             "| method | median final loss (range) | first point [s] | budget used [s] | median rollouts | "
             "held-out worst overshoot | held-out worst RMS model error | held-out worst peak torque | "
             "seeds with a held-out divergence |", "|---|---|---|---|---|---|---|---|---|"]
    for method, entry in methods.items():
        med = entry["heldout"]["median"]
        rollouts = np.median([c[-1][2] if c else 0 for c in entry["curves"]])
        first = np.median([c[0][0] if c else np.nan for c in entry["curves"]])
        finals = entry["final_loss"]
        diverged = sum(any(p["summary"]["diverged_count"] for p in e.values()) for e in entry["heldout"]["per_seed"])
        lines.append(f"| {method} | {np.median(finals):.4f} ({min(finals):.4f}–{max(finals):.4f}) | {first:.1f} | "
                     f"{np.median(entry['seconds_used']):.0f} | {rollouts:.0f} | "
                     f"{_worst_ratio(med, 'worst_overshoot'):.3f}× | {_worst_ratio(med, 'model_error_rms'):.3f}× | "
                     f"{_worst_ratio(med, 'torque_peak'):.3f}× | {diverged} of {len(finals)} |")
    lines += ["", "Methods: " + "; ".join(f"**{m}**: {METHOD_DESCRIPTIONS[m]}" for m in methods) + ".", ""]
    ranked = sorted(methods, key=lambda m: _median_final(out, m))
    lines += ["## Verdict", "",
              "Ranking by median final loss: " + ", ".join(f"{m} ({_median_final(out, m):.4f})" for m in ranked) + ".",
              f"**{ranked[0]} wins** on final loss, {_margin(out, ranked)}.", ""]
    for method, v in out["verdict"].items():
        if math.isfinite(v["gradient_time_to_reach_s"]):
            lines.append(f"- vs **{method}**: its median final loss {v['their_median_final_loss']:.4f} took it "
                         f"{v['their_time_to_final_s']:.1f} s; the gradient tuner got there in "
                         f"{v['gradient_time_to_reach_s']:.1f} s ({v['speedup']:.1f}× as fast).")
        else:
            lines.append(f"- vs **{method}**: the gradient tuner did **not** reach its median final loss "
                         f"{v['their_median_final_loss']:.4f} within the budget (gradient: "
                         f"{v['gradient_final_loss']:.4f}).")
    if "gradient" in methods:
        lines += ["", "The gradient row is gradient-only: no black-box phase; its selection step only decides "
                  "which Adam chains continue (see `tuning/population.py`)."]
    path.write_text("\n".join(lines) + "\n")


def _margin(out: dict[str, Any], ranked: list[str]) -> str:
    if len(ranked) < 2:
        return "the only method run"
    a, b = _median_final(out, ranked[0]), _median_final(out, ranked[1])
    return f"{(1 - a / b) * 100:.0f} % below the runner-up {ranked[1]} ({b:.4f})"


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    return run_cli("fjsac-compare", build_parser(), run, argv, show="report.md",
                   cache=lambda args: args.warm or args.quick)


if __name__ == "__main__":
    raise SystemExit(main())
