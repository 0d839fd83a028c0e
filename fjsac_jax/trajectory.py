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


class Trajectory(NamedTuple):
    """A polyline ``waypoints[0] → … → waypoints[K]`` reached at ``times[0..K]``.

    Between waypoints the desired point moves at constant velocity; after the
    last time it rests on the last waypoint. ``corners`` lists the interior
    waypoints that are corners of the SPEC §7 metrics (None: all of them).
    """

    waypoints: jax.Array  # (K+1, 2) positions [m]
    times: jax.Array  # (K+1,) arrival times [s], times[0] = 0, strictly increasing
    corners: jax.Array | None = None  # (C,) int32 indices (1..K−1) of the corner waypoints


def corner_indices(trajectory: Trajectory):
    """Indices of the corner waypoints, (C,) (all interior waypoints when ``corners`` is None)."""
    if trajectory.corners is None:
        return np.arange(1, trajectory.waypoints.shape[0] - 1, dtype=np.int32)
    return trajectory.corners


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


def desired_state(trajectory: Trajectory, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Desired position and velocity ``(x_rd(t), ẋ_rd(t))``, each (2,).

    The segment is the number of interior times ≤ t, so at a corner the new
    segment's velocity already applies (SPEC §6); past the last time the
    velocity is zero.
    """
    wp, ts = trajectory.waypoints, trajectory.times
    seg = jnp.clip(jnp.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)
    p0, p1 = wp[seg], wp[seg + 1]
    vel = (p1 - p0) / (ts[seg + 1] - ts[seg])
    finished = t >= ts[-1]
    pos = jnp.where(finished, wp[-1], p0 + (t - ts[seg]) * vel)
    return pos, jnp.where(finished, jnp.zeros_like(vel), vel)


def validate_trajectory(trajectory: Trajectory) -> Trajectory:
    """Re-check a user-built :class:`Trajectory` (skipped when traced)."""
    if not isinstance(trajectory, Trajectory):
        raise ValueError(f"trajectory must be a Trajectory, got {type(trajectory).__name__}")
    corners = "all" if trajectory.corners is None else trajectory.corners
    return polyline_trajectory(trajectory.waypoints, trajectory.times, corners=corners)
