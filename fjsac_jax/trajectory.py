"""Desired end-effector trajectories: piecewise-linear paths in time (SPEC §3)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ._validate import is_traced


class Trajectory(NamedTuple):
    """A polyline ``waypoints[0] → … → waypoints[K]`` reached at ``times[0..K]``.

    Between waypoints the desired point moves at constant velocity; after the
    last time it rests on the last waypoint. Interior waypoints are the
    "corners" of the SPEC §7 metrics.
    """

    waypoints: jax.Array  # (K+1, 2) positions [m]
    times: jax.Array  # (K+1,) arrival times [s], times[0] = 0, strictly increasing


def polyline_trajectory(waypoints: ArrayLike, times: ArrayLike) -> Trajectory:
    """A validated :class:`Trajectory` through ``waypoints`` at ``times``.

    Raises:
        ValueError: if shapes disagree, times do not start at 0 or do not increase.
    """
    wp = np.asarray(waypoints, dtype=np.float64)
    ts = np.asarray(times, dtype=np.float64)
    if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 2:
        raise ValueError(f"waypoints must have shape (K+1, 2) with K >= 1, got {wp.shape}")
    if ts.shape != (wp.shape[0],):
        raise ValueError(f"times must have shape ({wp.shape[0]},), got {ts.shape}")
    if not (np.all(np.isfinite(wp)) and np.all(np.isfinite(ts))):
        raise ValueError("waypoints and times must be finite")
    if ts[0] != 0.0 or not np.all(np.diff(ts) > 0):
        raise ValueError(f"times must start at 0 and strictly increase, got {ts.tolist()}")
    return Trajectory(waypoints=wp, times=ts)


def square_trajectory(side: float = 12.6, side_time: float = 15.0) -> Trajectory:
    """The paper's square: centred on the base, counter-clockwise from the lower-right corner.

    Example:
        >>> square_trajectory().waypoints[1].tolist()
        [6.3, 6.3]
    """
    h = side / 2.0
    corners = [(h, -h), (h, h), (-h, h), (-h, -h), (h, -h)]
    return polyline_trajectory(corners, side_time * np.arange(5))


def circle_trajectory(radius: float = 6.3, period: float = 60.0, segments: int = 240) -> Trajectory:
    """A circle about the base, counter-clockwise from angle −π/4, as a fine polyline."""
    if segments < 3:
        raise ValueError(f"segments must be >= 3, got {segments}")
    angles = -np.pi / 4 + 2 * np.pi * np.arange(segments + 1) / segments
    pts = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return polyline_trajectory(pts, period * np.arange(segments + 1) / segments)


def desired_state(trajectory: Trajectory, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Desired position and velocity ``(x_rd(t), ẋ_rd(t))``, each (2,).

    The segment is the number of interior times ≤ t, so at a corner the new
    segment's velocity already applies (SPEC §6); past the last time the
    velocity is zero.
    """
    wp, ts = trajectory.waypoints, trajectory.times
    seg = jnp.sum(t >= ts[1:-1])
    p0, p1 = wp[seg], wp[seg + 1]
    vel = (p1 - p0) / (ts[seg + 1] - ts[seg])
    finished = t >= ts[-1]
    pos = jnp.where(finished, wp[-1], p0 + (t - ts[seg]) * vel)
    return pos, jnp.where(finished, jnp.zeros_like(vel), vel)


def validate_trajectory(trajectory: Trajectory) -> Trajectory:
    """Re-check a user-built :class:`Trajectory` (skipped when traced)."""
    if not isinstance(trajectory, Trajectory):
        raise ValueError(f"trajectory must be a Trajectory, got {type(trajectory).__name__}")
    if is_traced(trajectory):
        return trajectory
    return polyline_trajectory(trajectory.waypoints, trajectory.times)
