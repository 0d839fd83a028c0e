"""The members of a tuning run, built once from its spec: train, guard and held-out scenarios.

Every situation the gains must survive is a member: a plant on a path. The
train members enter the loss's robust aggregate, the guard members only its
constraints (peak torque, divergence), and the held-out members only the
evaluation. ``fjsac-tune``, ``fjsac-compare`` and the tests build them here,
so they all tune and judge the same thing.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np

from fjsac_jax.params import PlantParams, default_plant, plant_batch
from fjsac_jax.paths import REVERSED, path_from_option
from fjsac_jax.scenario import Scenario, concat_scenarios, scenario_grid, scenario_size
from fjsac_jax.trajectory import Trajectory, stack_trajectories

from .evaluate import HeldOutSet, held_out_set

if TYPE_CHECKING:
    from .spec import TuneLoop, TuneSpec

#: Guard members sit this far outside the train stiffness range (factors on its ends).
GUARD_FACTORS = (0.6, 1.4)
#: The same with random tasks, whose paths the softer one guards too: closer to the range, since without
#: the K_v floor a guard at 0.6x cost most of the tasks' gain (``docs/tuning.md``, training over tasks).
TASK_GUARD_FACTORS = (0.8, 1.4)
#: Random paths of the default held-out check (no task draw takes their seeds).
TEST_RANDOM_PATHS = ("random:900001", "random:900002")
#: Seeds of the held-out check's random paths, which a task never takes.
_TEST_SEEDS = {int(p.split(":")[1]) for p in TEST_RANDOM_PATHS}
#: Streams of the task draws (seeded by the run's seed): random train tasks, validation tasks, random guards.
TASK_STREAM, VALIDATION_STREAM, RANDOM_GUARD_STREAM = 400, 500, 600
#: Key streams of the tasks' noise on a noisy loop (``fjsac_jax.loop.member_keys``).
TASK_KEY_STREAM, VALIDATION_KEY_STREAM, TASK_GUARD_KEY_STREAM, RANDOM_GUARD_KEY_STREAM = 150, 250, 260, 270
#: A task the start diverges on is replaced from a further draw, from stream ``stream + REPLACEMENT_STREAM * r``
#: in round r = 1, 2, ... (streams of their own: a first draw the start holds on is kept as it is).
REPLACEMENT_STREAM, REPLACEMENT_ROUNDS = 1000, 8
#: Key stream of the start's check of the tasks on a noisy loop.
CHECK_KEY_STREAM = 280


def train_stiffness(k_range: tuple[float, float], points: int) -> list[float]:
    """``points`` log-spaced train values over ``k_range``, both ends included."""
    lo, hi = k_range
    return [lo] if points == 1 else np.geomspace(lo, hi, points).tolist()


def held_out_stiffness(k_range: tuple[float, float], points: int) -> list[float]:
    """``points`` held-out values: the centres of equal log-width bins of ``k_range``.

    They cover the range without touching its ends, which are train values.
    """
    lo, hi = np.log(k_range[0]), np.log(k_range[1])
    return np.exp(lo + (hi - lo) * (np.arange(points) + 0.5) / points).tolist()


#: Paths every tuning run is checked on unless tuned on them: the paper's square and the circle, both ways,
#: and two random polylines of the family the default trains on.
STANDARD_PATHS = ("square", "square:reversed", "circle", "circle:reversed", *TEST_RANDOM_PATHS)


def default_held_out_paths(tuned: list[str]) -> list[str]:
    """Paths a gain set is checked on besides the tuned ones.

    Each tuned path reversed, then the square and the circle both ways and two random polylines
    (:data:`STANDARD_PATHS`).
    """
    out = [path[: -len(REVERSED)] if path.endswith(REVERSED) else path + REVERSED for path in tuned]
    seen = set(tuned)
    return [p for p in [*out, *STANDARD_PATHS] if not (p in seen or seen.add(p))]


@dataclasses.dataclass
class Members:
    """What a tuning run trains on, guards and evaluates.

    Attributes:
        train: train members (a plant on a path each), aggregated by the loss.
        guards: guard members (constraints only), or None.
        held_out: the evaluation's members (held-out plants and edge sweeps on every path).
        paths: the path of every ``--path`` / held-out label.
        description: the members in words, for the log and ``run.json``.
        table: one row per train and guard member (role, path, plant values), for ``run.json``.
    """

    train: Scenario
    guards: Scenario | None
    held_out: HeldOutSet
    paths: dict[str, Trajectory]
    description: str
    table: list[dict[str, Any]]
    validation: Scenario | None = None  # the validation tasks (selection and early stopping), or None
    pool: tuple[Scenario, Scenario | None] | None = None  # a task pool's tasks and their guards, or None


def _rows(role: str, labels: list[str], plants: PlantParams, paired: bool = False) -> list[dict[str, Any]]:
    """One row per member: every label on every plant, or (``paired``) label i on plant i."""
    k = np.asarray(plants.stiffness)
    pairs = enumerate(labels) if paired else ((i, path) for path in labels for i in range(k.shape[0]))
    return [{"role": role, "path": path, "stiffness": k[i].tolist(),
             "payload_mass": float(np.asarray(plants.payload_mass)[i]),
             "motor_inertias": np.asarray(plants.motor_inertias)[i].tolist()} for i, path in pairs]


def draw_tasks(spec: TuneSpec, base: PlantParams, count: int, stream: int) -> tuple[list[str], PlantParams]:
    """``count`` tasks of the run's distribution: a random path (``random:SEED``) and a plant each.

    The plant's stiffness is log-uniform over the range (or the train values' span); with ``--uncertain``
    every parameter is uniform over the box. ``stream`` keeps train and validation draws apart.
    """
    rng = np.random.default_rng([int(spec.seed), int(stream)])
    seeds = [int(seed) for seed in rng.choice(10**6, size=count, replace=False)]
    labels = [f"random:{seed + 50000 if seed in _TEST_SEEDS else seed}" for seed in seeds]
    if spec.members.uncertain:
        from .uncertainty import plants_at

        box = {k: tuple(v) for k, v in spec.members.uncertain.items()}
        points = np.stack([rng.uniform(lo, hi, count) for lo, hi in box.values()], axis=1)
        return labels, plants_at(base, box, points)
    lo, hi = spec.members.k_range or (min(spec.members.train_k), max(spec.members.train_k))
    return labels, plant_batch(base, stiffness=np.exp(rng.uniform(np.log(lo), np.log(hi), count)).tolist())


def task_scenario(labels: list[str], plants: PlantParams, duration: float, base: PlantParams) -> Scenario:
    """Task i is path ``labels[i]`` on plant i."""
    paths = stack_trajectories([path_from_option(label, duration, base) for label in labels])
    return Scenario(plants, paths)


def build_members(spec: TuneSpec, base: PlantParams | None = None, start=None) -> Members:
    """Train, guard and held-out members of ``spec`` (see ``fjsac-tune --help``).

    ``start``: the gains the tune starts from. Each term of the loss is normalised by the start's
    value, so a random task (train, pool or validation) on which they diverge, or on whose guard copy
    they do, is replaced by a further draw; None (the default) keeps the draws unchecked.

    Raises:
        ValueError: for a path that cannot be read or leaves the arm's reach, or when no replacement
            holds.
    """
    base = base if base is not None else default_plant()
    duration = spec.loss.duration
    tuned = list(spec.members.paths)
    labels = tuned + [p for p in spec.members.eval_paths if p not in tuned]
    paths = {label: path_from_option(label, duration, base) for label in labels}
    train_paths = [paths[p] for p in tuned]
    train_plants, guard_plants, eval_plants, what = _plants(spec.members, base)
    train = scenario_grid(train_plants, train_paths)
    guards = scenario_grid(guard_plants, train_paths) if guard_plants is not None else None
    edge = spec.members.edge_sweep
    held = held_out_set(paths, tuned, eval_plants, base, tuple(edge))
    table = _rows("train", tuned, train_plants) + ([] if guard_plants is None else _rows("guard", tuned, guard_plants))
    (tasks, task_labels), (validation, _) = _tasks(spec, base, table, start)
    task_guards = _task_guards(spec, tasks, task_labels, table)
    random_guards = _random_guards(spec, base, table)
    pooled = tasks is not None and bool(spec.tasks.task_pool)
    loop = spec.loop
    if spec.sampled:
        train, guards, held = _on_loop(loop, train, guards, held)
        tasks, validation, task_guards, random_guards = (_task_keys(loop, s, stream) for s, stream in (
            (tasks, TASK_KEY_STREAM), (validation, VALIDATION_KEY_STREAM), (task_guards, TASK_GUARD_KEY_STREAM),
            (random_guards, RANDOM_GUARD_KEY_STREAM)))
        what += f", {loop.noise_samples} noise key(s) per train member"
    if pooled:
        what += (f", {spec.tasks.random_paths} random tasks a step drawn afresh from a pool of {spec.tasks.task_pool} "
                 "(a random path at a drawn plant each)")
    elif tasks is not None:
        train = concat_scenarios([train, tasks])
        what += f", {spec.tasks.random_paths} random tasks (a random path at a drawn plant each)"
    if random_guards is not None:
        what += f", {spec.tasks.random_guards} random guard paths at k = {min(spec.members.guard_k):.0f}"
    for extra in (None if pooled else task_guards, random_guards):
        if extra is not None:
            guards = extra if guards is None else concat_scenarios([guards, extra])
    n_train, n_guard = scenario_size(train), 0 if guards is None else scenario_size(guards)
    if pooled:  # a step's members: the fixed ones and the draw (each drawn task with its guard)
        n_train += spec.tasks.random_paths
        n_guard += spec.tasks.random_paths if task_guards is not None else 0
    description = (f"{what}, on {len(tuned)} path{'s' if len(tuned) > 1 else ''} ({', '.join(tuned)}): "
                   f"{n_train} train and {n_guard} guard members" + (" a step" if pooled else ""))
    if validation is not None:
        description += f"; {spec.tasks.validation_tasks} validation tasks"
    return Members(train, guards, held, paths, description, table, validation,
                   (tasks, task_guards) if pooled else None)


def _plants(members, base: PlantParams):
    """The train, guard (or None) and held-out plants of ``members`` (a ``MemberSpec``), and their description."""
    if members.uncertain:
        from .uncertainty import plants_at

        box = {k: tuple(v) for k, v in members.uncertain.items()}
        drawn = members.samples
        what = (f"uncertain {members.uncertain}: {len(drawn['train'])} train plants (Latin hypercube touching "
                f"every face of the box), {len(drawn['guard'])} box-corner guards")
        return (plants_at(base, box, drawn["train"]), plants_at(base, box, drawn["guard"]),
                plants_at(base, box, drawn["eval"]), what)
    guards = plant_batch(base, stiffness=members.guard_k) if members.guard_k else None
    what = f"train k = {_fmt(members.train_k)}, guard k = {_fmt(members.guard_k)}"
    return plant_batch(base, stiffness=members.train_k), guards, plant_batch(base, stiffness=members.eval_k), what


def _tasks(spec: TuneSpec, base: PlantParams, table: list[dict[str, Any]], start=None):
    """``(scenario, labels)`` of the random train tasks and of the validation tasks (None, [] where none)."""
    out = []
    tasks = spec.tasks
    train = ("task pool", tasks.task_pool) if tasks.task_pool and tasks.random_paths else ("train", tasks.random_paths)
    for role, count, stream in ((*train, TASK_STREAM), ("validation", tasks.validation_tasks, VALIDATION_STREAM)):
        if not count:
            out.append((None, []))
            continue
        labels, plants = _stable_draw(spec, base, count, stream, start, guarded=role != "validation")
        table.extend(_rows(role, labels, plants, paired=True))
        out.append((task_scenario(labels, plants, spec.loss.duration, base), labels))
    return out


def _task_guards(spec: TuneSpec, tasks: Scenario | None, labels: list[str],
                 table: list[dict[str, Any]]) -> Scenario | None:
    """Each random train task's path at the softest guard stiffness: the guards' margin on every task's path.

    Softer joints are where gains go unstable first; without them a gain set may hold on the range on
    every path yet lose its margin below the range on paths other than the tuned ones. None without
    random tasks, guard stiffness values or with ``--uncertain`` (its guards are the box corners).
    """
    plants = None if tasks is None else _soft_copy(spec, tasks.plant)
    if plants is None:
        return None
    guards = tasks._replace(plant=plants)
    table.extend(_rows("task pool guard" if spec.tasks.task_pool else "guard", labels, plants, paired=True))
    return guards


def _soft_copy(spec: TuneSpec, plants: PlantParams) -> PlantParams | None:
    """``plants`` at the softest guard stiffness (a task's guard copy), or None where tasks have none."""
    if not spec.members.guard_k or spec.members.uncertain:
        return None
    return plants._replace(stiffness=np.full(np.shape(plants.stiffness), min(spec.members.guard_k), dtype=float))


def _stable_draw(spec: TuneSpec, base: PlantParams, count: int, stream: int, start, guarded: bool):
    """:func:`draw_tasks`, each task the ``start`` gains diverge on (or on its guard copy) replaced.

    The replacements come from streams of their own, in rounds; a draw the start holds on is kept
    as drawn. ``start=None`` returns the first draw unchecked.
    """
    labels, plants = draw_tasks(spec, base, count, stream)
    if start is None:
        return labels, plants
    kept_labels, kept = [], []
    for round_ in range(REPLACEMENT_ROUNDS):
        if round_:  # a whole draw of ``count`` again (the check's program compiled once), its first holding taken
            labels, plants = draw_tasks(spec, base, count, stream + REPLACEMENT_STREAM * round_)
        holds = _start_holds(spec, base, start, labels, plants, guarded)
        fresh = [i for i in np.flatnonzero(holds) if labels[i] not in kept_labels][: count - len(kept_labels)]
        kept_labels += [labels[i] for i in fresh]
        kept.append(_take(plants, np.asarray(fresh, int)))
        if len(kept_labels) == count:
            return kept_labels, PlantParams(*(np.concatenate(parts) for parts in zip(*kept, strict=True)))
    raise ValueError(f"the starting gains diverge on the random tasks of all {REPLACEMENT_ROUNDS} draws "
                     f"({len(kept_labels)} of {count} hold): start from gains that hold on the path family, or "
                     "use fewer random tasks (--random-paths)")


def _take(plants: PlantParams, index: np.ndarray) -> PlantParams:
    """The plants ``index`` of a batch (host arrays)."""
    return PlantParams(*(np.asarray(v)[index] for v in plants))


def _start_holds(spec: TuneSpec, base: PlantParams, start, labels: list[str], plants: PlantParams,
                 guarded: bool) -> np.ndarray:
    """Whether the ``start`` gains hold on each task (and on its guard copy), on the run's loop."""
    import fjsac_jax as fj

    soft = _soft_copy(spec, plants) if guarded else None
    every = task_scenario(labels, plants, spec.loss.duration, base)
    if soft is not None:
        every = concat_scenarios([every, every._replace(plant=soft)])
    if spec.sampled:
        every = _task_keys(spec.loop, every, CHECK_KEY_STREAM)
    diverged = np.asarray(fj.sweep(every, start, spec.sim_config()).metrics.diverged).astype(bool)
    return ~diverged.reshape(-1, len(labels)).any(axis=0)


def _random_guards(spec: TuneSpec, base: PlantParams, table: list[dict[str, Any]]) -> Scenario | None:
    """``--random-guards N``: N random paths (a stream of their own) at the softest guard stiffness, or None.

    Constraints only: they keep a margin against divergence and torque peaks on corners the tuned paths
    lack without pulling the performance towards them (as random train tasks do).
    """
    if not spec.tasks.random_guards:
        return None
    if not spec.members.guard_k:
        raise ValueError("--random-guards sits at the softest guard stiffness: give guard values (--guard-k)")
    labels, _ = draw_tasks(spec, base, spec.tasks.random_guards, RANDOM_GUARD_STREAM)
    plants = plant_batch(base, stiffness=[min(spec.members.guard_k)] * len(labels))
    table.extend(_rows("guard", labels, plants, paired=True))
    return task_scenario(labels, plants, spec.loss.duration, base)


def _task_keys(loop: TuneLoop, tasks: Scenario | None, stream: int) -> Scenario | None:
    """The tasks on the run's loop, one noise key each from ``stream`` (fresh draws: no other member's)."""
    if tasks is None:
        return None
    import fjsac_jax as fj
    from fjsac_jax.loop import member_keys

    return fj.with_loop(tasks, loop.spec.settings, member_keys(loop.seed, scenario_size(tasks), stream))


def _on_loop(loop: TuneLoop, train: Scenario, guards: Scenario | None, held):
    """Every member on the run's loop, each with its own keys.

    Each train member runs once per noise sample with fixed keys (common random numbers, so the loss is a
    deterministic function of the gains); the guards and the held-out members take keys of their own
    streams (the held-out draws are fresh: never a train key).
    """
    import fjsac_jax as fj
    from fjsac_jax.loop import member_keys

    settings, seed, streams, n = loop.spec.settings, loop.seed, loop.key_streams, scenario_size(train)
    train = concat_scenarios([fj.with_loop(train, settings, member_keys(seed, n, stream))
                              for stream in streams["train"]])
    if guards is not None:
        guards = fj.with_loop(guards, settings, member_keys(seed, scenario_size(guards), streams["guard"]))
    members = held.members
    held = dataclasses.replace(held, members=fj.with_loop(members, settings,
                                              member_keys(seed, scenario_size(members), streams["held_out"])))
    return train, guards, held


def _fmt(values: list[float]) -> str:
    return "[" + ", ".join(f"{v:.4g}" for v in values) + "]"
