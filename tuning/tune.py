"""``fjsac-tune``: tune the adaptation gains, robustly over the arm's uncertainty and over paths."""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from fjsac_jax.commands.flags import (
    add_loop_options,
    add_path_option,
    add_plant_option,
    parse_k_list,
    parse_k_range,
    plant_from_option,
)
from fjsac_jax.compilation import use_compilation_cache
from fjsac_jax.devices import use_cpu_cores
from fjsac_jax.stability import sampling_limit

from .members import GUARD_FACTORS, default_held_out_paths, held_out_stiffness, train_stiffness
from .optimizer import DEFAULT_LR, METHODS

#: When this module was imported (the command's start): the first step's latency is measured from it.
PROCESS_START = time.perf_counter()

#: The stiffness range tuned for unless ``--k-range`` says otherwise [N·m/rad].
DEFAULT_K_RANGE = (150.0, 900.0)
#: Train stiffness values over the range, its two ends included.
DEFAULT_TRAIN_POINTS = 4
#: Held-out stiffness values (centres of equal log bins of the range, so never a train value).
DEFAULT_EVAL_POINTS = 25
#: The paths tuned on unless ``--path`` is given.
DEFAULT_PATHS = ["square"]
#: Gain entries tied together unless ``--tie`` says otherwise: the x and y entries of every gain
#: (as the paper's are) and the two joints' K_v. Untied, the tuner fits the tuned path's geometry
#: (entries 80× apart) and the gains diverge on other paths (``docs/tuner_research.md``).
DEFAULT_TIE = ["axes", "joints"]
#: Default method per controller: the population of Adam chains on the simulator's gradient, which runs on
#: the core dependencies. In ``fjsac-compare`` (median final loss, 3 seeds, 180 s each) it won for DSAC
#: (19 tied gains) by 4 % over CMA-ES and tied it for DMSAC (7 gains, 0.02 % behind).
DEFAULT_METHOD = {"DSAC": "population", "DMSAC": "population"}
#: Default optimiser steps per method (CMA-ES: generations).
DEFAULT_ITERATIONS = {"population": 60, "adam": 120, "cmaes": 150}
#: With ``--uncertain``, the overshoot weight unless ``--loss`` sets it: over a box that
#: includes the payload the worst overshoot (at the heaviest corners) is the binding goal
#: (see ``docs/tuner_research.md``).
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
            if not np.isfinite(values[name]) or values[name] < 0:
                raise ValueError(f"loss weight {name} must be a finite number >= 0, got {value}")
    return LossWeights(**values)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-tune``."""
    p = argparse.ArgumentParser(
        prog="fjsac-tune",
        description="Tune DSAC/DMSAC adaptation gains for the stiffness range of your arm, robustly over "
        "it and over the paths you give, and check paper vs tuned gains on held-out stiffness values "
        "and on paths the tuning never saw (with each gain set's stable stiffness edge).",
    )
    p.add_argument("--controller", choices=("DSAC", "DMSAC"), default="DSAC")
    p.add_argument("--k-range", default=None, metavar="LO:HI",
                   help=f"joint stiffness range of your arm [N·m/rad] (default {DEFAULT_K_RANGE[0]:g}:"
                   f"{DEFAULT_K_RANGE[1]:g}); the train values span it, ends included, the held-out values lie "
                   "between them")
    p.add_argument("--train-points", type=int, default=DEFAULT_TRAIN_POINTS,
                   help=f"train stiffness values over --k-range (default {DEFAULT_TRAIN_POINTS}, log-spaced)")
    p.add_argument("--train-k", default=None,
                   help="explicit train stiffness values instead, 'k1,k2,...' or 'A:B:N'")
    p.add_argument("--eval-k", default=None,
                   help=f"explicit held-out stiffness values (default: {DEFAULT_EVAL_POINTS} log-bin centres of "
                   "--k-range)")
    add_path_option(p, multiple=True, default=DEFAULT_PATHS)
    add_plant_option(p)
    p.add_argument("--eval-path", action="append", default=None, metavar="PATH",
                   help="held-out path to check the gains on (repeatable; default: each tuned path reversed, and "
                   "the circle both ways); 'none' checks the tuned paths only")
    p.add_argument("--require", action="append", default=[], metavar="NAME=LIMIT",
                   help="your requirements, checked on every path: NAME=0.1x (a ratio to the paper gains) or "
                   "NAME=VALUE (mm; N·m for torque; mrad for deflection); names: overshoot model_error "
                   "path_error oscillation torque deflection, e.g. --require overshoot=0.1x,torque=30")
    p.add_argument("--loss", action="append", default=[], metavar="NAME=W",
                   help="loss weights, e.g. --loss overshoot=1,peak_torque=50 (repeatable); names: "
                   "overshoot tracking path oscillation effort peak_torque divergence torque_limit")
    p.add_argument("--guard-k", default="auto",
                   help=f"constraint-only guard stiffness values (peak torque, divergence): 'auto' = "
                   f"{GUARD_FACTORS[0]:g}*min and {GUARD_FACTORS[1]:g}*max of the train values (a stability "
                   "margin around the range), 'none', or a list")
    p.add_argument("--aggregate", choices=("mean", "softmax", "cvar"), default="cvar",
                   help="robust aggregation over the train members (default cvar)")
    p.add_argument("--cvar-alpha", type=float, default=0.6,
                   help="CVaR level (default 0.6: the mean of the worst 40 %% of the train members)")
    p.add_argument("--softmax-temperature", type=float, default=10.0)
    p.add_argument("--method", choices=METHODS, default=None,
                   help="'population': Adam chains on gradients through the simulator, vmapped in one update; "
                   "'adam': one chain with backtracking; 'cmaes': pycma's CMA-ES, each generation one vmapped "
                   "batch (needs the compare extra); default: the winner of fjsac-compare for the controller "
                   f"({', '.join(f'{c}: {m}' for c, m in DEFAULT_METHOD.items())})")
    p.add_argument("--chains", type=int, default=4, help="chains of the population method (default 4)")
    p.add_argument("--seed", type=int, default=0, help="seed of the population's jitter, CMA-ES and the samples")
    p.add_argument("--iterations", type=int, default=None,
                   help="optimiser steps (default: population 60, adam 120, cmaes 150 generations)")
    p.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                   help="stop tuning after this many seconds (compilation included)")
    p.add_argument("--lr", type=float, default=None,
                   help="peak learning rate in log-gain units (population 0.6, adam 0.2); CMA-ES: initial σ (0.3)")
    p.add_argument("--init-gains", help="start from this gains JSON (default: the paper's)")
    p.add_argument("--tune", nargs="*", default=None,
                   help="gain fields/entries to tune (default all), e.g. gamma_pe sigma_e k_v")
    p.add_argument("--freeze", nargs="*", default=[], help="gain fields/entries to keep fixed")
    p.add_argument("--tie", nargs="*", default=None, choices=("axes", "joints"),
                   help="tie the x and y entries of every gain ('axes', as the paper's gains are) and/or the two "
                   f"joints' K_v ('joints'); default: {' '.join(DEFAULT_TIE) or 'none'}; --tie with no value "
                   "ties nothing")
    p.add_argument("--span", type=float, default=20.0, help="bounds [start/span, start*span] per gain")
    p.add_argument("--kv-floor", default="auto", metavar="auto|none|K",
                   help="lowest joint damping K_v the tuner may reach [N·m·s/rad]: 'auto' keeps the motor-damping "
                   "rate K_v/J_m >= 150 1/s for DSAC, 80 1/s for DMSAC (K_v >= 15 and 8 on the SPEC arm; lower K_v "
                   "tracks the tuned path better but loses stability on other paths), 'none' leaves only --span, "
                   "or a value")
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
    p.add_argument("--uncertain", nargs="+", default=None, metavar="NAME=LO:HI",
                   help="tune robustly over several parameters at once instead of stiffness alone, e.g. "
                   "k1=150:900 k2=150:900 payload=0:2 motor_inertia=0.8:1.2 (names: k, k1, k2, payload [kg], "
                   "motor_inertia, motor_inertia1, motor_inertia2 [factor on the default]); train members by a "
                   "seeded Latin hypercube that touches every face of the box, guard members at its corners; the "
                   f"overshoot weight defaults to {UNCERTAIN_OVERSHOOT_WEIGHT:g} (--loss overshoot=W sets it)")
    p.add_argument("--uncertain-from", default=None, metavar="identification.json",
                   help="tune over what a fjsac-identify fit left uncertain: each estimate ± --sigmas standard "
                   "errors (clipped to physical values) is a range of --uncertain; use with --plant plant.json")
    p.add_argument("--sigmas", type=float, default=3.0, help="half-width of --uncertain-from's ranges in standard "
                   "errors (default 3)")
    p.add_argument("--train-samples", type=int, default=8,
                   help="train plants of --uncertain (Latin hypercube, default 8)")
    p.add_argument("--eval-samples", type=int, default=64,
                   help="held-out plants of --uncertain (fresh uniform sample, default 64; plus the box corners)")
    p.add_argument("--noise-samples", type=int, default=None, metavar="N",
                   help="noise keys per train member on a noisy loop (common random numbers: fixed keys, so the "
                   "loss is a deterministic function of the gains; default 2 with noise or a disturbance, else 1); "
                   "the held-out check draws fresh keys")
    add_loop_options(p, seed=False)
    p.add_argument("--quick", action="store_true",
                   help="tiny run for tests: 20 s horizon, 2 train / 3 held-out k, 4 iterations, short edge sweeps")
    return p


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    """The run's settings from the flags, validated (``ValueError`` naming the flag)."""
    from .evaluate import EDGE_SWEEP, parse_requirements

    quick = args.quick
    method = args.method or DEFAULT_METHOD[args.controller]
    if method == "cmaes" and importlib.util.find_spec("cma") is None:
        raise ValueError("--method cmaes needs pycma, which is not installed: pip install -e '.[compare]', "
                         "or use --method population (the default) or adam")
    k_range = parse_k_range(args.k_range) if args.k_range else ((200.0, 500.0) if quick else DEFAULT_K_RANGE)
    if args.train_points < 1:
        raise ValueError(f"--train-points must be >= 1, got {args.train_points}")
    train_k = parse_k_list(args.train_k) if args.train_k else train_stiffness(k_range, 2 if quick else
                                                                              args.train_points)
    eval_k = parse_k_list(args.eval_k) if args.eval_k else held_out_stiffness(k_range, 3 if quick else
                                                                              DEFAULT_EVAL_POINTS)
    paths = list(args.path or DEFAULT_PATHS)
    if len(set(paths)) != len(paths):
        raise ValueError(f"--path names a path twice: {paths}")
    eval_paths = args.eval_path if args.eval_path is not None else default_held_out_paths(paths)
    eval_paths = [] if eval_paths == ["none"] else [p for p in eval_paths if p not in paths]
    if quick and args.eval_path is None:
        eval_paths = eval_paths[:1]
    settings = {
        "controller": args.controller,
        "k_range": list(k_range),
        "train_k": train_k,
        "eval_k": eval_k,
        "guard_k": _guard_k(args.guard_k, train_k, quick),
        "paths": paths,
        "eval_paths": eval_paths,
        "plant": args.plant,
        "edge_sweep": [10.0, 10000.0, 7] if quick else list(EDGE_SWEEP),
        "require": parse_requirements(args.require),
        "weights": parse_weights(args.loss, {"overshoot": UNCERTAIN_OVERSHOOT_WEIGHT}
                                 if args.uncertain or args.uncertain_from else None)._asdict(),
        "aggregate": args.aggregate,
        "cvar_alpha": args.cvar_alpha,
        "softmax_temperature": args.softmax_temperature,
        "method": method,
        "chains": args.chains if method == "population" else 1,
        "seed": args.seed,
        "iterations": args.iterations if args.iterations is not None else (4 if quick else DEFAULT_ITERATIONS[method]),
        "time_budget": args.time_budget,
        "lr": args.lr if args.lr is not None else DEFAULT_LR[method],
        "init_gains": args.init_gains,
        "tune": args.tune,
        "freeze": args.freeze,
        "tie": list(DEFAULT_TIE if args.tie is None else args.tie),
        "kv_floor": _kv_floor(args.kv_floor),
        "span": args.span,
        "save_every": args.save_every,
        "duration": 20.0 if quick and args.duration == 60.0 else args.duration,
        "beta": args.beta,
        "checkpoint_every": args.checkpoint_every,
        "pareto": args.pareto,
        "quick": quick,
        "uncertain": None,
    }
    if args.uncertain and args.uncertain_from:
        raise ValueError("give --uncertain or --uncertain-from, not both")
    if args.uncertain or args.uncertain_from:
        from .uncertainty import box_from_identification, parse_uncertain, samples

        if args.train_k or args.eval_k or args.k_range or args.guard_k != "auto":
            raise ValueError("--uncertain sets the train, guard and held-out members itself; "
                             "drop --k-range, --train-k, --guard-k and --eval-k")
        for name in ("train_samples", "eval_samples"):
            if getattr(args, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
        if args.uncertain_from:
            if not args.sigmas > 0:
                raise ValueError(f"--sigmas must be > 0, got {args.sigmas}")
            box = box_from_identification(args.uncertain_from, plant_from_option(args.plant), args.sigmas)
            settings["uncertain_from"] = {"file": args.uncertain_from, "sigmas": args.sigmas}
        else:
            box = parse_uncertain(args.uncertain)
        settings["uncertain"] = {k: list(v) for k, v in box.items()}
        settings["train_samples"] = args.train_samples
        settings["eval_samples"] = args.eval_samples
        settings["samples"] = samples(box, args.train_samples, args.eval_samples, args.seed)
        settings["train_k"] = settings["eval_k"] = settings["guard_k"] = None
        settings["k_range"] = None
    settings["loop"] = _loop_settings(args)
    if not settings["lr"] > 0:
        raise ValueError(f"--lr must be > 0, got {settings['lr']}")
    if settings["time_budget"] is not None and not settings["time_budget"] > 0:
        raise ValueError(f"--time-budget must be > 0 seconds, got {settings['time_budget']}")
    if not 0.0 <= settings["cvar_alpha"] < 1.0:
        raise ValueError(f"--cvar-alpha must be in [0, 1), got {settings['cvar_alpha']}")
    for name in ("iterations", "save_every", "checkpoint_every", "chains"):
        if settings[name] < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
    if settings["pareto"] < 0:
        raise ValueError("--pareto must be >= 0")
    return settings


#: Key streams of a noisy loop's draws (see fjsac_jax.loop.member_keys): train sample s, guards, held-out.
TRAIN_KEY_STREAM, GUARD_KEY_STREAM, HELD_OUT_KEY_STREAM = 100, 200, 300


def _loop_settings(args: argparse.Namespace) -> dict[str, Any] | None:
    """The realistic loop of the flags, as JSON-ready settings (None: the ideal loop)."""
    from fjsac_jax.commands.flags import loop_from_args

    loop, config, _ = loop_from_args(args, 1e-3)
    if loop is None and "control_period" not in config and not config["delay"]:
        if args.noise_samples is not None:
            raise ValueError("--noise-samples needs a noisy loop (--noise or --disturbance)")
        return None
    noisy = loop is not None and any(float(getattr(loop, n)) > 0 for n in
                                     ("noise_pos", "noise_vel", "noise_motor_vel", "disturbance"))
    samples = args.noise_samples if args.noise_samples is not None else (2 if noisy else 1)
    if samples < 1:
        raise ValueError(f"--noise-samples must be >= 1, got {samples}")
    h = config.get("control_period") or 1e-3
    inertia = float(np.min(np.asarray(plant_from_option(args.plant).motor_inertias)))
    return {"settings": None if loop is None else {k: np.asarray(v).tolist() for k, v in loop._asdict().items()},
            "control_period": config.get("control_period"), "delay": config["delay"], "noise_samples": samples,
            # The start's K_v: at most half the sampled motor-damping loop's limit (see _stable_start).
            "k_v_sampling_limit": sampling_limit(config["delay"]) * inertia / h,
            "seed": args.seed, "key_streams": {"train": [TRAIN_KEY_STREAM + i for i in range(samples)],
                                               "guard": GUARD_KEY_STREAM, "held_out": HELD_OUT_KEY_STREAM}}


def loop_of(settings: dict[str, Any]):
    """The :class:`~fjsac_jax.LoopSettings` of a run's settings (None: ideal)."""
    import fjsac_jax as fj

    loop = settings.get("loop")
    if loop is None:
        return None
    return fj.loop_settings(**loop["settings"]) if loop["settings"] else fj.ideal_loop()


def _kv_floor(text: str) -> str | float | None:
    if text in ("auto", "none"):
        return None if text == "none" else "auto"
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"--kv-floor takes auto, none or a value > 0 [N·m·s/rad], got {text!r}")
    return value


def build_parametrization(settings: dict[str, Any], init, base, dt: float):
    """The tuned gain entries of ``settings``: free, frozen and tied entries, span and K_v floor."""
    from .parametrization import make_parametrization

    return make_parametrization(init, settings["controller"], tune=settings["tune"], freeze=settings["freeze"],
                                span=settings["span"], tie=settings["tie"], floors=_floors(settings, base),
                                motor_inertias=base.motor_inertias, dt=dt)


def _floors(settings: dict[str, Any], base) -> dict[str, float]:
    """The K_v floor of the run per joint (empty with ``--kv-floor none``)."""
    from .parametrization import joint_damping_floor

    floor = settings.get("kv_floor", "auto")
    if floor is None:
        return {}
    if floor == "auto":
        inertia = np.asarray(base.motor_inertias, float)
        box = settings.get("uncertain") or {}
        for name, (lo, _) in box.items():  # the lightest motor of an uncertain box sets it
            if name in ("motor_inertia", "motor_inertia1"):
                inertia[0] *= lo
            if name in ("motor_inertia", "motor_inertia2"):
                inertia[1] *= lo
        values = joint_damping_floor(inertia, settings["controller"])
    else:
        values = np.full(2, float(floor))
    return {f"k_v[{i}]": float(v) for i, v in enumerate(values)}


def _guard_k(text: str, train: list[float], quick: bool) -> list[float]:
    if text == "none":
        return []
    if text != "auto":
        return parse_k_list(text)
    return [] if quick else [GUARD_FACTORS[0] * min(train), GUARD_FACTORS[1] * max(train)]


def _versions() -> dict[str, str]:
    import jax
    import optax

    import fjsac_jax

    out = {"fjsac_jax": fjsac_jax.__version__, "jax": jax.__version__, "optax": optax.__version__,
           "numpy": np.__version__, "python": platform.python_version(), "platform": platform.platform(),
           "devices": [str(d) for d in jax.devices()]}
    try:
        import cma

        out["cma"] = cma.__version__
    except ImportError:
        pass
    return out


def loss_definition(settings: dict[str, Any], members, param, objective) -> dict[str, Any]:
    """What the loss is, in full: members, normalisation, aggregation, weights, limits, parametrisation."""
    lower, upper = param.theta_bounds()
    return {
        "members": members.table,
        "train_members": int(objective.num_train),
        "aggregate": settings["aggregate"], "cvar_alpha": settings["cvar_alpha"],
        "softmax_temperature": settings["softmax_temperature"],
        "weights": settings["weights"],
        "normalisation": "each performance term divided by the starting gains' value on the same member",
        "performance": "aggregate over the train members of the weighted normalised terms "
                       "(overshoot, tracking, path, oscillation, effort)",
        "constraints": "on every member (train and guard): peak_torque weight x relu(peak torque / the starting "
                       "gains' peak on that member - torque_limit)^2, plus the divergence weight per diverged member",
        "start_peak_torque": np.asarray(objective.reference.peak_torque).tolist(),
        "parametrisation": {"free": param.names, "tie": settings["tie"], "span": settings["span"],
                            "kv_floor": settings.get("kv_floor"), "log_bounds": [lower.tolist(), upper.tolist()]},
        "simulation": {"duration": settings["duration"], "save_every": settings["save_every"],
                       "beta": settings["beta"], "dt": 1e-3},
        "loop": settings.get("loop") or "ideal (SPEC §6)",
    }


def run(settings: dict[str, Any], out: Path, resume: bool) -> dict[str, Any]:
    """Tune, evaluate, write every output file; returns the evaluation dict."""
    import jax

    import fjsac_jax as fj
    from fjsac_jax.gains import write_json_atomic

    from .evaluate import evaluate_held_out, write_evaluation_markdown
    from .losses import LossWeights
    from .members import build_members
    from .objective import make_objective
    from .optimizer import TuneResult, run_tuning

    controller = settings["controller"]
    loop = settings.get("loop") or {}
    config = fj.SimConfig(duration=settings["duration"], controller=controller,
                          save_every=settings["save_every"], beta=settings["beta"],
                          control_period=loop.get("control_period"), delay=loop.get("delay", 0))
    base = plant_from_option(settings.get("plant"))
    paper = _start_gains(settings)
    init = _stable_start(paper, settings, base, config)
    param = build_parametrization(settings, init, base, config.dt)
    members = build_members(settings, base)
    print(f"fjsac-tune: {controller}, {param.size} free gains, {members.description}, method {settings['method']}, "
          f"{settings['iterations']} {'generations' if settings['method'] == 'cmaes' else 'iterations'} -> {out}",
          file=sys.stderr)
    t0 = time.perf_counter()
    objective = make_objective(param, members.train, config, aggregate_method=settings["aggregate"],
                               temperature=settings["softmax_temperature"], alpha=settings["cvar_alpha"],
                               guards=members.guards)
    out.mkdir(parents=True, exist_ok=True)
    arm = {"file": settings.get("plant"), "values": fj.plant_to_dict(base)}
    write_json_atomic(out / "run.json", {"settings": settings, "plant": arm,
                                         "loss": loss_definition(settings, members, param, objective),
                                         "versions": _versions(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})

    def write_progress(result: TuneResult) -> None:
        write_json_atomic(out / "history.json", {"history": result.history, "best_loss": result.best_loss,
                                                 "free_entries": param.names})
        fj.save_gains(out / "gains.json", param.to_gains(jax.numpy.asarray(result.best_theta)), controller)

    weights = LossWeights(**settings["weights"])
    first_step: list[float] = []

    def on_iteration(row: dict[str, Any]) -> None:
        if not first_step:
            first_step.append(time.perf_counter() - PROCESS_START)
            print(f"first step done {first_step[0]:.1f} s after the command started", file=sys.stderr)

    result = run_tuning(objective, iterations=settings["iterations"], lr=settings["lr"], weights=weights,
                        method=settings["method"], chains=settings["chains"], seed=settings["seed"],
                        checkpoint_dir=out, checkpoint_every=settings["checkpoint_every"], resume=resume,
                        on_checkpoint=write_progress, time_budget=settings["time_budget"],
                        on_iteration=on_iteration)
    tune_seconds = time.perf_counter() - t0
    if result.interrupted:
        raise KeyboardInterrupt
    tuned = param.to_gains(jax.numpy.asarray(result.best_theta))
    print("checking paper vs tuned gains on held-out stiffness values and paths ...", file=sys.stderr)
    eval_config = config.replace(save_every=1)
    realistic = settings.get("loop") is not None
    held = evaluate_held_out(paper, tuned, members.held_out, eval_config, settings["require"],
                             reference_config=eval_config.replace(control_period=None, delay=0) if realistic
                             else None)
    evaluation = _evaluation(settings, held, tune_seconds, result)
    evaluation["first_step_seconds"] = first_step[0] if first_step else None
    evaluation["plant"] = arm
    evaluation["compilation_cache"] = _cache_dir()
    write_json_atomic(out / "evaluation.json", evaluation)
    write_evaluation_markdown(out / "evaluation.md", evaluation, init, tuned)
    _plot(out, settings, members, evaluation, result, init, tuned, eval_config)
    if settings["pareto"]:
        _pareto(out, settings, objective, param, weights, members, init, eval_config)
    return evaluation


def _cache_dir() -> str | None:
    import jax

    return jax.config.jax_compilation_cache_dir if jax.config.jax_enable_compilation_cache else None


def _start_gains(settings: dict[str, Any]):
    import fjsac_jax as fj

    controller = settings["controller"]
    if not settings["init_gains"]:
        return fj.paper_gains(controller)
    init, file_controller = fj.load_gains(settings["init_gains"])
    if file_controller != controller:
        raise ValueError(f"{settings['init_gains']} holds {file_controller} gains, not {controller}")
    return init


def _stable_start(paper, settings: dict[str, Any], base, config):
    """The start of the tune: the paper's (or --init-gains) gains, K_v brought under a sampled loop's limit.

    A control period h with a delay of D periods keeps the motor-damping loop stable only while
    ``K_v h / J_m`` stays under :func:`sampling_limit`; the paper's K_v = 120 breaks it at 500 Hz. The start
    takes half that limit on the lighter motor (and records it), and the tune moves on from there.
    """
    loop = settings.get("loop")
    if loop is None or config.control_every == 1 and not config.delay:
        return paper
    k_v = np.minimum(np.broadcast_to(np.asarray(paper.k_v, float), (2,)), 0.5 * loop["k_v_sampling_limit"])
    return paper._replace(k_v=k_v)


def _evaluation(settings: dict[str, Any], held: dict[str, Any], tune_seconds: float, result) -> dict[str, Any]:
    """``evaluation.json``: the held-out check of every path, plus the tuned paths' worst case at the top level."""
    tuned_paths = [p for p in held["paths"] if p["tuned_on"]]
    first = tuned_paths[0]
    return {
        "controller": settings["controller"], "method": settings["method"], "path": settings["paths"][0],
        "paths": settings["paths"], "eval_paths": settings["eval_paths"], "stiffness": first["stiffness"],
        "k_range": settings.get("k_range"), "train_k": settings["train_k"], "uncertain": settings.get("uncertain"),
        "samples": settings.get("samples"), "seed": settings["seed"],
        "start_gains": settings["init_gains"] or "paper",
        "paper": first["paper"], "tuned": first["tuned"], "ratios": first["ratios"],
        "held_out": held, "tune_seconds": tune_seconds, "iterations_done": len(result.history),
        "loop": _loop_summary(settings),
    }


def _loop_summary(settings: dict[str, Any]) -> dict[str, Any] | None:
    """The loop of a run, for the reports: its settings, and what the paper column means on it."""
    loop = settings.get("loop")
    if loop is None:
        return None
    from fjsac_jax.loop import describe_loop

    text = describe_loop(loop_of(settings), loop["control_period"], loop["delay"], 1e-3)
    return {**loop, "description": text,
            "reference": "paper gains on the ideal loop (SPEC §6); tuned gains on this loop with fresh noise keys "
                         f"(stream {loop['key_streams']['held_out']} of seed {loop['seed']})"}


def _plot(out: Path, settings, members, evaluation, result, init, tuned, eval_config) -> None:
    """``tuning.png``: the run at a glance, with the tuned path at its worst corner."""
    import jax

    import fjsac_jax as fj

    from .plots import plot_tuning

    first = evaluation["held_out"]["paths"][0]
    worst = int(np.argmax(np.nan_to_num(first["paper"]["metrics"]["model_error_rms"], posinf=0.0)))
    plants = members.held_out.members.plant
    show_plant = jax.tree_util.tree_map(lambda a: np.asarray(a)[members.held_out.slices[0][0]][worst], plants)
    path = members.paths[first["path"]]
    show_config = eval_config.replace(save_every=10)
    shown = fj.simulate(show_plant, tuned, show_config, trajectory=path)
    shown_paper = fj.simulate(show_plant, init, show_config, trajectory=path)
    k = np.asarray(show_plant.stiffness)
    where = f"k = {k[0]:.0f} N·m/rad" if k[0] == k[1] else f"k = {k[0]:.0f}, {k[1]:.0f} N·m/rad"
    if settings.get("uncertain"):
        where += f", payload {float(show_plant.payload_mass):.2f} kg"
    evaluation["trajectory_title"] = f"{first['path']} at {where} (the paper gains' worst held-out plant)"
    plot_tuning(out / "tuning.png", result.history, evaluation, shown, paper_rollout=shown_paper)


def _pareto(out: Path, settings, objective, param, weights, members, init, eval_config) -> None:
    """``--pareto N``: N tunings over the peak-torque weight, each checked on the held-out members."""
    import jax

    import fjsac_jax as fj
    from fjsac_jax.gains import write_json_atomic

    from .evaluate import compare_held_out, held_out_metrics
    from .optimizer import run_tuning
    from .plots import plot_pareto

    held = members.held_out
    paper_per = held_out_metrics(init, held, eval_config)  # the same compiled sweep as the main check
    paper_eval = None
    points = []
    n = settings["pareto"]
    torque_weights = np.geomspace(1.0, 500.0, n) if n > 1 else [weights.peak_torque]
    for i, w in enumerate(torque_weights):
        print(f"pareto run {i + 1}/{len(torque_weights)}: peak_torque weight {w:g}", file=sys.stderr)
        sub = out / "pareto" / f"run_{i:02d}"
        r = run_tuning(objective, iterations=settings["iterations"], lr=settings["lr"], method=settings["method"],
                       chains=settings["chains"], seed=settings["seed"],
                       weights=weights._replace(peak_torque=float(w)), checkpoint_dir=None)
        g = param.to_gains(jax.numpy.asarray(r.best_theta))
        sub.mkdir(parents=True, exist_ok=True)
        fj.save_gains(sub / "gains.json", g, settings["controller"])
        first = compare_held_out(paper_per, held_out_metrics(g, held, eval_config), held)["paths"][0]
        paper_eval = first["paper"]
        points.append({"torque_weight": float(w), "path": first["path"], "summary": first["tuned"]["summary"],
                       "gains": str(sub / "gains.json")})
    write_json_atomic(out / "pareto.json", {"points": points, "paper": paper_eval["summary"]})
    plot_pareto(out / "pareto.png", points, paper_eval)


#: Rows of the printed summary: summary key, label, scale, unit.
_PRINTED = (("worst_overshoot", "worst corner overshoot", 1e3, "mm"),
            ("model_error_rms", "RMS model-following error", 1e3, "mm"),
            ("torque_peak", "peak joint torque", 1.0, "N·m"),
            ("residual_oscillation", "residual oscillation", 1e3, "mm"))


def _print_summary(evaluation: dict[str, Any]) -> None:
    from .evaluate import requirement_text

    held = evaluation["held_out"]
    n = len(evaluation["stiffness"])
    print(f"\nPaper vs tuned {evaluation['controller']} gains, worst over {n} held-out plants on each path:")
    if evaluation.get("loop"):
        print(f"loop: {evaluation['loop']['description']}\n{evaluation['loop']['reference']}; the start's K_v "
              f"kept under the sampling limit {evaluation['loop']['k_v_sampling_limit']:.3g} N·m·s/rad")
    width = max(24, *(len(p["path"]) + 12 for p in held["paths"]))
    print(f"{'path':{width}s} {'metric':28s} {'paper':>10s} {'tuned':>10s} {'ratio':>7s}")
    for entry in held["paths"]:
        label = entry["path"] + (" (tuned)" if entry["tuned_on"] else " (held out)")
        for key, name, scale, unit in _PRINTED:
            p, t = entry["paper"]["summary"][key], entry["tuned"]["summary"][key]
            if np.isnan(p) and np.isnan(t):
                continue
            shown = [("diverged" if np.isinf(v) else f"{v * scale:.2f}") for v in (p, t)]
            ratio = entry["ratios"][key]
            print(f"{label:{width}s} {name + ' [' + unit + ']':28s} {shown[0]:>10s} {shown[1]:>10s} "
                  f"{'' if np.isnan(ratio) else f'{ratio:.3f}':>7s}")
            label = ""
        edge_text = [_edge_cell(entry[g]["edge"]) for g in ("paper", "tuned")]
        print(f"{'':{width}s} {'stable from k [N·m/rad]':28s} {edge_text[0]:>10s} {edge_text[1]:>10s}")
    if held["requirements"]:
        verdict = "met on every path" if held["requirements_met"] else "NOT met on every path (see evaluation.md)"
        print(f"your requirements ({requirement_text(held['requirements'])}, no divergence): {verdict}")
    print(f"(tuning {evaluation['tune_seconds']:.0f} s)")


def _edge_cell(edge: dict[str, Any]) -> str:
    """The stable edge in a table cell: ``<= 10`` when the whole sweep is stable."""
    if edge["stable_from"] is None:
        return "diverges"
    if edge["diverged_below"] is None:
        return f"<= {edge['stable_from']:.3g}"
    return f"{edge['stable_from']:.3g}" + ("*" if edge["unstable_within"] else "")


def _read_settings(path: Path) -> dict[str, Any]:
    """The settings saved in a run's ``run.json``; a corrupted file is refused by name."""
    advice = f"delete {path.parent} (or choose another --out) to start again"
    try:
        stored = json.loads(path.read_text())["settings"]
        if not isinstance(stored, dict):
            raise TypeError("settings is not an object")
        missing = {"controller", "train_k", "eval_k", "iterations", "weights", "paths", "eval_paths",
                   "method"} - set(stored)
        if missing:
            raise KeyError(", ".join(sorted(missing)))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"--resume: {path} is not a valid run file of this version ({type(exc).__name__}: {exc}); "
                         f"{advice}") from None
    stored.setdefault("time_budget", None)
    stored.setdefault("require", {})
    stored.setdefault("tie", [])
    stored.setdefault("kv_floor", None)
    stored.setdefault("plant", None)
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
    use_compilation_cache()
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
