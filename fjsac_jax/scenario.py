"""Scenarios: the situations a gain set must survive, as one batch of members.

A :class:`Scenario` is a batch of members, each a plant and a path. It is
built once, from flags and files, and consumed alike by :func:`fjsac_jax.sweep`,
:func:`fjsac_jax.simulate_batch`, the tuning objective and the held-out
evaluation: none of them grows a special case for several paths or plants.
Paths of different lengths share one batch as padded arrays
(:func:`fjsac_jax.stack_trajectories`), so one compiled program serves them all.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import numpy as np

from .loop import LoopSettings, ideal_loop, validate_loop
from .params import PlantParams, validate_plant
from .trajectory import Trajectory, is_batched, member_trajectory, stack_trajectories


class Scenario(NamedTuple):
    """A batch of closed-loop situations (a pytree; every leaf leads with the member axis B).

    ``trajectory`` may also be a single, unbatched path shared by every member
    (the sweeps over one path keep it so: its commands are then computed once
    for the whole batch). ``loop`` and ``key`` are the loop's non-idealities and
    random keys per member (:mod:`fjsac_jax.loop`); None is the ideal loop of SPEC §6.
    """

    plant: PlantParams  # every field (B, ...)
    trajectory: Trajectory  # one path (K+1, 2) for all, or one per member (B, K+1, 2), padded
    loop: LoopSettings | None = None  # every field (B, ...), or None: the ideal loop
    key: jax.Array | None = None  # (B, 2) one jax.random key per member, or None


def with_loop(scenario: Scenario, loop: LoopSettings | None, keys=None) -> Scenario:
    """``scenario`` with every member on ``loop`` (shared, or one per member) and its own key.

    ``keys``: (B, 2) keys, or None for keys ``0 … B−1`` (``PRNGKey(i)``). ``loop=None`` leaves the ideal loop.

    Example:
        >>> import fjsac_jax as fj
        >>> s = with_loop(fj.scenario_grid(fj.plant_batch(stiffness=[200.0, 800.0]), [fj.square_trajectory()]),
        ...               fj.loop_settings(noise_pos=1e-3))
        >>> s.key.shape
        (2, 2)
    """
    if loop is None:
        return scenario._replace(loop=None, key=None)
    loop = validate_loop(loop)
    n = scenario_size(scenario)
    shapes = LoopSettings((), (), (), (), (), (2,))
    loop = LoopSettings(*(np.broadcast_to(np.asarray(v, float), (n,) + shape).copy()
                          for v, shape in zip(loop, shapes, strict=True)))
    if keys is None:
        keys = np.stack([np.asarray(jax.random.PRNGKey(i)) for i in range(n)])
    keys = np.asarray(keys)
    if keys.shape != (n, 2):
        raise ValueError(f"keys must be one jax.random key per member, shape ({n}, 2), got {keys.shape}")
    return scenario._replace(loop=loop, key=keys)


def scenario_size(scenario: Scenario) -> int:
    """Number of members B."""
    return int(np.shape(scenario.plant.stiffness)[0])


def as_scenario(members: Scenario | PlantParams, trajectory: Trajectory | None = None) -> Scenario:
    """A :class:`Scenario` from a scenario, or from a plant batch and one shared path.

    Raises:
        ValueError: for a scenario given together with a separate ``trajectory``.
    """
    if isinstance(members, Scenario):
        if trajectory is not None:
            raise ValueError("a Scenario carries its own paths; do not pass trajectory= as well")
        return members
    from .trajectory import square_trajectory

    return Scenario(members, trajectory if trajectory is not None else square_trajectory())


def scenario_grid(plants: PlantParams, paths: Sequence[Trajectory]) -> Scenario:
    """Every plant of the batch on every path: ``len(paths) · P`` members, path-major.

    Example:
        >>> import fjsac_jax as fj
        >>> s = fj.scenario_grid(fj.plant_batch(stiffness=[200.0, 800.0]), [fj.square_trajectory()] * 3)
        >>> fj.scenario_size(s)
        6
    """
    plants = validate_plant(plants, batch=True)
    paths = list(paths)
    if not paths:
        raise ValueError("scenario_grid needs at least one path")
    n = int(np.shape(plants.stiffness)[0])
    if len(paths) == 1:
        return Scenario(plants, paths[0])
    stacked = stack_trajectories(paths)
    path_index = np.repeat(np.arange(len(paths)), n)
    plant_index = np.tile(np.arange(n), len(paths))
    return Scenario(_take(plants, plant_index), _take(stacked, path_index))


def concat_scenarios(scenarios: Sequence[Scenario]) -> Scenario:
    """Members of several scenarios in one batch (their paths padded to one shape)."""
    scenarios = list(scenarios)
    if len(scenarios) == 1:
        return scenarios[0]
    plants = PlantParams(*(np.concatenate([np.asarray(a) for a in leaves])
                           for leaves in zip(*(s.plant for s in scenarios), strict=True)))
    paths = [member_trajectory(s.trajectory, i) if is_batched(s.trajectory) else s.trajectory
             for s in scenarios for i in range(scenario_size(s))]
    sampled = [s.loop is not None for s in scenarios]
    if not any(sampled):
        return Scenario(plants, _share_or_stack(paths))
    # Some members on a realistic loop: the others get the ideal loop's settings (and key 0).
    filled = [s if has else with_loop(s, ideal_loop(), np.zeros((scenario_size(s), 2), np.uint32))
              for s, has in zip(scenarios, sampled, strict=True)]
    loop = LoopSettings(*(np.concatenate([np.asarray(a) for a in leaves])
                          for leaves in zip(*(s.loop for s in filled), strict=True)))
    keys = np.concatenate([np.asarray(s.key) for s in filled])
    return Scenario(plants, _share_or_stack(paths), loop, keys)


def take_members(scenario: Scenario, index) -> Scenario:
    """The members ``index`` (an integer array or slice) of a scenario."""
    paths = _take(scenario.trajectory, index) if is_batched(scenario.trajectory) else scenario.trajectory
    return Scenario(_take(scenario.plant, index), paths, _take(scenario.loop, index), _take(scenario.key, index))


def member_path(scenario: Scenario, index: int) -> Trajectory:
    """The path of member ``index``, without padding."""
    return member_trajectory(scenario.trajectory, index)


def _share_or_stack(paths: list[Trajectory]) -> Trajectory:
    first = paths[0]
    same = all(p.waypoints.shape == first.waypoints.shape
               and np.array_equal(np.asarray(p.waypoints), np.asarray(first.waypoints))
               and np.array_equal(np.asarray(p.times), np.asarray(first.times))
               and np.array_equal(np.asarray(p.corners), np.asarray(first.corners)) for p in paths[1:])
    return first if same else stack_trajectories(paths)


def _take(tree, index):
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[index], tree)
