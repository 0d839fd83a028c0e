"""Robust aggregation of per-member losses over a stiffness batch."""

from __future__ import annotations

import math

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
    return jnp.mean(jnp.sort(losses)[n - worst :])
