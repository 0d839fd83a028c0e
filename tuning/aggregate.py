"""Robust aggregation of per-member losses over a stiffness batch."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

AGGREGATES = ("mean", "softmax", "cvar")


def aggregate(
    losses: jax.Array, method: str = "cvar", *, temperature: float = 10.0, alpha: float = 0.6
) -> jax.Array:
    """Combine member losses (B,) into one number.

    Args:
        losses: per-member losses.
        method: ``"mean"``; ``"softmax"``, a soft worst case
            ``log(mean(exp(T·L)))/T`` (between the mean and the max); or ``"cvar"``,
            the mean of the worst ``ceil((1 − alpha)·B)`` members (CVaR at level alpha).
        temperature: soft-max temperature.
        alpha: CVaR level in [0, 1): 0 is the mean, close to 1 the worst member.

    Raises:
        ValueError: for an unknown method or an alpha outside [0, 1).
    """
    if method not in AGGREGATES:
        raise ValueError(f"aggregate must be one of {AGGREGATES}, got {method!r}")
    if method == "mean":
        return jnp.mean(losses)
    if method == "softmax":
        n = losses.shape[0]
        return (jax.nn.logsumexp(temperature * losses) - jnp.log(n)) / temperature
    if not 0.0 <= alpha < 1.0:
        raise ValueError(f"cvar alpha must be in [0, 1), got {alpha}")
    n = losses.shape[0]
    worst = max(1, math.ceil(round((1.0 - alpha) * n, 9)))
    return jnp.sum(cvar_weights(losses, worst) * losses)


class Aggregation(NamedTuple):
    """How the members' losses combine into one: :func:`aggregate`'s method and its settings.

    Example:
        >>> float(Aggregation("mean")(jnp.array([1.0, 3.0])))
        2.0
    """

    method: str = "cvar"
    temperature: float = 10.0
    alpha: float = 0.6

    def __call__(self, losses: jax.Array) -> jax.Array:
        """The aggregate of ``losses`` (B,)."""
        return aggregate(losses, self.method, temperature=self.temperature, alpha=self.alpha)


#: Members whose losses differ by less than this (relative) count as tied in the CVaR.
CVAR_TIE_TOL = 1e-9


def cvar_weights(losses: jax.Array, worst: int) -> jax.Array:
    """Weights (summing to 1, no gradient) that make ``Σ w·L`` the mean of the ``worst`` largest losses.

    Members tied with the ``worst``-th largest loss (within :data:`CVAR_TIE_TOL`)
    share the remaining slots equally. At a tie the CVaR has no gradient, only
    subgradients; this picks the symmetric one (the average over every order of
    the tied members) instead of one that depends on round-off. It matters at
    the start of tuning, where every member's normalised loss is the same 2.5:
    a sort would pick members by their last bits, which differ with the device
    count, and the tuning run would then depend on the machine.
    """
    losses = jax.lax.stop_gradient(losses)
    kth = jnp.sort(losses)[losses.shape[0] - worst]
    band = CVAR_TIE_TOL * jnp.maximum(jnp.abs(kth), 1.0)
    above = losses > kth + band
    tied = jnp.abs(losses - kth) <= band
    slots = worst - jnp.sum(above)  # ≥ 1: the k-th member itself is tied
    share = slots / jnp.maximum(jnp.sum(tied), 1)
    return (jnp.where(above, 1.0, 0.0) + jnp.where(tied, share, 0.0)) / worst
