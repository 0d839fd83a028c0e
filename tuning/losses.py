"""Differentiable (smooth) versions of the SPEC §7 metrics, for the tuning losses.

The reported numbers are always the exact metrics of :mod:`fjsac_jax.metrics`;
these smooth surrogates exist only to give useful gradients.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from fjsac_jax.metrics import OVERSHOOT_WINDOW, path_projections, segment_max, segment_sum
from fjsac_jax.simulate import Rollout
from fjsac_jax.trajectory import corner_indices

#: Soft-max temperature of the overshoot [1/m]: the log-sum-exp overstates the max by at
#: most ln(N)/T = 0.6 mm for the N = 500 rows of a 5 s window at 10 ms, far less in practice.
OVERSHOOT_TEMPERATURE = 1e4
#: Soft-max temperature of the peak torque, relative to the reference peak (1/T = 0.2 %).
TORQUE_TEMPERATURE = 500.0


class LossWeights(NamedTuple):
    """Weights of the loss terms (traced, so a Pareto sweep does not recompile).

    Every term except ``peak_torque`` and ``divergence`` is normalised by its value
    for the starting gains at the same stiffness, so 1.0 means "as good as the start".
    """

    overshoot: float = 1.0  # soft worst corner overshoot
    tracking: float = 1.0  # RMS model-following error ‖p_m − x_r‖
    path: float = 0.0  # RMS path error ‖x_rd − x_r‖
    oscillation: float = 0.5  # mean residual cross-track RMS
    effort: float = 0.0  # RMS torque
    peak_torque: float = 50.0  # squared hinge on peak torque above ``torque_limit``
    divergence: float = 10.0  # added once per diverged member
    torque_limit: float = 0.95  # allowed peak torque, as a fraction of the starting gains'


class LossTerms(NamedTuple):
    """Smooth metric values of one rollout (all differentiable)."""

    overshoot: jax.Array  # () soft max over corners of the soft overshoot [m]
    tracking: jax.Array  # () RMS ‖p_m − x_r‖ [m]
    path: jax.Array  # () RMS ‖x_rd − x_r‖ [m]
    oscillation: jax.Array  # () mean over sides of the residual cross-track RMS [m]
    effort: jax.Array  # () RMS torque [N·m]
    peak_torque: jax.Array  # () soft max |τ| [N·m]
    diverged: jax.Array  # () 1.0 if the rollout diverged


def _segment_logsumexp(values: jax.Array, ids: jax.Array, count: int) -> jax.Array:
    """``log Σ exp(values)`` per id in ``[0, count)`` (−inf where none; ids = ``count`` dropped)."""
    peak = jax.lax.stop_gradient(segment_max(values, ids, count))
    shift = jnp.where(jnp.isfinite(peak), peak, 0.0)
    ids_safe = jnp.minimum(ids, max(count - 1, 0))
    summed = segment_sum(jnp.exp(values - shift[ids_safe]), ids, count)
    return jnp.where(summed > 0, jnp.log(jnp.where(summed > 0, summed, 1.0)) + shift, -jnp.inf)


def soft_corner_overshoots(
    rollout: Rollout,
    temperature: float = OVERSHOOT_TEMPERATURE,
    overshoot_window: float = OVERSHOOT_WINDOW,
) -> jax.Array:
    """Smooth corner overshoots (C,): softplus of a log-sum-exp over each window [m].

    A corner the horizon never reaches (empty window) counts as zero.
    """
    proj = path_projections(rollout.t, rollout.y[:, :2], rollout.trajectory, overshoot_window, x_rd=rollout.x_rd)
    count = corner_indices(rollout.trajectory).shape[0]
    if count == 0:
        return jnp.zeros((0,), rollout.y.dtype)
    corner_ids, along = proj.overshoot_rows()
    inside = corner_ids < count
    lse = _segment_logsumexp(jnp.where(inside, temperature * along, -jnp.inf), corner_ids, count)
    peak = jnp.where(jnp.isfinite(lse), lse / temperature, -1.0)
    return jax.nn.softplus(temperature * peak) / temperature


def loss_terms(rollout: Rollout, torque_scale: jax.Array | float = 1.0) -> LossTerms:
    """All smooth terms of one rollout.

    A path without corners has overshoot 0, and one whose segments are all shorter
    than the settling time has oscillation 0; :func:`performance_loss` then drops
    the term (its reference is 0 too).

    Args:
        rollout: a (possibly decimated) rollout.
        torque_scale: torque normalisation for the soft peak (the temperature is relative).
    """
    x_r, t = rollout.y[:, :2], rollout.t
    overshoots = soft_corner_overshoots(rollout)
    if overshoots.shape[0]:
        overshoot = jax.nn.logsumexp(OVERSHOOT_TEMPERATURE * overshoots) / OVERSHOOT_TEMPERATURE
    else:
        overshoot = jnp.zeros((), x_r.dtype)
    tracking = jnp.sqrt(jnp.mean(jnp.sum((rollout.y_m[:, :2] - x_r) ** 2, axis=-1)) + 1e-12)
    path = jnp.sqrt(jnp.mean(jnp.sum((rollout.x_rd - x_r) ** 2, axis=-1)) + 1e-12)
    proj = path_projections(t, x_r, rollout.trajectory)
    n_seg = rollout.trajectory.waypoints.shape[0] - 1
    inside = proj.segment < n_seg
    counts = segment_sum(inside.astype(x_r.dtype), proj.segment, n_seg)
    osc_sq = segment_sum(jnp.where(inside, proj.cross**2, 0.0), proj.segment, n_seg) / jnp.maximum(counts, 1)
    oscillation = jnp.sum(jnp.sqrt(osc_sq + 1e-12) * (counts > 0)) / jnp.maximum(
        jnp.sum(counts > 0), 1
    )
    effort = jnp.sqrt(jnp.mean(rollout.tau**2) + 1e-12)
    tau_rel = jnp.concatenate([rollout.tau, -rollout.tau], axis=-1).ravel() / torque_scale
    peak = torque_scale * jax.nn.logsumexp(TORQUE_TEMPERATURE * tau_rel) / TORQUE_TEMPERATURE
    return LossTerms(
        overshoot=overshoot,
        tracking=tracking,
        path=path,
        oscillation=oscillation,
        effort=effort,
        peak_torque=peak,
        diverged=rollout.diverged.astype(x_r.dtype),
    )


def performance_loss(terms: LossTerms, reference: LossTerms, weights: LossWeights) -> jax.Array:
    """Weighted performance of one member, each term normalised by the starting gains' value.

    A term whose reference is 0 (no corners on the path, no segment long enough for a
    residual window) is left out.
    """

    def ratio(name):
        ref = getattr(reference, name)
        return jnp.where(ref > 0, getattr(terms, name) / jnp.where(ref > 0, ref, 1.0), 0.0)

    return (
        weights.overshoot * ratio("overshoot")
        + weights.tracking * ratio("tracking")
        + weights.path * ratio("path")
        + weights.oscillation * ratio("oscillation")
        + weights.effort * ratio("effort")
    )


def constraint_penalty(terms: LossTerms, reference: LossTerms, weights: LossWeights) -> jax.Array:
    """Peak-torque hinge and divergence barrier of one member (applied to every member)."""
    excess = jax.nn.relu(terms.peak_torque / reference.peak_torque - weights.torque_limit)
    return weights.peak_torque * excess**2 + weights.divergence * terms.diverged
