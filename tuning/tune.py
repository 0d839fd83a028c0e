"""``fjsac-tune``: tune the adaptation gains by gradient descent, robustly over the plant's uncertainty."""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from fjsac_jax.devices import use_cpu_cores
from fjsac_jax.paths import add_path_option

from .optimizer import DEFAULT_LR

DEFAULT_TRAIN_K = [200.0, 350.0, 500.0, 650.0, 800.0]
#: Default optimiser steps per method (about 3 minutes of tuning on 2 CPU cores either way).
DEFAULT_ITERATIONS = {"population": 60, "adam": 120}
DEFAULT_EVAL_K = "150:900:25"


def parse_k_list(text: str) -> list[float]:
    """``"A:B:N"`` (N values geometrically spaced in [A, B]) or ``"k1,k2,..."``.

    Raises:
        ValueError: on malformed text or non-positive values.
    """
    text = text.strip()
    try:
        if ":" in text:
            a, b, n = text.split(":")
            a, b, n = float(a), float(b), int(n)
            if n < 1 or not 0 < a <= b:
                raise ValueError
            values = np.geomspace(a, b, n).tolist() if n > 1 else [a]
        else:
            values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise ValueError(f"stiffness list {text!r}: use 'A:B:N' (N log-spaced values) or 'k1,k2,...'") from None
    if not values or min(values) <= 0:
        raise ValueError(f"stiffness values must be > 0, got {text!r}")
    return values


#: With ``--uncertain``, the overshoot weight unless ``--loss`` sets it: over a box that
#: includes the payload the worst overshoot (at the heaviest corners) is the binding goal
#: (0.3× the paper's, against 0.5× for the RMS model error), and weight 1 stopped at
#: 0.32× with the RMS error at 0.32× (see ``docs/tuner_research.md``).
UNCERTAIN_OVERSHOOT_WEIGHT = 2.0


def parse_weights(items: list[str], defaults: dict[str, float] | None = None):
    """``["overshoot=1", "peak_torque=20"]`` → :class:`LossWeights` (unnamed ones: ``defaults``, else the class's)."""
    from .losses import LossWeights

    values = LossWeights(**(defaults or {}))._asdict()
    for item in items or []:
        for part in item.split(","):
            if not part:
                continue
            name, _, value = part.partition("=")
            if name not in values:
                raise ValueError(f"unknown loss weight {name!r}; allowed: {list(values)}")
            try:
                values[name] = float(value)
            except ValueError:
                raise ValueError(f"loss weight {name} needs a number, got {value!r}") from None
            if values[name] < 0:
                raise ValueError(f"loss weight {name} must be >= 0, got {value}")
    return LossWeights(**values)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-tune``."""
    p = argparse.ArgumentParser(
        prog="fjsac-tune",
        description="Tune DSAC/DMSAC adaptation gains with gradients of smooth overshoot, "
        "tracking and torque losses through the simulator, robustly over joint stiffness, "
        "and evaluate paper vs tuned gains on held-out stiffness values.",
    )
    p.add_argument("--controller", choices=("DSAC", "DMSAC"), default="DSAC")
    p.add_argument("--train-k", default=None,
                   help="train stiffness values, 'k1,k2,...' or 'A:B:N' (default 200,350,500,650,800)")
    p.add_argument("--eval-k", default=None,
                   help=f"held-out stiffness values, same forms (default {DEFAULT_EVAL_K}: 25 log-spaced)")
    p.add_argument("--loss", action="append", default=[], metavar="NAME=W",
                   help="loss weights, e.g. --loss overshoot=1,peak_torque=50 (repeatable); names: "
                   "overshoot tracking path oscillation effort peak_torque divergence torque_limit")
    p.add_argument("--guard-k", default="auto",
                   help="constraint-only guard stiffness values (peak torque, divergence): 'auto' = "
                   "0.6*min and 1.4*max of --train-k (a stability margin around the train range), "
                   "'none', or a list")
    p.add_argument("--aggregate", choices=("mean", "softmax", "cvar"), default="cvar",
                   help="robust aggregation over the train batch (default cvar)")
    p.add_argument("--cvar-alpha", type=float, default=0.6, help="CVaR level (default 0.6: worst 2 of 5)")
    p.add_argument("--softmax-temperature", type=float, default=10.0)
    p.add_argument("--method", choices=("population", "adam"), default="population",
                   help="'population' (default): --chains Adam chains vmapped in one update, step sizes on a "
                   "ladder, the worst replaced by copies of the best; 'adam': one chain with backtracking")
    p.add_argument("--chains", type=int, default=4, help="chains of the population method (default 4)")
    p.add_argument("--seed", type=int, default=0, help="seed of the population's step-size jitter and copies")
    p.add_argument("--iterations", type=int, default=None,
                   help="optimiser steps (default 60 for population, 120 for adam)")
    p.add_argument("--lr", type=float, default=None,
                   help="peak learning rate in log-gain units (default 0.6: the ladder's centre; 0.2 for adam)")
    p.add_argument("--init-gains", help="start from this gains JSON (default: the paper's)")
    p.add_argument("--tune", nargs="*", default=None,
                   help="gain fields/entries to tune (default all), e.g. gamma_pe sigma_e k_v")
    p.add_argument("--freeze", nargs="*", default=[], help="gain fields/entries to keep fixed")
    p.add_argument("--span", type=float, default=20.0, help="bounds [start/span, start*span] per gain")
    p.add_argument("--save-every", type=int, default=10, help="loss sampling: every n-th step (default 10)")
    p.add_argument("--duration", type=float, default=60.0, help="horizon in s")
    p.add_argument("--beta", type=float, default=0.0, help="reference-model velocity feed-in")
    p.add_argument("--checkpoint-every", type=int, default=5)
    p.add_argument("--pareto", type=int, default=0, metavar="N",
                   help="run N tunings over the torque-penalty weight and plot the front")
    p.add_argument("--out", default="results/tune", help="output folder (default results/tune)")
    p.add_argument("--resume", action="store_true", help="continue the run saved in --out")
    p.add_argument("--cpu-devices", type=int, default=0, metavar="N",
                   help="CPU devices the tuning members and the final sweep are split over "
                   "(default 0: one per core; 1 turns it off)")
    add_path_option(p)
    p.add_argument("--uncertain", nargs="+", default=None, metavar="NAME=LO:HI",
                   help="tune robustly over several parameters at once instead of stiffness alone, e.g. "
                   "k1=150:900 k2=150:900 payload=0:2 motor_inertia=0.8:1.2 (names: k, k1, k2, payload [kg], "
                   "motor_inertia, motor_inertia1, motor_inertia2 [factor on the default]); train members by a "
                   "seeded Latin hypercube, guard members at the box corners; the overshoot weight defaults to "
                   f"{UNCERTAIN_OVERSHOOT_WEIGHT:g} (--loss overshoot=W sets it)")
    p.add_argument("--train-samples", type=int, default=8,
                   help="train members of --uncertain (Latin hypercube, default 8)")
    p.add_argument("--eval-samples", type=int, default=64,
                   help="held-out members of --uncertain (fresh uniform sample, default 64; plus the box corners)")
    p.add_argument("--quick", action="store_true",
                   help="tiny run for tests: 20 s horizon, 2 train / 3 eval k, 4 iterations")
    return p


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    quick = args.quick
    settings = {
        "controller": args.controller,
        "train_k": parse_k_list(args.train_k) if args.train_k else ([200.0, 500.0] if quick else DEFAULT_TRAIN_K),
        "eval_k": parse_k_list(args.eval_k or ("180:850:3" if quick else DEFAULT_EVAL_K)),
        "guard_k": _guard_k(args.guard_k, args.train_k, quick),
        "weights": parse_weights(args.loss, {"overshoot": UNCERTAIN_OVERSHOOT_WEIGHT} if args.uncertain
                                 else None)._asdict(),
        "aggregate": args.aggregate,
        "cvar_alpha": args.cvar_alpha,
        "softmax_temperature": args.softmax_temperature,
        "method": args.method,
        "chains": args.chains if args.method == "population" else 1,
        "seed": args.seed,
        "iterations": args.iterations if args.iterations is not None else (
            4 if quick else DEFAULT_ITERATIONS[args.method]),
        "lr": args.lr if args.lr is not None else DEFAULT_LR[args.method],
        "init_gains": args.init_gains,
        "tune": args.tune,
        "freeze": args.freeze,
        "span": args.span,
        "save_every": args.save_every,
        "duration": 20.0 if quick and args.duration == 60.0 else args.duration,
        "beta": args.beta,
        "checkpoint_every": args.checkpoint_every,
        "pareto": args.pareto,
        "quick": quick,
        "path": args.path,
        "uncertain": None,
    }
    if args.uncertain:
        from .uncertainty import parse_uncertain

        if args.train_k or args.eval_k or args.guard_k != "auto":
            raise ValueError("--uncertain sets the train, guard and held-out members itself; "
                             "drop --train-k, --guard-k and --eval-k")
        for name in ("train_samples", "eval_samples"):
            if getattr(args, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
        settings["uncertain"] = {k: list(v) for k, v in parse_uncertain(args.uncertain).items()}
        settings["train_samples"] = args.train_samples
        settings["eval_samples"] = args.eval_samples
    if not settings["lr"] > 0:
        raise ValueError(f"--lr must be > 0, got {settings['lr']}")
    for name in ("iterations", "save_every", "checkpoint_every", "chains"):
        if settings[name] < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
    if settings["pareto"] < 0:
        raise ValueError("--pareto must be >= 0")
    return settings


def _guard_k(text: str, train_text: str | None, quick: bool) -> list[float]:
    if text == "none":
        return []
    if text != "auto":
        return parse_k_list(text)
    train = parse_k_list(train_text) if train_text else ([200.0, 500.0] if quick else DEFAULT_TRAIN_K)
    return [] if quick else [0.6 * min(train), 1.4 * max(train)]


def _versions() -> dict[str, str]:
    import jax
    import optax

    import fjsac_jax

    return {"fjsac_jax": fjsac_jax.__version__, "jax": jax.__version__, "optax": optax.__version__,
            "numpy": np.__version__, "python": platform.python_version(), "platform": platform.platform()}


def run(settings: dict[str, Any], out: Path, resume: bool) -> dict[str, Any]:
    """Tune, evaluate, write every output file; returns the evaluation dict."""
    import jax

    import fjsac_jax as fj
    from fjsac_jax.gains import write_json_atomic

    from .evaluate import GOAL, GOAL_UNCERTAIN, compare_to_goal, evaluate_gains, write_evaluation_markdown
    from .losses import LossWeights
    from .objective import make_objective
    from .optimizer import TuneResult, run_tuning
    from .parametrization import make_parametrization
    from .plots import plot_pareto, plot_tuning

    controller = settings["controller"]
    if settings["init_gains"]:
        init, file_controller = fj.load_gains(settings["init_gains"])
        if file_controller != controller:
            raise ValueError(f"{settings['init_gains']} holds {file_controller} gains, not {controller}")
    else:
        init = fj.paper_gains(controller)
    config = fj.SimConfig(duration=settings["duration"], controller=controller,
                          save_every=settings["save_every"], beta=settings["beta"])
    base = fj.default_plant()
    param = make_parametrization(init, controller, tune=settings["tune"], freeze=settings["freeze"],
                                 span=settings["span"], motor_inertias=base.motor_inertias, dt=config.dt)
    trajectory = fj.path_from_option(settings.get("path", "square"), settings["duration"], base)
    eval_plants = None
    if settings.get("uncertain"):
        from .uncertainty import plants_at, samples

        box = {k: tuple(v) for k, v in settings["uncertain"].items()}
        drawn = samples(box, settings["train_samples"], settings["eval_samples"], settings["seed"])
        settings["samples"] = drawn
        # The box corners guard the constraints (peak torque, divergence), as k = 120 and 1120 do
        # for stiffness-only tuning. Putting them into the CVaR as well was measured and was worse
        # on the held-out worst overshoot (0.47× against 0.32× the paper's).
        plants = plants_at(base, box, drawn["train"])
        guards = plants_at(base, box, drawn["guard"])
        eval_plants = plants_at(base, box, drawn["eval"])
        members = (f"uncertain {settings['uncertain']}: {len(drawn['train'])} Latin-hypercube train members, "
                   f"{len(drawn['guard'])} box-corner guards")
    else:
        plants = fj.plant_batch(base, stiffness=settings["train_k"])
        guards = fj.plant_batch(base, stiffness=settings["guard_k"]) if settings["guard_k"] else None
        members = f"train k = {settings['train_k']}, guard k = {settings['guard_k']}"
    print(f"fjsac-tune: {controller}, {param.free.sum()} free gains, {members}, path {settings.get('path', 'square')}, "
          f"{settings['iterations']} iterations -> {out}", file=sys.stderr)
    t0 = time.perf_counter()
    objective = make_objective(param, plants, config, aggregate_method=settings["aggregate"],
                               temperature=settings["softmax_temperature"], alpha=settings["cvar_alpha"],
                               guards=guards, trajectory=trajectory)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "run.json", {"settings": settings, "versions": _versions(),
                                         "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})

    def write_progress(result: TuneResult) -> None:
        write_json_atomic(out / "history.json", {"history": result.history, "best_loss": result.best_loss,
                                                 "free_entries": param.names})
        fj.save_gains(out / "gains.json", param.to_gains(jax.numpy.asarray(result.best_theta)), controller)

    weights = LossWeights(**settings["weights"])
    result = run_tuning(objective, iterations=settings["iterations"], lr=settings["lr"], weights=weights,
                        method=settings["method"], chains=settings["chains"], seed=settings["seed"],
                        checkpoint_dir=out, checkpoint_every=settings["checkpoint_every"],
                        resume=resume, on_checkpoint=write_progress)
    tune_seconds = time.perf_counter() - t0
    if result.interrupted:
        raise KeyboardInterrupt
    tuned = param.to_gains(jax.numpy.asarray(result.best_theta))
    print("evaluating paper vs tuned gains on held-out stiffness ...", file=sys.stderr)
    eval_config = config.replace(save_every=1)
    paper_eval = evaluate_gains(init, settings["eval_k"], eval_config, plants=eval_plants, trajectory=trajectory)
    tuned_eval = evaluate_gains(tuned, settings["eval_k"], eval_config, plants=eval_plants, trajectory=trajectory)
    evaluation = {
        "stiffness": paper_eval["stiffness"], "train_k": settings["train_k"], "controller": controller,
        "path": settings.get("path", "square"), "uncertain": settings.get("uncertain"),
        "samples": settings.get("samples"), "seed": settings["seed"],
        "start_gains": "paper" if not settings["init_gains"] else settings["init_gains"],
        "paper": paper_eval, "tuned": tuned_eval, "comparison": compare_to_goal(paper_eval, tuned_eval,
                                      GOAL_UNCERTAIN if eval_plants is not None else GOAL),
        "tune_seconds": tune_seconds,
        "iterations_done": len(result.history),
    }
    write_json_atomic(out / "evaluation.json", evaluation)
    write_evaluation_markdown(out / "evaluation.md", evaluation, init, tuned)
    if eval_plants is None:
        k_show = min(settings["eval_k"], key=lambda k: abs(k - 200.0))
        show_plant, where = fj.default_plant(k_show), f"k = {k_show:.0f} N·m/rad"
    else:  # the held-out member where the paper gains follow the model worst
        worst = int(np.argmax(paper_eval["metrics"]["model_error_rms"]))
        show_plant = jax.tree_util.tree_map(lambda a: np.asarray(a)[worst], eval_plants)
        where = "the paper gains' worst held-out member"
    show_config = eval_config.replace(save_every=10)
    shown = fj.simulate(show_plant, tuned, show_config, trajectory=trajectory)
    shown_paper = fj.simulate(show_plant, init, show_config, trajectory=trajectory)
    evaluation["trajectory_title"] = f"path {settings.get('path', 'square')} at {where}"
    plot_tuning(out / "tuning.png", result.history, evaluation, shown, paper_rollout=shown_paper)
    if settings["pareto"]:
        points = []
        n = settings["pareto"]
        torque_weights = np.geomspace(1.0, 500.0, n) if n > 1 else [weights.peak_torque]
        for i, w in enumerate(torque_weights):
            print(f"pareto run {i + 1}/{len(torque_weights)}: peak_torque weight {w:g}", file=sys.stderr)
            sub = out / "pareto" / f"run_{i:02d}"
            r = run_tuning(objective, iterations=settings["iterations"], lr=settings["lr"],
                           method=settings["method"], chains=settings["chains"], seed=settings["seed"],
                           weights=weights._replace(peak_torque=float(w)), checkpoint_dir=None)
            g = param.to_gains(jax.numpy.asarray(r.best_theta))
            sub.mkdir(parents=True, exist_ok=True)
            fj.save_gains(sub / "gains.json", g, controller)
            ev = evaluate_gains(g, settings["eval_k"], eval_config)
            points.append({"torque_weight": float(w), "summary": ev["summary"], "gains": str(sub / "gains.json")})
        write_json_atomic(out / "pareto.json", {"points": points, "paper": paper_eval["summary"]})
        plot_pareto(out / "pareto.png", points, paper_eval)
    return evaluation


def _print_summary(evaluation: dict[str, Any]) -> None:
    comp = evaluation["comparison"]
    paper, tuned = evaluation["paper"]["summary"], evaluation["tuned"]["summary"]
    print(f"\n{'held-out metric (worst over members)':38s} {'paper':>10s} {'tuned':>10s} {'ratio':>7s}  goal")
    for name in ("worst_overshoot", "model_error_rms", "torque_peak", "residual_oscillation",
                 "path_error_rms", "deflection_peak"):
        goal = comp["goal"].get(name)
        if name not in comp["checks"] and np.isnan(paper[name]):
            print(f"{name:38s} {'n/a':>10s} {'n/a':>10s} {'':7s}  (does not apply to this path)")
            continue
        mark = "" if goal is None else (f"<= {goal:g}  " + ("ok" if comp["checks"][name] else "MISSED"))
        print(f"{name:38s} {paper[name]:10.5f} {tuned[name]:10.5f} {comp['ratios'][name]:7.3f}  {mark}")
    print(f"{'diverged (of ' + str(len(evaluation['stiffness'])) + ')':38s} {paper['diverged_count']:10d} "
          f"{tuned['diverged_count']:10d}")
    print(f"goal met: {comp['goal_met']}   (tuning {evaluation['tune_seconds']:.0f} s)")


def _read_settings(path: Path) -> dict[str, Any]:
    """The settings saved in a run's ``run.json``; a corrupted file is refused by name."""
    advice = f"delete {path.parent} (or choose another --out) to start again"
    try:
        stored = json.loads(path.read_text())["settings"]
        if not isinstance(stored, dict):
            raise TypeError("settings is not an object")
        missing = {"controller", "train_k", "eval_k", "iterations", "weights"} - set(stored)
        if missing:
            raise KeyError(", ".join(sorted(missing)))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"--resume: {path} is not a valid run file ({type(exc).__name__}: {exc}); {advice}") from None
    # Runs saved before the population method existed used one Adam chain.
    stored.setdefault("method", "adam")
    stored.setdefault("chains", 1)
    stored.setdefault("seed", 0)
    stored.setdefault("path", "square")
    stored.setdefault("uncertain", None)
    return stored


def _check_resumable(out: Path, settings: dict[str, Any]) -> None:
    """Refuse a resume, before anything is written, if a saved file of the run is corrupted."""
    from .checkpoint import CHECKPOINT_NAME, inspect_checkpoint

    history = out / "history.json"
    if history.exists():
        try:
            data = json.loads(history.read_text())
            if not isinstance(data, dict) or not isinstance(data.get("history"), list):
                raise TypeError("no 'history' list")
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, TypeError) as exc:
            raise ValueError(f"--resume: {history} is not a valid history file ({type(exc).__name__}: {exc}); "
                             f"delete {out} (or choose another --out) to start again") from None
    meta = inspect_checkpoint(out / CHECKPOINT_NAME)
    if meta.get("method") != settings["method"]:
        raise ValueError(f"--resume: {out / CHECKPOINT_NAME} holds a {meta.get('method')!r} run, run.json a "
                         f"{settings['method']!r} one; delete {out} to start again")


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    out = Path(args.out)
    try:
        use_cpu_cores(args.cpu_devices or None)
        settings = _settings(args)
        if args.resume:
            saved = out / "run.json"
            if not saved.exists():
                raise ValueError(f"--resume: {saved} not found")
            stored = _read_settings(saved)
            _check_resumable(out, stored)
            if args.iterations is not None:
                stored["iterations"] = args.iterations
            settings = stored
        evaluation = run(settings, out, args.resume)
    except ValueError as exc:
        print(f"fjsac-tune: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fjsac-tune: interrupted; gains.json, history.json and the checkpoint in {out} are saved "
              "(continue with --resume)", file=sys.stderr)
        return 130
    _print_summary(evaluation)
    print(f"wrote {out}/gains.json, history.json, evaluation.json, evaluation.md, tuning.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
