"""Differentiable (smooth) versions of the SPEC §7 metrics, for the tuning losses.

The reported numbers are always the exact metrics of :mod:`fjsac_jax.metrics`;
these smooth surrogates exist only to give useful gradients.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from fjsac_jax.metrics import OVERSHOOT_WINDOW, path_projections
from fjsac_jax.simulate import Rollout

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


def _soft_max(x: jax.Array, mask: jax.Array, temperature: float, axis: int = 0) -> jax.Array:
    """Log-sum-exp over the masked entries (≥ the hard max, by at most ln(count)/T)."""
    scaled = jnp.where(mask, temperature * x, -jnp.inf)
    return jax.nn.logsumexp(scaled, axis=axis) / temperature


def soft_corner_overshoots(
    rollout: Rollout,
    temperature: float = OVERSHOOT_TEMPERATURE,
    overshoot_window: float = OVERSHOOT_WINDOW,
) -> jax.Array:
    """Smooth corner overshoots (C,): softplus of a log-sum-exp over each window [m]."""
    proj = path_projections(rollout.t, rollout.y[:, :2], rollout.trajectory, overshoot_window)
    win, along = proj.corner_window, proj.along
    # Guard corners the horizon never reaches (empty window): they count as zero.
    any_row = jnp.any(win, axis=0)
    peak = _soft_max(along, win | ~any_row, temperature)
    peak = jnp.where(any_row, peak, -1.0)
    return jax.nn.softplus(temperature * peak) / temperature


def loss_terms(rollout: Rollout, torque_scale: jax.Array | float = 1.0) -> LossTerms:
    """All smooth terms of one rollout.

    Args:
        rollout: a (possibly decimated) rollout.
        torque_scale: torque normalisation for the soft peak (the temperature is relative).
    """
    x_r, t = rollout.y[:, :2], rollout.t
    overshoots = soft_corner_overshoots(rollout)
    overshoot = jax.nn.logsumexp(OVERSHOOT_TEMPERATURE * overshoots) / OVERSHOOT_TEMPERATURE
    tracking = jnp.sqrt(jnp.mean(jnp.sum((rollout.y_m[:, :2] - x_r) ** 2, axis=-1)) + 1e-12)
    path = jnp.sqrt(jnp.mean(jnp.sum((rollout.x_rd - x_r) ** 2, axis=-1)) + 1e-12)
    proj = path_projections(t, x_r, rollout.trajectory)
    side, cross = proj.side_window, proj.cross
    counts = jnp.sum(side, axis=0)
    osc_sq = jnp.sum(jnp.where(side, cross**2, 0.0), axis=0) / jnp.maximum(counts, 1)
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
    """Weighted performance of one member, each term normalised by the starting gains' value."""
    ratio = lambda name: getattr(terms, name) / getattr(reference, name)  # noqa: E731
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
