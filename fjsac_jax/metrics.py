"""Reported performance metrics (SPEC §7), exact (hard max) versions.

Every metric is built from :class:`MetricStats`, partial sums and maxima over
a block of rows that merge associatively, so a sweep can reduce time chunks
inside its scan and land on the same numbers as a full rollout.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .simulate import Rollout
from .trajectory import Trajectory, corner_indices, count_at_most

#: Length of the overshoot window after each corner [s] (SPEC §7).
OVERSHOOT_WINDOW = 5.0
#: Settling time excluded from the residual-oscillation window [s] (SPEC §7).
SETTLE_TIME = 2.0


class MetricStats(NamedTuple):
    """Mergeable partial statistics of a block of rows."""

    overshoot_max: jax.Array  # (C,) max of (x_r − C_k)·d_k in window k, −inf if none
    overshoot_count: jax.Array  # (C,) rows in window k
    model_sumsq: jax.Array  # () Σ ‖p_m − x_r‖²
    model_max: jax.Array  # () max ‖p_m − x_r‖
    path_sumsq: jax.Array  # () Σ ‖x_rd − x_r‖²
    path_max: jax.Array  # () max ‖x_rd − x_r‖
    rows: jax.Array  # () number of rows
    osc_sumsq: jax.Array  # (S,) Σ cross-track² in side window k
    osc_count: jax.Array  # (S,) rows in side window k
    torque_sumsq: jax.Array  # () Σ τ_i² over rows and joints
    torque_peak: jax.Array  # () max |τ_i|
    deflection_peak: jax.Array  # () max |q_i − q_m,i|


class Metrics(NamedTuple):
    """SPEC §7 metrics of one rollout (inf when it diverged; NaN for an unreached corner)."""

    corner_overshoots: jax.Array  # (C,) [m]
    model_error_rms: jax.Array  # () [m]
    model_error_max: jax.Array  # () [m]
    path_error_rms: jax.Array  # () [m]
    path_error_max: jax.Array  # () [m]
    residual_oscillation: jax.Array  # (S,) RMS cross-track per side [m]
    torque_peak: jax.Array  # () [N·m]
    torque_rms: jax.Array  # () [N·m]
    deflection_peak: jax.Array  # () [rad]
    diverged: jax.Array  # () bool


class PathProjections(NamedTuple):
    """Each row projected on its corner and its segment (shared by metrics and smooth losses).

    One entry per row, not one per row and corner, so a path with hundreds of
    segments (a fine circle) costs no more memory than the square.
    """

    corner: jax.Array  # (N,) int, the corner whose overshoot window holds the row; C (= none) otherwise
    along: jax.Array  # (N,) (x_r − C_k)·d_k, distance past that corner along its arriving segment
    segment: jax.Array  # (N,) int, the segment whose residual window [t_k + 2 s, t_k+1) holds the row; S otherwise
    cross: jax.Array  # (N,) cross-track deviation from the segment being travelled
    # Windows are closed, so where one ends on the next corner's time (a segment shorter than
    # 5 s) the row at that time belongs to both: ``corner_end`` is the earlier corner (C if none).
    corner_end: jax.Array  # (N,) int
    along_end: jax.Array  # (N,) ``along`` for that earlier corner

    def overshoot_rows(self) -> tuple[jax.Array, jax.Array]:
        """``(corner ids, along)`` of every (row, window) pair, (2N,) each."""
        return jnp.concatenate([self.corner, self.corner_end]), jnp.concatenate([self.along, self.along_end])


def path_projections(
    t: jax.Array, x_r: jax.Array, trajectory: Trajectory, overshoot_window: float = OVERSHOOT_WINDOW,
    x_rd: jax.Array | None = None,
) -> PathProjections:
    """Window indices and projections of positions ``x_r`` (N, 2) at times ``t`` (N,) (SPEC §7, §7a).

    ``along`` is how far ``x_r`` is past the corner along the arriving direction d_k,
    less how far the desired point ``x_rd`` (N, 2) itself is past it,
    ``(x_r − C_k)·d_k − max(0, (x_rd − C_k)·d_k)``. On the square (and at any turn of
    90° or more) the second term is 0 and this is SPEC §7's formula; at a shallower turn
    the next segment itself runs on along d_k, and SPEC's formula would count that
    progress as overshoot (3 m at a 45° turn). Without ``x_rd`` the second term is left out.
    """
    wp, ts = jnp.asarray(trajectory.waypoints), jnp.asarray(trajectory.times)  # traced rows index them
    n_seg = wp.shape[0] - 1
    seg = wp[1:] - wp[:-1]
    length = jnp.sqrt(seg[:, 0] ** 2 + seg[:, 1] ** 2)
    moving = length > 0  # a zero-length segment is a rest (padding): no direction, no residual window
    direction = seg / jnp.where(moving, length, 1.0)[:, None]
    normal = jnp.stack([-direction[:, 1], direction[:, 0]], axis=-1)
    # t_n = n·dt may land a rounding error off a window edge (the end of the path sets the scale:
    # a padded path's last time is a rest far beyond it).
    eps = 1e-9 * (1.0 + jnp.max(jnp.where(jnp.concatenate([moving[:1], moving]), ts, 0.0)))
    s = jnp.clip(count_at_most(ts, t + eps) - 1, 0, n_seg - 1)
    in_side = (t >= ts[s] + SETTLE_TIME - eps) & (t < ts[s + 1] - eps) & moving[s]
    cross = _project(x_r, wp[s], normal[s])
    index = corner_indices(trajectory)
    n_corners = index.shape[0]
    if n_corners == 0:
        corner, along = jnp.zeros(t.shape, jnp.int32), jnp.zeros_like(t)
        corner_end, along_end = corner, along
    else:
        # An empty corner slot (index 0, padding) gets an infinite time: no row falls in its window.
        t_c = jnp.where(index > 0, ts[index], jnp.inf)
        window = jnp.where(index > 0, jnp.minimum(overshoot_window, ts[index + 1] - ts[index]), 0.0)
        c = jnp.clip(count_at_most(t_c, t + eps) - 1, 0, n_corners - 1)
        in_window = (t >= t_c[c] - eps) & (t <= t_c[c] + window[c] + eps)
        corner = jnp.where(in_window, c, n_corners).astype(jnp.int32)
        points, arriving = wp[index], direction[index - 1]

        def past(k):
            ahead = _project(x_r, points[k], arriving[k])
            if x_rd is None:
                return ahead
            return ahead - jnp.maximum(_project(x_rd, points[k], arriving[k]), 0.0)

        along = past(c)
        p = jnp.maximum(c - 1, 0)
        closes_previous = (c > 0) & (t <= t_c[p] + window[p] + eps)
        corner_end = jnp.where(closes_previous, p, n_corners).astype(jnp.int32)
        along_end = past(p)
    return PathProjections(corner=corner, along=along, segment=jnp.where(in_side, s, n_seg).astype(jnp.int32),
                           cross=cross, corner_end=corner_end, along_end=along_end)


def _project(x_r: jax.Array, origins: jax.Array, axes: jax.Array) -> jax.Array:
    """``(x_r[n] − origins[n]) · axes[n]``, (N,); written out (a 2-term dot is cheaper than an einsum)."""
    return (x_r[:, 0] - origins[:, 0]) * axes[:, 0] + (x_r[:, 1] - origins[:, 1]) * axes[:, 1]


def segment_max(values: jax.Array, ids: jax.Array, count: int) -> jax.Array:
    """Max of ``values`` per id in ``[0, count)`` (−inf where none); ids equal to ``count`` are dropped."""
    return jax.ops.segment_max(values, ids, num_segments=count + 1)[:count]


def segment_sum(values: jax.Array, ids: jax.Array, count: int) -> jax.Array:
    """Sum of ``values`` per id in ``[0, count)``; ids equal to ``count`` are dropped."""
    return jax.ops.segment_sum(values, ids, num_segments=count + 1)[:count]


def _sq_norm(v: jax.Array) -> jax.Array:
    """``‖v‖²`` over a last axis of size 2, written out."""
    return v[..., 0] ** 2 + v[..., 1] ** 2


def metric_stats(
    t: jax.Array,
    x_r: jax.Array,
    p_m: jax.Array,
    x_rd: jax.Array,
    tau: jax.Array,
    deflection: jax.Array,
    trajectory: Trajectory,
    overshoot_window: float = OVERSHOOT_WINDOW,
) -> MetricStats:
    """Partial statistics of rows ``t`` (N,), positions (N, 2), torques and deflections (N, 2)."""
    proj = path_projections(t, x_r, trajectory, overshoot_window, x_rd=x_rd)
    n_corners = corner_indices(trajectory).shape[0]
    n_seg = trajectory.waypoints.shape[0] - 1
    corner_ids, along = proj.overshoot_rows()
    in_win = corner_ids < n_corners
    in_side = proj.segment < n_seg
    model = _sq_norm(p_m - x_r)
    path = _sq_norm(x_rd - x_r)
    zero = jnp.zeros((), t.dtype)
    return MetricStats(
        overshoot_max=segment_max(jnp.where(in_win, along, -jnp.inf), corner_ids, n_corners),
        overshoot_count=segment_sum(in_win.astype(jnp.int32), corner_ids, n_corners),
        model_sumsq=jnp.sum(model),
        model_max=jnp.sqrt(jnp.max(model, initial=zero)),
        path_sumsq=jnp.sum(path),
        path_max=jnp.sqrt(jnp.max(path, initial=zero)),
        rows=jnp.asarray(t.shape[0], jnp.int32),
        osc_sumsq=segment_sum(jnp.where(in_side, proj.cross**2, 0.0), proj.segment, n_seg),
        osc_count=segment_sum(in_side.astype(jnp.int32), proj.segment, n_seg),
        torque_sumsq=jnp.sum(tau**2),
        torque_peak=jnp.max(jnp.abs(tau), initial=zero),
        deflection_peak=jnp.max(jnp.abs(deflection), initial=zero),
    )


def empty_stats(trajectory: Trajectory, dtype=jnp.float64) -> MetricStats:
    """The identity of :func:`merge_stats` (statistics of no rows)."""
    corners = corner_indices(trajectory).shape[0]
    sides = trajectory.waypoints.shape[0] - 1
    zero = jnp.zeros((), dtype)
    count = jnp.zeros((), jnp.int32)
    return MetricStats(
        overshoot_max=jnp.full((corners,), -jnp.inf, dtype),
        overshoot_count=jnp.zeros((corners,), jnp.int32),
        model_sumsq=zero, model_max=zero, path_sumsq=zero, path_max=zero, rows=count,
        osc_sumsq=jnp.zeros((sides,), dtype), osc_count=jnp.zeros((sides,), jnp.int32),
        torque_sumsq=zero, torque_peak=zero, deflection_peak=zero,
    )


def merge_stats(a: MetricStats, b: MetricStats) -> MetricStats:
    """Combine the statistics of two disjoint blocks of rows."""
    maxed = {"overshoot_max", "model_max", "path_max", "torque_peak", "deflection_peak"}
    return MetricStats(
        *(
            jnp.maximum(x, y) if name in maxed else x + y
            for name, x, y in zip(MetricStats._fields, a, b, strict=True)
        )
    )


def finalize_stats(stats: MetricStats, diverged: jax.Array) -> Metrics:
    """Turn statistics into :class:`Metrics`; a diverged run reports inf everywhere."""
    reached = stats.overshoot_count > 0
    overshoot = jnp.where(reached, jnp.maximum(0.0, stats.overshoot_max), jnp.nan)
    rows = jnp.maximum(stats.rows, 1)
    osc = jnp.where(
        stats.osc_count > 0, jnp.sqrt(stats.osc_sumsq / jnp.maximum(stats.osc_count, 1)), jnp.nan
    )
    metrics = Metrics(
        corner_overshoots=overshoot,
        model_error_rms=jnp.sqrt(stats.model_sumsq / rows),
        model_error_max=stats.model_max,
        path_error_rms=jnp.sqrt(stats.path_sumsq / rows),
        path_error_max=stats.path_max,
        residual_oscillation=osc,
        torque_peak=stats.torque_peak,
        torque_rms=jnp.sqrt(stats.torque_sumsq / (2 * rows)),
        deflection_peak=stats.deflection_peak,
        diverged=diverged,
    )
    inf = jnp.asarray(jnp.inf, stats.model_sumsq.dtype)
    return metrics._replace(
        **{
            name: jnp.where(diverged, inf, value)
            for name, value in metrics._asdict().items()
            if name != "diverged"
        }
    )


def rollout_stats(rollout: Rollout, overshoot_window: float = OVERSHOOT_WINDOW) -> MetricStats:
    """:class:`MetricStats` of a whole single rollout."""
    return metric_stats(
        rollout.t,
        rollout.y[:, :2],
        rollout.y_m[:, :2],
        rollout.x_rd,
        rollout.tau,
        rollout.q - rollout.q_m,
        rollout.trajectory,
        overshoot_window,
    )


def _single(rollout: Rollout, overshoot_window: float) -> Metrics:
    return finalize_stats(rollout_stats(rollout, overshoot_window), rollout.diverged)


def compute_metrics(rollout: Rollout, overshoot_window: float = OVERSHOOT_WINDOW) -> Metrics:
    """All SPEC §7 metrics of a rollout (a batched rollout gives batched metrics).

    Example:
        >>> import fjsac_jax as fj
        >>> m = fj.compute_metrics(fj.simulate(fj.default_plant(), fj.paper_gains()))
        >>> float(m.torque_peak) > 0
        True
    """
    return _metrics_jit(rollout, overshoot_window, batch_dims=np.ndim(rollout.t) - 1)


@functools.partial(jax.jit, static_argnames=("batch_dims",))
def _metrics_jit(rollout: Rollout, overshoot_window: float, batch_dims: int) -> Metrics:
    # One program per rollout shape: evaluated op by op, the metrics compile about a hundred
    # small programs on their first call (4 s on 2 CPU cores), jitted one (0.3 s). Inside a
    # caller's jit / vmap / grad this is inlined like any other function.
    fn = _single
    for _ in range(batch_dims):
        fn = jax.vmap(fn, in_axes=(0, None))
    return fn(rollout, overshoot_window)


def corner_overshoots(rollout: Rollout, overshoot_window: float = OVERSHOOT_WINDOW) -> jax.Array:
    """How far the end effector runs past each corner along the arriving side, (3,) [m]."""
    return compute_metrics(rollout, overshoot_window).corner_overshoots


def model_following_error(rollout: Rollout) -> tuple[jax.Array, jax.Array]:
    """RMS and max of ‖p_m − x_r‖ over the run [m]."""
    m = compute_metrics(rollout)
    return m.model_error_rms, m.model_error_max


def path_error(rollout: Rollout) -> tuple[jax.Array, jax.Array]:
    """RMS and max of ‖x_rd − x_r‖ over the run [m]."""
    m = compute_metrics(rollout)
    return m.path_error_rms, m.path_error_max


def residual_oscillation(rollout: Rollout) -> jax.Array:
    """RMS cross-track deviation over ``[t_k + 2 s, t_k+1)`` for each side [m]."""
    return compute_metrics(rollout).residual_oscillation


def torque_stats(rollout: Rollout) -> tuple[jax.Array, jax.Array]:
    """Peak |τ_i| and RMS τ over joints and rows [N·m]."""
    m = compute_metrics(rollout)
    return m.torque_peak, m.torque_rms


def peak_deflection(rollout: Rollout) -> jax.Array:
    """Peak joint deflection |q − q_m| [rad]."""
    return compute_metrics(rollout).deflection_peak


def metrics_to_dict(metrics: Metrics) -> dict[str, Any]:
    """JSON-ready dict (floats / lists; inf and NaN kept as floats)."""
    out: dict[str, Any] = {}
    for name, value in metrics._asdict().items():
        arr = np.asarray(value)
        if name == "diverged":
            out[name] = arr.tolist()
        else:
            out[name] = arr.astype(float).tolist()
    return out


def adaptive_gain_norm_per_lap(rollout, laps: int) -> jax.Array:
    """The largest Frobenius norm of the adaptive gains ``K = K_P + K_I`` in each lap, (laps,) (or (B, laps)).

    Needs a rollout with ``SimConfig(record_gains=True)`` whose rows split into ``laps``
    equal parts (a path repeated with :func:`fjsac_jax.repeat_trajectory`). Whether the
    last lap's norm stays near the first's says whether adaptation stays bounded on a long run.

    Raises:
        ValueError: if the gains were not recorded or the rows do not split into ``laps`` laps.
    """
    k = rollout.adaptive_gains
    if k is None:
        raise ValueError("the rollout has no adaptive gains: simulate with SimConfig(record_gains=True)")
    rows = k.shape[-3]
    if isinstance(laps, bool) or not isinstance(laps, int) or laps < 1 or rows % laps:
        raise ValueError(f"laps must be a whole number >= 1 dividing the {rows} recorded rows, got {laps!r}")
    norm = jnp.sqrt(jnp.sum(k**2, axis=(-2, -1)))  # (..., rows)
    return jnp.max(norm.reshape(norm.shape[:-1] + (laps, rows // laps)), axis=-1)
