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
from fjsac_jax.trajectory import Trajectory

from .evaluate import HeldOutSet, held_out_set

if TYPE_CHECKING:
    from .spec import TuneSpec

#: Guard members sit this far outside the train stiffness range (factors on its ends).
GUARD_FACTORS = (0.6, 1.4)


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


#: Paths every tuning run is checked on unless tuned on them: the paper's square and the circle, both ways.
STANDARD_PATHS = ("square", "square:reversed", "circle", "circle:reversed")


def default_held_out_paths(tuned: list[str]) -> list[str]:
    """Paths a gain set is checked on besides the tuned ones.

    Each tuned path reversed, then the square and the circle both ways (:data:`STANDARD_PATHS`).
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


def _rows(role: str, labels: list[str], plants: PlantParams) -> list[dict[str, Any]]:
    k = np.asarray(plants.stiffness)
    rows = []
    for path in labels:
        for i in range(k.shape[0]):
            rows.append({"role": role, "path": path, "stiffness": k[i].tolist(),
                         "payload_mass": float(np.asarray(plants.payload_mass)[i]),
                         "motor_inertias": np.asarray(plants.motor_inertias)[i].tolist()})
    return rows


def build_members(spec: TuneSpec, base: PlantParams | None = None) -> Members:
    """Train, guard and held-out members of ``spec`` (see ``fjsac-tune --help``).

    Raises:
        ValueError: for a path that cannot be read or leaves the arm's reach.
    """
    base = base if base is not None else default_plant()
    duration = spec.duration
    tuned = list(spec.paths)
    labels = tuned + [p for p in spec.eval_paths if p not in tuned]
    paths = {label: path_from_option(label, duration, base) for label in labels}
    train_paths = [paths[p] for p in tuned]
    if spec.uncertain:
        from .uncertainty import plants_at

        box = {k: tuple(v) for k, v in spec.uncertain.items()}
        drawn = spec.samples
        train_plants = plants_at(base, box, drawn["train"])
        guard_plants = plants_at(base, box, drawn["guard"])
        eval_plants = plants_at(base, box, drawn["eval"])
        what = (f"uncertain {spec.uncertain}: {len(drawn['train'])} train plants (Latin hypercube touching "
                f"every face of the box), {len(drawn['guard'])} box-corner guards")
    else:
        train_plants = plant_batch(base, stiffness=spec.train_k)
        guard_plants = plant_batch(base, stiffness=spec.guard_k) if spec.guard_k else None
        eval_plants = plant_batch(base, stiffness=spec.eval_k)
        what = f"train k = {_fmt(spec.train_k)}, guard k = {_fmt(spec.guard_k)}"
    train = scenario_grid(train_plants, train_paths)
    guards = scenario_grid(guard_plants, train_paths) if guard_plants is not None else None
    edge = spec.edge_sweep
    held = held_out_set(paths, tuned, eval_plants, base, tuple(edge))
    loop = spec.loop
    if loop is not None:
        train, guards, held = _on_loop(loop, train, guards, held)
        what += f", {loop['noise_samples']} noise key(s) per train member"
    n_guard = 0 if guards is None else scenario_size(guards)
    description = (f"{what}, on {len(tuned)} path{'s' if len(tuned) > 1 else ''} ({', '.join(tuned)}): "
                   f"{scenario_size(train)} train and {n_guard} guard members")
    table = _rows("train", tuned, train_plants) + ([] if guard_plants is None else _rows("guard", tuned, guard_plants))
    return Members(train, guards, held, paths, description, table)


def _on_loop(loop: dict[str, Any], train: Scenario, guards: Scenario | None, held):
    """Every member on the run's loop, each with its own keys.

    Each train member runs once per noise sample with fixed keys (common random numbers, so the loss is a
    deterministic function of the gains); the guards and the held-out members take keys of their own
    streams (the held-out draws are fresh: never a train key).
    """
    import fjsac_jax as fj
    from fjsac_jax.loop import member_keys

    settings = fj.loop_settings(**loop["settings"]) if loop["settings"] else fj.ideal_loop()
    seed, streams, n = loop["seed"], loop["key_streams"], scenario_size(train)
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
