"""Run a :class:`~tuning.spec.TuneSpec`: build its members and loss, optimise, check held out, write the files."""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from fjsac_jax.loop import LoopSpec
from fjsac_jax.named import PARAMETERS
from fjsac_jax.options import plant_from_option
from fjsac_jax.versions import versions

from .losses import LossWeights
from .spec import DT, TuneLoop, TuneSpec


def build_parametrization(spec: TuneSpec, init, base, dt: float):
    """The tuned gain entries of ``spec``: free, frozen and tied entries, span and K_v floor."""
    from .parametrization import make_parametrization

    p = spec.parametrisation
    return make_parametrization(init, spec.controller, tune=p.tune, freeze=p.freeze, span=p.span, tie=p.tie,
                                floors=_floors(spec, base), motor_inertias=base.motor_inertias, dt=dt)


def _floors(spec: TuneSpec, base) -> dict[str, float]:
    """The K_v floor of the run per joint (empty with ``--kv-floor none``)."""
    from .parametrization import joint_damping_floor

    floor = spec.parametrisation.kv_floor
    if floor is None:
        return {}
    if floor == "auto":
        inertia = np.asarray(base.motor_inertias, float)
        box = spec.members.uncertain or {}
        for name, (lo, _) in box.items():  # the lightest motor of an uncertain box sets it
            if PARAMETERS[name].field == "motor_inertias":
                for joint in PARAMETERS[name].joints:
                    inertia[joint] *= lo
        values = joint_damping_floor(inertia, spec.controller)
    else:
        values = np.full(2, float(floor))
    return {f"k_v[{i}]": float(v) for i, v in enumerate(values)}


def loss_definition(spec: TuneSpec, members, param, objective) -> dict[str, Any]:
    """What the loss is, in full: members, normalisation, aggregation, weights, limits, parametrisation."""
    lower, upper = param.theta_bounds()
    return {
        "members": members.table,
        "train_members": int(objective.num_train),
        "aggregate": spec.loss.aggregate, "cvar_alpha": spec.loss.cvar_alpha,
        "softmax_temperature": spec.loss.softmax_temperature,
        "weights": spec.loss.weights,
        "normalisation": "each performance term divided by the starting gains' value on the same member",
        "performance": "aggregate over the train members of the weighted normalised terms "
                       "(overshoot, tracking, path, oscillation, effort)",
        "constraints": "on every member (train and guard): peak_torque weight x relu(peak torque / the starting "
                       "gains' peak on that member - torque_limit)^2, plus the divergence weight per diverged member",
        "start_peak_torque": np.asarray(objective.reference.peak_torque).tolist(),
        "parametrisation": {"free": param.names, "tie": spec.parametrisation.tie, "span": spec.parametrisation.span,
                            "kv_floor": spec.parametrisation.kv_floor, "log_bounds": [lower.tolist(), upper.tolist()]},
        "simulation": {"duration": spec.loss.duration, "save_every": spec.loss.save_every,
                       "beta": spec.loss.beta, "dt": DT},
        "loop": spec.loop.to_json() or "ideal (SPEC §6)",
    }


class TuneSetup(NamedTuple):
    """What a spec builds before the first step: the loss's config, the arm, the start, the gains' box, members."""

    config: Any  # fjsac_jax.SimConfig of the loss
    base: Any  # the arm (PlantParams)
    paper: Any  # the start's gains before the K_v limit (the paper's or --init-gains)
    init: Any  # the start
    param: Any  # GainParametrization
    members: Any  # Members: train, guards, held out


def setup(spec: TuneSpec, start=None, check: bool = True) -> TuneSetup:
    """The config, arm, start, parametrisation and members of ``spec`` (shared by :func:`tune` and fjsac-compare).

    ``start``: gains to start from instead of the paper's (or ``--init-gains``), which stay the
    reference the held-out check compares with (the curriculum's second stage). ``check=False``
    keeps the random tasks as first drawn, even where the start diverges on them (members of the
    right shapes, for a program compiled ahead).
    """
    from .members import build_members

    config = spec.sim_config()
    base = plant_from_option(spec.members.plant)
    paper = _start_gains(spec)
    init = stable_start(paper if start is None else start, spec, config)
    param = build_parametrization(spec, init, base, config.dt)
    return TuneSetup(config, base, paper, init, param, build_members(spec, base, init if check else None))


class TuneOutcome(NamedTuple):
    """A finished tuning run: its spec, the tuned gains, the held-out evaluation and the optimiser's record."""

    spec: TuneSpec
    gains: Any  # fjsac_jax.Gains
    evaluation: dict[str, Any]  # evaluation.json
    result: Any  # tuning.TuneResult (history, best loss)
    out: Path
    setup: TuneSetup  # the members, the start and the parametrisation it was tuned with


def tune(spec: TuneSpec, out: str | Path, resume: bool = False, started: float | None = None) -> TuneOutcome:
    """Run ``spec``: tune and check the gains held out; :func:`write_report` then writes the report.

    What a run must not lose is saved in ``out`` as it goes: ``run.json`` first (``spec.to_json()``
    and the whole loss), then ``gains.json``, ``history.json`` and a checkpoint, at the end
    ``evaluation.json`` (and the Pareto runs). ``resume`` continues from the checkpoint in ``out``;
    ``started`` is the ``time.perf_counter()`` the first step's latency is reported from (default: now).

    Raises:
        KeyboardInterrupt: after saving the best gains so far (continue with ``resume=True``).
    """
    import fjsac_jax as fj
    from fjsac_jax.files import write_json_atomic

    out = Path(out)
    started = time.perf_counter() if started is None else started
    start = _ideal_stage(spec, out, resume, started) if spec.curriculum.ideal_first else None
    t0 = time.perf_counter()
    method, steps = spec.optimiser.method, spec.optimiser.iterations

    def announce(s: TuneSetup) -> None:
        print(f"fjsac-tune: {spec.controller}, {s.param.size} free gains, {s.members.description}, method "
              f"{method}, {steps} {'generations' if method == 'cmaes' else 'iterations'} -> {out}", file=sys.stderr)

    s, objective = start_objective(spec, start, announce)
    out.mkdir(parents=True, exist_ok=True)
    arm = {"file": spec.members.plant, "values": fj.plant_to_dict(s.base)}
    write_json_atomic(out / "run.json", {"settings": spec.to_json(), "plant": arm,
                                         "loss": loss_definition(spec, s.members, s.param, objective),
                                         "versions": versions(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    result, first_step = _optimise(spec, s, objective, out, resume, started)
    tune_seconds = time.perf_counter() - t0
    tuned = s.param.to_gains(jax.numpy.asarray(result.best_theta))
    evaluation = _check(spec, s, tuned, result, tune_seconds, out)
    evaluation["first_step_seconds"] = first_step[0] if first_step else None
    evaluation["plant"] = arm
    evaluation["compilation_cache"] = _cache_dir()
    write_json_atomic(out / "evaluation.json", evaluation)
    if spec.optimiser.pareto:
        _pareto(out, spec, objective, s.param, LossWeights(**spec.loss.weights), s.members, s.init,
                s.config.replace(save_every=1))
    return TuneOutcome(spec, tuned, evaluation, result, out, s)


def write_report(outcome: TuneOutcome) -> None:
    """The report of a finished run for people: ``evaluation.md`` and ``tuning.png`` in its folder."""
    from .evaluate import write_evaluation_markdown

    s = outcome.setup
    write_evaluation_markdown(outcome.out / "evaluation.md", outcome.evaluation, s.init, outcome.gains)
    _plot(outcome.out, outcome.spec, s.members, outcome.evaluation, outcome.result, s.init, outcome.gains,
          s.config.replace(save_every=1))


def train_objective(spec: TuneSpec, s: TuneSetup, normalise: bool = True):
    """The loss of ``spec`` over its train and guard members (and its task pool, drawn afresh every step).

    ``normalise=False``: without running the start (no normalisers), for a program compiled ahead.
    """
    from .objective import TaskPool, make_objective

    pool = None if s.members.pool is None else TaskPool(*s.members.pool, per_step=spec.tasks.random_paths,
                                                        seed=spec.seed)
    loss = spec.loss
    return make_objective(s.param, s.members.train, s.config, aggregation=loss.aggregation(), guards=s.members.guards,
                          pool=pool, normalise=normalise)


def start_objective(spec: TuneSpec, start=None, announce=None) -> tuple[TuneSetup, Any]:
    """:func:`setup` and :func:`train_objective` of ``spec``, the first step's update compiling meanwhile.

    The population update takes the members and their normalisers as arguments, so it compiles on
    their shapes alone, in a thread, while the start runs for the normalisers. On the ideal loop
    without validation tasks the random tasks are not checked by a run of their own: the normalisers
    run the start on every train and guard member, the random tasks and their guard copies
    among them, and only where it diverges there are the tasks drawn again, as the check would have
    (the same members either way: both runs are the same deterministic simulation). ``announce(setup)``
    is called once the members are known, before the start runs.
    """
    from .objective import StartDiverges
    from .optimizer import compile_ahead

    deferred = not spec.sampled and not spec.tasks.validation_tasks
    s = setup(spec, start, check=not deferred)
    if announce is not None:
        announce(s)
    ahead = compile_ahead(train_objective(spec, s, normalise=False), spec.optimiser, spec.seed,
                          LossWeights(**spec.loss.weights))
    if ahead is not None:  # its tracing first (Python, one thread at a time), then the start's run beside its compile
        ahead.lowered.wait()
    try:
        objective = train_objective(spec, s)
    except StartDiverges:
        if not deferred:
            raise
        s = setup(spec, start)  # the random tasks the start diverges on replaced by further draws
        objective = train_objective(spec, s)
    if ahead is not None:
        ahead.install(objective)
    return s, objective


#: The folder (under the run's) of the curriculum's ideal-loop stage.
IDEAL_STAGE = "ideal_stage"


def ideal_stage_spec(spec: TuneSpec) -> TuneSpec:
    """The curriculum's first stage of ``spec``: the ideal loop for ``spec.curriculum.ideal_first`` steps.

    It takes the fields ``spec.curriculum.ideal_stage`` sets (by default the tuned paths alone, the K_v floor
    and the plain guards).
    """
    return spec.replace(loop=TuneLoop(), iterations=spec.curriculum.ideal_first, ideal_first=0, pareto=0,
                        time_budget=None, ideal_stage=None, **(spec.curriculum.ideal_stage or {}))


def _ideal_stage(spec: TuneSpec, out: Path, resume: bool, started: float):
    """The curriculum's first stage: ``spec`` on the ideal loop for its ``ideal_first`` steps; its best gains.

    Its gains, history and checkpoint go to ``out/ideal_stage``; a resumed run continues (or reuses) it.
    """
    from .checkpoint import CHECKPOINT_NAME

    stage = ideal_stage_spec(spec)
    folder = out / IDEAL_STAGE
    print(f"fjsac-tune: stage 1 of 2, the ideal loop, {stage.optimiser.iterations} steps -> {folder}", file=sys.stderr)
    s, objective = start_objective(stage)
    folder.mkdir(parents=True, exist_ok=True)
    result, _ = _optimise(stage, s, objective, folder, resume and (folder / CHECKPOINT_NAME).exists(), started)
    print("fjsac-tune: stage 2 of 2, the stated loop, from the ideal stage's gains", file=sys.stderr)
    return s.param.to_gains(jax.numpy.asarray(result.best_theta))


def _optimise(spec: TuneSpec, s: TuneSetup, objective, out: Path, resume: bool, started: float):
    """The optimiser's run, saving gains, history and checkpoints as it goes; ``(result, [first step s])``."""
    import fjsac_jax as fj
    from fjsac_jax.files import write_json_atomic

    from .optimizer import RunIO, TuneResult, run_tuning

    def write_progress(result: TuneResult) -> None:
        write_json_atomic(out / "history.json", {"history": result.history, "best_loss": result.best_loss,
                                                 "free_entries": s.param.names, "validation": result.validation})
        fj.save_gains(out / "gains.json", s.param.to_gains(jax.numpy.asarray(result.best_theta)), spec.controller)

    first_step: list[float] = []

    def on_iteration(row: dict[str, Any]) -> None:
        if not first_step:
            first_step.append(time.perf_counter() - started)
            print(f"first step done {first_step[0]:.1f} s after the command started", file=sys.stderr)

    io = RunIO(checkpoint_dir=out, resume=resume, on_checkpoint=write_progress, on_iteration=on_iteration)
    result = run_tuning(objective, spec.optimiser, seed=spec.seed, weights=LossWeights(**spec.loss.weights),
                        validation=_validation(spec, s), io=io)
    if result.interrupted:
        raise KeyboardInterrupt
    return result, first_step


def _validation(spec: TuneSpec, s: TuneSetup):
    """The :class:`~tuning.optimizer.Validation` of the run's validation tasks (None without them).

    Their loss is the train loss's formula (each member normalised by the start's terms on it, the same
    weights, aggregate and penalties), so the start scores the sum of the performance weights on them as
    on the train members, and a lower score is better on tasks never trained on. Its peak-torque hinge
    (above ``torque_limit`` times the start's peak on each task) can outweigh the tracking terms: the
    score then prefers early gains that track worse but keep the torque (``docs/tuning.md``).
    """
    if s.members.validation is None:
        return None
    from .objective import make_objective
    from .optimizer import Validation

    try:
        objective = make_objective(s.param, s.members.validation, s.config,
                                   aggregation=spec.loss.aggregation())
    except ValueError as exc:
        raise ValueError(f"validation tasks: {exc}".replace("a train or guard member", "a validation task")) from None
    dtype = np.asarray(s.param.init()).dtype
    weights = LossWeights(*(np.asarray(w, dtype) for w in LossWeights(**spec.loss.weights)))
    return Validation(lambda theta: float(objective.loss_jit(np.asarray(theta, dtype), weights)[0]),
                      spec.optimiser.patience)


def _check(spec: TuneSpec, s: TuneSetup, tuned, result, tune_seconds: float, out: Path) -> dict[str, Any]:
    """Paper (or start) vs tuned gains on the held-out members: the evaluation dict."""
    from .evaluate import evaluate_held_out

    print("checking paper vs tuned gains on held-out stiffness values and paths ...", file=sys.stderr)
    eval_config = s.config.replace(save_every=1)
    held = evaluate_held_out(s.paper, tuned, s.members.held_out, eval_config, spec.loss.require,
                             reference_config=LoopSpec().config(eval_config) if spec.sampled else None)
    return _evaluation(spec, held, tune_seconds, result)


def _cache_dir() -> str | None:
    import jax

    return jax.config.jax_compilation_cache_dir if jax.config.jax_enable_compilation_cache else None


def _start_gains(spec: TuneSpec):
    import fjsac_jax as fj

    controller = spec.controller
    if not spec.parametrisation.init_gains:
        return fj.paper_gains(controller)
    init, file_controller = fj.load_gains(spec.parametrisation.init_gains)
    if file_controller != controller:
        raise ValueError(f"{spec.parametrisation.init_gains} holds {file_controller} gains, not {controller}")
    return init


def stable_start(paper, spec: TuneSpec, config):
    """The start of the tune: the paper's (or --init-gains) gains, K_v brought under a sampled loop's limit.

    A control period h with a delay of D periods keeps the motor-damping loop stable only while
    ``K_v h / J_m`` stays under :func:`sampling_limit`; the paper's K_v = 120 breaks it at 500 Hz. The start
    takes half that limit on the lighter motor (and records it), and the tune moves on from there.
    """
    if config.control_every == 1 and not config.delay:  # the controller runs every step: no sampling limit
        return paper
    k_v = np.minimum(np.broadcast_to(np.asarray(paper.k_v, float), (2,)), 0.5 * spec.loop.k_v_sampling_limit)
    return paper._replace(k_v=k_v)


def _evaluation(spec: TuneSpec, held: dict[str, Any], tune_seconds: float, result) -> dict[str, Any]:
    """``evaluation.json``: the held-out check of every path, plus the tuned paths' worst case at the top level."""
    tuned_paths = [p for p in held["paths"] if p["tuned_on"]]
    first = tuned_paths[0]
    return {
        "controller": spec.controller, "method": spec.optimiser.method, "path": spec.members.paths[0],
        "paths": spec.members.paths, "eval_paths": spec.members.eval_paths, "stiffness": first["stiffness"],
        "k_range": spec.members.k_range, "train_k": spec.members.train_k, "uncertain": spec.members.uncertain,
        "samples": spec.members.samples, "seed": spec.seed,
        "start_gains": spec.parametrisation.init_gains or "paper",
        "ideal_first": spec.curriculum.ideal_first,
        "paper": first["paper"], "tuned": first["tuned"], "ratios": first["ratios"],
        "held_out": held, "tune_seconds": tune_seconds, "iterations_done": len(result.history),
        "loop": _loop_summary(spec),
        "tasks": _task_summary(spec, result),
    }


def _task_summary(spec: TuneSpec, result) -> dict[str, Any]:
    """What the gains were trained on, selected on and tested on (``evaluation.json``'s ``tasks``)."""
    chosen = None
    if result.validation:
        best = min((r for r in result.validation if r["validation_loss"] is not None),
                   key=lambda r: r["validation_loss"], default=None)
        chosen = None if best is None else best["iteration"]
    tasks = spec.tasks
    return {"random_paths": tasks.random_paths, "task_pool": tasks.task_pool,
            "validation_tasks": tasks.validation_tasks,
            "validate_every": spec.optimiser.validate_every, "patience": spec.optimiser.patience,
            "validation": result.validation, "selected_iteration": chosen,
            "stopped_early": bool(result.stopped_early)}


def _loop_summary(spec: TuneSpec) -> dict[str, Any] | None:
    """The loop of a run, for the reports: its settings, and what the paper column means on it."""
    loop = spec.loop
    if not spec.sampled:
        return None
    return {**loop.to_json(), "description": loop.spec.describe(DT),
            "reference": "paper gains on the ideal loop (SPEC §6); tuned gains on this loop with fresh noise keys "
                         f"(stream {loop.key_streams['held_out']} of seed {loop.seed})"}


def _plot(out: Path, spec: TuneSpec, members, evaluation, result, init, tuned, eval_config) -> None:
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
    if spec.members.uncertain:
        where += f", payload {float(show_plant.payload_mass):.2f} kg"
    evaluation["trajectory_title"] = f"{first['path']} at {where} (the paper gains' worst held-out plant)"
    plot_tuning(out / "tuning.png", result.history, evaluation, shown, paper_rollout=shown_paper)


def _pareto(out: Path, spec: TuneSpec, objective, param, weights, members, init, eval_config) -> None:
    """``--pareto N``: N tunings over the peak-torque weight, each checked on the held-out members."""
    import jax

    import fjsac_jax as fj
    from fjsac_jax.files import write_json_atomic

    from .evaluate import compare_held_out, held_out_metrics
    from .optimizer import run_tuning
    from .plots import plot_pareto

    held = members.held_out
    paper_per = held_out_metrics(init, held, eval_config)  # the same compiled sweep as the main check
    paper_eval = None
    points = []
    n = spec.optimiser.pareto
    torque_weights = np.geomspace(1.0, 500.0, n) if n > 1 else [weights.peak_torque]
    for i, w in enumerate(torque_weights):
        print(f"pareto run {i + 1}/{len(torque_weights)}: peak_torque weight {w:g}", file=sys.stderr)
        sub = out / "pareto" / f"run_{i:02d}"
        whole = dataclasses.replace(spec.optimiser, time_budget=None)  # each front point runs all its steps
        r = run_tuning(objective, whole, seed=spec.seed, weights=weights._replace(peak_torque=float(w)))
        g = param.to_gains(jax.numpy.asarray(r.best_theta))
        sub.mkdir(parents=True, exist_ok=True)
        fj.save_gains(sub / "gains.json", g, spec.controller)
        first = compare_held_out(paper_per, held_out_metrics(g, held, eval_config), held)["paths"][0]
        paper_eval = first["paper"]
        points.append({"torque_weight": float(w), "path": first["path"], "summary": first["tuned"]["summary"],
                       "gains": str(sub / "gains.json")})
    write_json_atomic(out / "pareto.json", {"points": points, "paper": paper_eval["summary"]})
    plot_pareto(out / "pareto.png", points, paper_eval)


def read_spec(path: Path) -> TuneSpec:
    """The spec saved in a run's ``run.json``; a corrupted file is refused by name."""
    advice = f"delete {path.parent} (or choose another --out) to start again"
    try:
        return TuneSpec.from_json(json.loads(path.read_text())["settings"])
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"--resume: {path} is not a valid run file of this version ({type(exc).__name__}: {exc}); "
                         f"{advice}") from None


def check_resumable(out: Path, spec: TuneSpec) -> None:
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
    if meta.get("method") != spec.optimiser.method:
        raise ValueError(f"--resume: {out / CHECKPOINT_NAME} holds a {meta.get('method')!r} run, run.json a "
                         f"{spec.optimiser.method!r} one; delete {out} to start again")
