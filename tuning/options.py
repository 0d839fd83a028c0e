"""``fjsac-tune``'s options as a value, and the rules that turn them into a :class:`~tuning.spec.TuneSpec`.

:class:`TuneOptions` holds every option by its Python name, its default declared once: on the
spec's sections where an option sets one field, here where a rule derives the fields (``None``:
by the rule). :func:`tune_spec` applies the rules and checks every value; ``fjsac-tune`` only maps
its flags onto the options.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from typing import Any

import numpy as np

from fjsac_jax.options import loop_from_args, parse_k_list, parse_k_range, plant_from_option
from fjsac_jax.paths import RANDOM, RANDOM_SHORTEST
from fjsac_jax.stability import sampling_limit

from .members import GUARD_FACTORS, TASK_GUARD_FACTORS, default_held_out_paths, held_out_stiffness, train_stiffness
from .spec import (
    DEFAULT_ITERATIONS,
    DEFAULT_LR,
    DT,
    LossSpec,
    MemberSpec,
    OptimiserSpec,
    ParamSpec,
    TaskSpec,
    TuneLoop,
    TuneSpec,
)

#: The stiffness range tuned for unless ``--k-range`` says otherwise [N·m/rad].
DEFAULT_K_RANGE = (150.0, 900.0)
#: Train stiffness values over the range, its two ends included.
DEFAULT_TRAIN_POINTS = 4
#: Held-out stiffness values (centres of equal log bins of the range, so never a train value).
DEFAULT_EVAL_POINTS = 25
#: Default method per controller: the population of Adam chains on the simulator's gradient, which runs on
#: the core dependencies. In ``fjsac-compare`` (median final loss, 3 seeds, 180 s each) it won for DSAC
#: (19 tied gains) by 4 % over CMA-ES and tied it for DMSAC (7 gains, 0.02 % behind).
DEFAULT_METHOD = {"DSAC": "population", "DMSAC": "population"}
#: Random train tasks of a stiffness-range tune on the ideal loop unless ``--random-paths`` says otherwise
#: (``docs/tuning.md``): for DSAC they keep the gains stable on other paths, the job the K_v floor did
#: before, and track better; DMSAC diverged on random paths without its floor, so it keeps the floor.
DEFAULT_RANDOM_PATHS = {"DSAC": 4, "DMSAC": 0}
#: With ``--uncertain``, the overshoot weight unless ``--loss`` sets it: over a box that
#: includes the payload the worst overshoot (at the heaviest corners) is the binding goal
#: (see ``docs/tuner_research.md``).
UNCERTAIN_OVERSHOOT_WEIGHT = 2.0
#: Key streams of a noisy loop's draws (see fjsac_jax.loop.member_keys): train sample s, guards, held-out.
TRAIN_KEY_STREAM, GUARD_KEY_STREAM, HELD_OUT_KEY_STREAM = 100, 200, 300


def _default(cls, name: str) -> Any:
    """The default a section declares for its field ``name``."""
    field = next(f for f in dataclasses.fields(cls) if f.name == name)
    return field.default_factory() if field.default is dataclasses.MISSING else field.default


@dataclasses.dataclass(frozen=True)
class TuneOptions:
    """``fjsac-tune``'s options by their Python names (``--k-range`` is ``k_range``); see ``fjsac-tune --help``."""

    controller: str = _default(TuneSpec, "controller")
    # the members: a stiffness range or an uncertainty box, the paths, the arm
    k_range: str | None = None
    train_points: int = DEFAULT_TRAIN_POINTS
    train_k: str | None = None
    eval_k: str | None = None
    path: list[str] | None = None
    plant: str | None = None
    eval_path: list[str] | None = None
    guard_k: str = "auto"
    uncertain: list[str] | None = None
    uncertain_from: str | None = None
    sigmas: float = 3.0
    train_samples: int = 8
    eval_samples: int = 64
    # the loop (fjsac_jax.options.loop_from_args)
    noise_samples: int | None = None
    noise: str | None = None
    disturbance: str | None = None
    torque_limit: str | None = None
    control_rate: float | None = None
    delay: int = 0
    ideal_first: str | int | None = None
    # the random tasks
    random_paths: int | None = None
    random_guards: int = _default(TaskSpec, "random_guards")
    task_pool: int = _default(TaskSpec, "task_pool")
    validation: int = _default(TaskSpec, "validation_tasks")
    validate_every: int = _default(OptimiserSpec, "validate_every")
    patience: int = _default(OptimiserSpec, "patience")
    # the loss
    require: list[str] = dataclasses.field(default_factory=list)
    loss: list[str] = dataclasses.field(default_factory=list)
    aggregate: str = _default(LossSpec, "aggregate")
    cvar_alpha: float = _default(LossSpec, "cvar_alpha")
    softmax_temperature: float = _default(LossSpec, "softmax_temperature")
    # the method and the gains it moves
    method: str | None = None
    chains: int = _default(OptimiserSpec, "chains")
    seed: int = _default(TuneSpec, "seed")
    iterations: int | None = None
    time_budget: float | None = _default(OptimiserSpec, "time_budget")
    lr: float | None = None
    init_gains: str | None = _default(ParamSpec, "init_gains")
    tune: list[str] | None = _default(ParamSpec, "tune")
    freeze: list[str] = dataclasses.field(default_factory=lambda: _default(ParamSpec, "freeze"))
    tie: list[str] | None = None
    span: float = _default(ParamSpec, "span")
    kv_floor: str | None = None
    # the horizon and the run
    save_every: int = _default(LossSpec, "save_every")
    duration: float = _default(LossSpec, "duration")
    beta: float = _default(LossSpec, "beta")
    checkpoint_every: int = _default(OptimiserSpec, "checkpoint_every")
    pareto: int = _default(OptimiserSpec, "pareto")
    quick: bool = False


#: The names of the options.
OPTION_NAMES = tuple(f.name for f in dataclasses.fields(TuneOptions))


def option_default(name: str) -> Any:
    """The default of option ``name`` (for a command's flags)."""
    return _default(TuneOptions, name)


def tune_spec(**options: Any) -> TuneSpec:
    """A :class:`TuneSpec` from ``fjsac-tune``'s options by their Python names, the rest at their defaults.

    ``tune_spec(controller="DMSAC", path=["square", "circle"], k_range="200:800")`` is the spec of
    ``fjsac-tune --controller DMSAC --path square --path circle --k-range 200:800``.

    Raises:
        ValueError: for an unknown option or a bad value (naming it).
    """
    unknown = sorted(set(options) - set(OPTION_NAMES))
    if unknown:
        raise ValueError(f"unknown tuning options {unknown}; allowed: {sorted(OPTION_NAMES)}")
    return spec_from_options(TuneOptions(**options))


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


def spec_from_options(options: TuneOptions) -> TuneSpec:
    """The :class:`TuneSpec` of ``options``, validated (``ValueError`` naming the flag)."""
    from .evaluate import parse_requirements

    args = options
    quick = args.quick
    method = args.method or DEFAULT_METHOD[args.controller]
    if method == "cmaes" and importlib.util.find_spec("cma") is None:
        raise ValueError("--method cmaes needs pycma, which is not installed: pip install -e '.[compare]', "
                         "or use --method population (the default) or adam")
    settings = {
        "controller": args.controller,
        **_stiffness_members(args),
        **_paths(args),
        "plant": args.plant,
        "edge_sweep": [10.0, 10000.0, 7] if quick else _default(MemberSpec, "edge_sweep"),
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
        "freeze": list(args.freeze),
        "tie": list(_default(ParamSpec, "tie") if args.tie is None else args.tie),
        "kv_floor": None,  # below: off where random tasks guard the other paths
        "span": args.span,
        "save_every": args.save_every,
        "duration": 20.0 if quick and args.duration == _default(LossSpec, "duration") else args.duration,
        "beta": args.beta,
        "checkpoint_every": args.checkpoint_every,
        "pareto": args.pareto,
        "quick": quick,
        "uncertain": None,
    }
    settings.update(_uncertain_members(args))
    settings["loop"] = _loop_settings(args)
    on_ideal = settings["loop"].spec.ideal  # the one question here: the rules below follow from it
    settings["ideal_first"] = _ideal_first(args, settings, on_ideal)
    settings.update(_tasks(args, on_ideal or bool(settings["ideal_first"])))
    # The K_v floor is off where random tasks guard the other paths on the ideal loop; a sampled loop
    # keeps it (the ideal loop's floor-free gains lean on a K_v its delay and noise punish).
    floor_off = settings["random_paths"] and on_ideal
    settings["kv_floor"] = _kv_floor(args.kv_floor or ("none" if floor_off else "auto"))
    plain_guards = settings["guard_k"]
    if settings["random_paths"] and settings["train_k"] and args.guard_k == "auto":
        settings["guard_k"] = _guard_k("auto", settings["train_k"], quick, TASK_GUARD_FACTORS)
    if settings["ideal_first"]:  # the ideal stage: the tuned paths alone, the floor, the plain guards
        stage = {"random_paths": 0, "task_pool": 0, "kv_floor": _kv_floor(args.kv_floor or "auto"),
                 "guard_k": plain_guards}
        settings["ideal_stage"] = {k: v for k, v in stage.items() if v != settings[k]} or None
    _check_budget(settings)
    return TuneSpec.from_fields(**settings)


def _ideal_first(args: TuneOptions, settings: dict[str, Any], on_ideal: bool) -> int:
    """``--ideal-first N|auto``: steps on the ideal loop before a realistic-loop tune (a curriculum; 0: none).

    ``auto``: on a realistic loop without ``--init-gains``, half the method's default steps (the rest
    of them, unless ``--iterations`` says otherwise, on the stated loop); otherwise none. Unset:
    ``auto`` for DSAC over a stiffness range (where the curriculum with random tasks on the stated
    loop was measured to win), else none (an ``--uncertain`` box included).
    """
    text = args.ideal_first
    if text is None:  # the default: a curriculum where it was measured to win (docs/loop.md)
        box = args.uncertain or args.uncertain_from
        text = "auto" if _random_by_default(args) and not box else "0"
    if text == "auto":
        if on_ideal or settings["init_gains"]:
            return 0
        if args.iterations is None:
            settings["iterations"] = 2 if settings["quick"] else DEFAULT_ITERATIONS[settings["method"]] // 2
        return 2 if settings["quick"] else DEFAULT_ITERATIONS[settings["method"]] // 2
    try:
        steps = int(text)
    except (TypeError, ValueError):
        steps = -1
    if steps < 0:
        raise ValueError(f"--ideal-first takes auto or a number of steps >= 0, got {text!r}")
    if steps and on_ideal:
        raise ValueError("--ideal-first is a stage before a realistic loop: give the loop flags (--control-rate, ...)")
    return steps


def _random_by_default(args: TuneOptions) -> int:
    """The default number of random tasks of a tune on the ideal loop (0 for quick runs and short horizons)."""
    if args.quick or args.duration < RANDOM_SHORTEST:
        return 0
    return DEFAULT_RANDOM_PATHS[args.controller]


def _tasks(args: TuneOptions, ideal_stage: bool = True) -> dict[str, int]:
    """``--random-paths``, ``--validation``, ``--validate-every``, ``--patience``, checked.

    The random tasks are on by default where they were measured to win: DSAC on the ideal loop, over a
    stiffness range or an ``--uncertain`` box (``docs/tuning.md``), and, on a realistic loop, in the
    curriculum's second stage (``docs/loop.md``; its ideal stage trains without them). A one-stage
    realistic tune (an ``--uncertain`` box's default there) runs without them: ``ideal_stage`` says
    whether some stage of the run trains on the ideal loop.
    """
    random = args.random_paths
    if random is None:
        random = _random_by_default(args) if ideal_stage else 0
    out = {"random_paths": random, "validation_tasks": args.validation, "validate_every": args.validate_every,
           "patience": args.patience, "random_guards": args.random_guards, "task_pool": args.task_pool}
    for name, flag, least in (("random_paths", "--random-paths", 0), ("validation_tasks", "--validation", 0),
                              ("validate_every", "--validate-every", 1), ("patience", "--patience", 0),
                              ("random_guards", "--random-guards", 0), ("task_pool", "--task-pool", 0)):
        if isinstance(out[name], bool) or not isinstance(out[name], int) or out[name] < least:
            raise ValueError(f"{flag} must be an integer >= {least}, got {out[name]!r}")
    if out["patience"] and not out["validation_tasks"]:
        raise ValueError("--patience stops on the validation tasks: give --validation N as well")
    if out["task_pool"] and not out["task_pool"] > out["random_paths"] > 0:
        raise ValueError(f"--task-pool {out['task_pool']} draws the --random-paths tasks from a larger pool: give "
                         f"--random-paths N >= 1 and a pool P > N (N is {out['random_paths']})")
    if out["task_pool"] and (args.method or DEFAULT_METHOD[args.controller]) == "adam":
        raise ValueError("--task-pool needs --method population or cmaes (the single Adam chain's backtracking "
                         "compares losses of one fixed member set)")
    if out["random_guards"] and (args.uncertain or args.uncertain_from):
        raise ValueError("--random-guards sits at the softest guard stiffness: it takes a stiffness range, "
                         "not --uncertain (whose guards are the box's corners)")
    return out


def _stiffness_members(args: TuneOptions) -> dict[str, Any]:
    """The stiffness range and its train, held-out and guard values (``--k-range``, ``--train-k``, ...)."""
    quick = args.quick
    k_range = parse_k_range(args.k_range) if args.k_range else ((200.0, 500.0) if quick else DEFAULT_K_RANGE)
    if args.train_points < 1:
        raise ValueError(f"--train-points must be >= 1, got {args.train_points}")
    train_k = parse_k_list(args.train_k) if args.train_k else train_stiffness(k_range, 2 if quick else
                                                                              args.train_points)
    eval_k = parse_k_list(args.eval_k) if args.eval_k else held_out_stiffness(k_range, 3 if quick else
                                                                              DEFAULT_EVAL_POINTS)
    return {"k_range": list(k_range), "train_k": train_k, "eval_k": eval_k,
            "guard_k": _guard_k(args.guard_k, train_k, quick)}


def _paths(args: TuneOptions) -> dict[str, list[str]]:
    """The tuned paths and the held-out ones (by default each tuned path reversed, and the circle both ways)."""
    paths = list(args.path or _default(MemberSpec, "paths"))
    if len(set(paths)) != len(paths):
        raise ValueError(f"--path names a path twice: {paths}")
    eval_paths = args.eval_path if args.eval_path is not None else default_held_out_paths(paths)
    if args.eval_path is None and args.duration < RANDOM_SHORTEST:  # too short a horizon for a random path
        eval_paths = [p for p in eval_paths if not p.startswith(RANDOM)]
    eval_paths = [] if eval_paths == ["none"] else [p for p in eval_paths if p not in paths]
    if args.quick and args.eval_path is None:
        eval_paths = eval_paths[:1]
    return {"paths": paths, "eval_paths": eval_paths}


def _uncertain_members(args: TuneOptions) -> dict[str, Any]:
    """With ``--uncertain`` or ``--uncertain-from``: the box and its drawn plants, replacing the stiffness lists."""
    if args.uncertain and args.uncertain_from:
        raise ValueError("give --uncertain or --uncertain-from, not both")
    if not (args.uncertain or args.uncertain_from):
        return {}
    from .uncertainty import box_from_identification, parse_uncertain, samples

    if args.train_k or args.eval_k or args.k_range or args.guard_k != "auto":
        raise ValueError("--uncertain sets the train, guard and held-out members itself; "
                         "drop --k-range, --train-k, --guard-k and --eval-k")
    for name in ("train_samples", "eval_samples"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    out: dict[str, Any] = {}
    if args.uncertain_from:
        if not args.sigmas > 0:
            raise ValueError(f"--sigmas must be > 0, got {args.sigmas}")
        box = box_from_identification(args.uncertain_from, plant_from_option(args.plant), args.sigmas)
        out["uncertain_from"] = {"file": args.uncertain_from, "sigmas": args.sigmas}
    else:
        box = parse_uncertain(args.uncertain)
    out.update(uncertain={k: list(v) for k, v in box.items()}, train_samples=args.train_samples,
               eval_samples=args.eval_samples, samples=samples(box, args.train_samples, args.eval_samples, args.seed),
               train_k=None, eval_k=None, guard_k=None, k_range=None)
    return out


def _check_budget(settings: dict[str, Any]) -> None:
    """The optimiser's numbers: a positive step size, budget and counts."""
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


def _loop_settings(args: TuneOptions) -> TuneLoop:
    """The loop of the flags and its keys (:class:`tuning.spec.TuneLoop`; on the ideal loop the keys go unused)."""
    loop, _ = loop_from_args(args, DT)
    settings = loop.settings
    noisy = any(float(getattr(settings, n)) > 0 for n in ("noise_pos", "noise_vel", "noise_motor_vel", "disturbance"))
    if args.noise_samples is not None and not noisy:
        raise ValueError("--noise-samples needs a noisy loop (--noise or --disturbance)")
    samples = args.noise_samples if args.noise_samples is not None else (2 if noisy else 1)
    if samples < 1:
        raise ValueError(f"--noise-samples must be >= 1, got {samples}")
    h = loop.control_period or DT
    inertia = float(np.min(np.asarray(plant_from_option(args.plant).motor_inertias)))
    streams = {"train": [TRAIN_KEY_STREAM + i for i in range(samples)], "guard": GUARD_KEY_STREAM,
               "held_out": HELD_OUT_KEY_STREAM}
    # The start's K_v: at most half the sampled motor-damping loop's limit (see _stable_start).
    return TuneLoop(loop, samples, args.seed, streams, sampling_limit(loop.delay) * inertia / h)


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


def _guard_k(text: str, train: list[float], quick: bool, factors: tuple[float, float] = GUARD_FACTORS) -> list[float]:
    if text == "none":
        return []
    if text != "auto":
        return parse_k_list(text)
    return [] if quick else [factors[0] * min(train), factors[1] * max(train)]
