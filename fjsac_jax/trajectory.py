"""Desired end-effector trajectories: piecewise-linear paths in time (SPEC §3)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ._validate import as_array, is_traced

#: An interior waypoint is a corner when the path turns there by more than this (SPEC §7a) [deg].
CORNER_ANGLE_DEG = 1.0
#: Time between the rest waypoints that :func:`pad_trajectory` appends after a path's end [s].
PAD_INTERVAL = 1e6


class Trajectory(NamedTuple):
    """A polyline ``waypoints[0] → … → waypoints[K]`` reached at ``times[0..K]``.

    Between waypoints the desired point moves at constant velocity; after the
    last time it rests on the last waypoint. ``corners`` lists the interior
    waypoints that are corners of the SPEC §7 metrics (None: all of them); an
    entry 0 is an empty slot (waypoint 0 is never a corner).

    With a leading batch axis on every field (see :func:`stack_trajectories`)
    each member of a batch has its own path: shorter paths are padded with
    rests (repeated last waypoints) and empty corner slots, which the desired
    state, the metrics and the losses treat like the time after the path's end.
    """

    waypoints: jax.Array  # (K+1, 2) positions [m]
    times: jax.Array  # (K+1,) arrival times [s], times[0] = 0, strictly increasing
    corners: jax.Array | None = None  # (C,) int32 indices (1..K−1) of the corner waypoints


def corner_indices(trajectory: Trajectory):
    """Indices of the corner waypoints, (C,) (all interior waypoints when ``corners`` is None); 0 = empty slot."""
    if trajectory.corners is None:
        return np.arange(1, trajectory.waypoints.shape[0] - 1, dtype=np.int32)
    return trajectory.corners


def is_batched(trajectory: Trajectory) -> bool:
    """Whether ``trajectory`` carries one path per batch member (a leading batch axis)."""
    return np.ndim(trajectory.waypoints) == 3


def pad_trajectory(trajectory: Trajectory, num_waypoints: int, num_corners: int) -> Trajectory:
    """The same path with ``num_waypoints`` waypoints and ``num_corners`` corner slots.

    The extra waypoints repeat the last one, :data:`PAD_INTERVAL` seconds apart (a
    rest: zero velocity, no direction, no residual-oscillation window); the extra
    corner slots are 0 (empty). Every SPEC §7 metric of the padded path equals the
    original's, with NaN in the extra corner and segment entries.

    Raises:
        ValueError: if the path already has more waypoints or corners than asked for.
    """
    wp, ts = np.asarray(trajectory.waypoints, np.float64), np.asarray(trajectory.times, np.float64)
    corners = np.asarray(corner_indices(trajectory), np.int32)
    extra, extra_c = num_waypoints - wp.shape[0], num_corners - corners.shape[0]
    if extra < 0 or extra_c < 0:
        raise ValueError(f"cannot pad a path of {wp.shape[0]} waypoints and {corners.shape[0]} corners to "
                         f"{num_waypoints} and {num_corners}")
    return Trajectory(
        waypoints=np.concatenate([wp, np.repeat(wp[-1:], extra, axis=0)]),
        times=np.concatenate([ts, ts[-1] + PAD_INTERVAL * np.arange(1, extra + 1)]),
        corners=np.concatenate([corners, np.zeros(extra_c, np.int32)]),
    )


def stack_trajectories(trajectories: list[Trajectory]) -> Trajectory:
    """One batched :class:`Trajectory` from paths of any lengths (padded, see :func:`pad_trajectory`).

    Example:
        >>> both = stack_trajectories([square_trajectory(), circle_trajectory(segments=8)])
        >>> both.waypoints.shape
        (2, 9, 2)
    """
    trajectories = [validate_trajectory(t) for t in trajectories]
    if not trajectories or any(is_batched(t) for t in trajectories):
        raise ValueError("stack_trajectories needs a non-empty list of single (unbatched) paths")
    n_wp = max(t.waypoints.shape[0] for t in trajectories)
    n_c = max(np.shape(corner_indices(t))[0] for t in trajectories)
    padded = [pad_trajectory(t, n_wp, n_c) for t in trajectories]
    return Trajectory(*(np.stack(leaves) for leaves in zip(*padded, strict=True)))


def member_trajectory(trajectory: Trajectory, index: int) -> Trajectory:
    """Member ``index`` of a batched trajectory, its padding removed (a shared one is returned as is)."""
    if not is_batched(trajectory):
        return trajectory
    wp, ts = np.asarray(trajectory.waypoints[index]), np.asarray(trajectory.times[index])
    corners = np.asarray(trajectory.corners[index])
    keep = 1 + int(np.sum(np.any(np.diff(wp, axis=0) != 0, axis=1)))
    return Trajectory(wp[:keep], ts[:keep], corners[corners > 0])


def _turning_corners(wp: np.ndarray) -> np.ndarray:
    """Interior waypoints where the direction changes by more than :data:`CORNER_ANGLE_DEG`."""
    seg = np.diff(wp, axis=0)
    unit = seg / np.linalg.norm(seg, axis=1, keepdims=True)
    cos_turn = np.clip(np.sum(unit[:-1] * unit[1:], axis=1), -1.0, 1.0)
    return (1 + np.flatnonzero(np.degrees(np.arccos(cos_turn)) > CORNER_ANGLE_DEG)).astype(np.int32)


def polyline_trajectory(waypoints: ArrayLike, times: ArrayLike, corners: str | ArrayLike = "auto") -> Trajectory:
    """A validated :class:`Trajectory` through ``waypoints`` at ``times``.

    Args:
        waypoints: (K+1, 2) positions [m].
        times: (K+1,) arrival times [s], starting at 0 and strictly increasing.
        corners: which interior waypoints are corners of the metrics: ``"auto"``
            (those where the path turns by more than 1°, SPEC §7a; all of them when
            the waypoints are traced), ``"all"``, ``"none"``, or their indices.

    Traced arguments (under jit / vmap / grad) keep only the shape checks.

    Raises:
        ValueError: if shapes disagree, values are not finite, times do not start at
            0 or do not increase, two consecutive waypoints coincide, or a corner index
            is not an interior waypoint.
    """
    wp, ts = as_array("waypoints", waypoints), as_array("times", times)
    if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 2:
        raise ValueError(f"waypoints must have shape (K+1, 2) with K >= 1, got {tuple(wp.shape)}")
    if ts.shape != (wp.shape[0],):
        raise ValueError(f"times must have shape ({wp.shape[0]},), got {tuple(ts.shape)}")
    if not is_traced(wp) and not np.all(np.isfinite(wp)):
        raise ValueError("waypoints must be finite")
    if not is_traced(ts):
        if not np.all(np.isfinite(ts)):
            raise ValueError("times must be finite")
        if ts[0] != 0.0 or not np.all(np.diff(ts) > 0):
            raise ValueError(f"times must start at 0 and strictly increase, got {ts.tolist()}")
    if not is_traced(wp) and np.any(np.linalg.norm(np.diff(wp, axis=0), axis=1) == 0):
        raise ValueError("consecutive waypoints must differ (a zero-length segment has no direction)")
    return Trajectory(waypoints=wp, times=ts, corners=_corner_array(corners, wp))


def _corner_array(corners: str | ArrayLike, wp) -> np.ndarray:
    interior = wp.shape[0] - 2
    if isinstance(corners, str):
        if corners == "auto":
            return np.arange(1, interior + 1, dtype=np.int32) if is_traced(wp) else _turning_corners(np.asarray(wp))
        if corners == "all":
            return np.arange(1, interior + 1, dtype=np.int32)
        if corners == "none":
            return np.zeros(0, np.int32)
        raise ValueError(f"corners must be 'auto', 'all', 'none' or indices, got {corners!r}")
    if is_traced(corners):
        return jnp.asarray(corners, jnp.int32)
    index = np.asarray(corners)
    if index.ndim != 1 or (index.size and (not np.issubdtype(index.dtype, np.integer) or index.min() < 1
                                          or index.max() > interior or np.any(np.diff(index) <= 0))):
        raise ValueError(f"corner indices must be increasing interior waypoint indices in [1, {interior}], "
                         f"got {index.tolist()}")
    return index.astype(np.int32)


def square_trajectory(side: ArrayLike = 12.6, side_time: ArrayLike = 15.0) -> Trajectory:
    """The paper's square: centred on the base, counter-clockwise from the lower-right corner.

    Example:
        >>> square_trajectory().waypoints[1].tolist()
        [6.3, 6.3]
    """
    xp = jnp if is_traced(side, side_time) else np
    h = 0.5 * xp.asarray(side, dtype=float)
    unit = xp.asarray([(1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)])
    return polyline_trajectory(h * unit, xp.asarray(side_time, dtype=float) * xp.arange(5.0), corners="all")


def circle_trajectory(radius: ArrayLike = 6.3, period: ArrayLike = 60.0, segments: int = 240,
                      turns: float = 1.0) -> Trajectory:
    """A circle about the base, counter-clockwise from angle −π/4, as a fine polyline.

    ``turns`` laps of ``period`` seconds each, ``segments`` straight pieces per lap.
    A circle has no corners (SPEC §7a): its metrics leave out the overshoot.
    ``radius`` and ``period`` may be traced; ``segments`` and ``turns`` are static.

    Raises:
        ValueError: for fewer than 3 segments or a non-positive number of turns.
    """
    if isinstance(segments, bool) or not isinstance(segments, int) or segments < 3:
        raise ValueError(f"segments must be an integer >= 3, got {segments!r}")
    if not isinstance(turns, int | float) or not turns > 0:
        raise ValueError(f"turns must be a number > 0, got {turns!r}")
    n = max(1, round(segments * turns))
    xp = jnp if is_traced(radius, period) else np
    fraction = turns * np.arange(n + 1) / n
    angles = -np.pi / 4 + 2 * np.pi * fraction
    pts = xp.asarray(radius, dtype=float) * xp.stack([xp.cos(angles), xp.sin(angles)], axis=1)
    return polyline_trajectory(pts, xp.asarray(period, dtype=float) * fraction, corners="none")


def reverse_trajectory(trajectory: Trajectory) -> Trajectory:
    """The same path run backwards in the same time (the square clockwise, a circle the other way).

    Waypoint ``i`` becomes waypoint ``K − i``, reached at ``T − t_i``; a corner stays a corner.

    Example:
        >>> reverse_trajectory(square_trajectory()).waypoints[1].tolist()
        [-6.3, -6.3]
    """
    trajectory = validate_trajectory(trajectory)
    if is_batched(trajectory):
        raise ValueError("reverse_trajectory takes a single path, not a batch")
    wp, ts = np.asarray(trajectory.waypoints), np.asarray(trajectory.times)
    last = wp.shape[0] - 1
    corners = np.sort(last - np.asarray(corner_indices(trajectory))).astype(np.int32)
    return Trajectory(waypoints=wp[::-1].copy(), times=(ts[-1] - ts[::-1]).copy(), corners=corners)


def repeat_trajectory(trajectory: Trajectory, laps: int) -> Trajectory:
    """A closed path run ``laps`` times in a row (a 10-lap square is a 600 s path).

    Each lap's corners stay corners, and so does the waypoint where one lap
    meets the next if the path turns there (the square's start corner; not the
    circle's, which has none).

    Raises:
        ValueError: for ``laps`` not a whole number >= 1, a batch, or a path that does not end where it starts.

    Example:
        >>> repeat_trajectory(square_trajectory(), 2).times[-1].item()
        120.0
    """
    if isinstance(laps, bool) or not isinstance(laps, int | np.integer) or laps < 1:
        raise ValueError(f"laps must be a whole number >= 1, got {laps!r}")
    trajectory = validate_trajectory(trajectory)
    if is_batched(trajectory):
        raise ValueError("repeat_trajectory takes a single path, not a batch")
    if laps == 1:
        return trajectory
    wp, ts = np.asarray(trajectory.waypoints), np.asarray(trajectory.times)
    if np.linalg.norm(wp[-1] - wp[0]) > 1e-9 * max(1.0, float(np.max(np.abs(wp)))):
        raise ValueError(f"laps need a closed path: this one ends at {wp[-1].tolist()}, not at its start "
                         f"{wp[0].tolist()}")
    k, period = wp.shape[0] - 1, float(ts[-1])
    corners = np.asarray(corner_indices(trajectory))
    corners = corners[corners > 0]
    junction = corners.size > 0 and _turning_corners(np.stack([wp[-2], wp[0], wp[1]])).size > 0
    all_wp = np.concatenate([wp] + [wp[1:]] * (laps - 1))
    all_ts = np.concatenate([ts] + [ts[1:] + lap * period for lap in range(1, laps)])
    lap_corners = [corners + lap * k for lap in range(laps)]
    joins = [np.array([lap * k]) for lap in range(1, laps)] if junction else []
    all_corners = np.sort(np.concatenate(lap_corners + joins)).astype(np.int32)
    return Trajectory(waypoints=all_wp, times=all_ts, corners=all_corners)


#: Up to this many sorted times, :func:`count_at_most` compares with every one (one fused kernel);
#: beyond, it searches (a while loop of several kernels, O(log n) a query). The same index either way.
COMPARE_ALL_UP_TO = 64


def count_at_most(times: jax.Array, t: jax.Array) -> jax.Array:
    """How many of the nondecreasing ``times`` are ≤ ``t`` (``searchsorted(..., side="right")``)."""
    method = "compare_all" if times.shape[-1] <= COMPARE_ALL_UP_TO else "scan"
    return jnp.searchsorted(times, t, side="right", method=method)


def desired_state(trajectory: Trajectory, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Desired position and velocity ``(x_rd(t), ẋ_rd(t))``, each (2,).

    The segment is the number of interior times ≤ t, so at a corner the new
    segment's velocity already applies (SPEC §6); past the last time the
    velocity is zero.
    """
    wp, ts = trajectory.waypoints, trajectory.times
    seg = jnp.clip(count_at_most(ts, t) - 1, 0, ts.shape[0] - 2)
    p0, p1 = wp[seg], wp[seg + 1]
    vel = (p1 - p0) / (ts[seg + 1] - ts[seg])
    finished = t >= ts[-1]
    pos = jnp.where(finished, wp[-1], p0 + (t - ts[seg]) * vel)
    return pos, jnp.where(finished, jnp.zeros_like(vel), vel)


def validate_trajectory(trajectory: Trajectory) -> Trajectory:
    """Re-check a user-built :class:`Trajectory` (values skipped when traced).

    A batched trajectory (from :func:`stack_trajectories`) gets its shapes, finite
    values and increasing times checked per member; its padding rests are allowed.
    """
    if not isinstance(trajectory, Trajectory):
        raise ValueError(f"trajectory must be a Trajectory, got {type(trajectory).__name__}")
    if is_batched(trajectory):
        return _validate_batched(trajectory)
    if _is_padded(trajectory):  # from pad_trajectory: its rests and empty corner slots are allowed
        one = _validate_batched(jax.tree_util.tree_map(lambda a: a[None], trajectory))
        return jax.tree_util.tree_map(lambda a: a[0], one)
    corners = "all" if trajectory.corners is None else trajectory.corners
    return polyline_trajectory(trajectory.waypoints, trajectory.times, corners=corners)


def _is_padded(trajectory: Trajectory) -> bool:
    """A concrete path that ends in rests or has empty (0) corner slots, as :func:`pad_trajectory` makes."""
    if is_traced(trajectory.waypoints, trajectory.corners) or trajectory.corners is None:
        return False
    wp = np.asarray(trajectory.waypoints)
    rests = wp.ndim == 2 and wp.shape[0] > 2 and np.array_equal(wp[-1], wp[-2])
    return bool(rests or np.any(np.asarray(trajectory.corners) == 0))


def _validate_batched(trajectory: Trajectory) -> Trajectory:
    wp, ts = as_array("waypoints", trajectory.waypoints), as_array("times", trajectory.times)
    size = wp.shape[0]
    if wp.shape[1] < 2 or wp.shape[2] != 2 or ts.shape != wp.shape[:2]:
        raise ValueError(f"batched waypoints must be (B, K+1, 2) and times (B, K+1), got {tuple(wp.shape)} "
                         f"and {tuple(ts.shape)}")
    corners = trajectory.corners
    if corners is None:
        corners = np.broadcast_to(np.arange(1, wp.shape[1] - 1, dtype=np.int32), (size, wp.shape[1] - 2))
    if np.ndim(corners) != 2 or np.shape(corners)[0] != size:
        raise ValueError(f"batched corners must be (B, C) with B = {size}, got {tuple(np.shape(corners))}")
    if not is_traced(wp, ts):
        if not (np.all(np.isfinite(wp)) and np.all(np.isfinite(ts))):
            raise ValueError("waypoints and times must be finite")
        if np.any(ts[:, 0] != 0.0) or np.any(np.diff(ts, axis=1) <= 0):
            raise ValueError("every member's times must start at 0 and strictly increase")
    if not is_traced(corners):
        corners = np.asarray(corners)
        if corners.size and (corners.min() < 0 or corners.max() > wp.shape[1] - 2):
            raise ValueError(f"corner indices must be interior waypoints in [1, {wp.shape[1] - 2}] (0 = empty)")
        corners = corners.astype(np.int32)
    return Trajectory(waypoints=wp, times=ts, corners=corners)
