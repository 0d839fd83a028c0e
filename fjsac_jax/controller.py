"""DSAC / DMSAC adaptive control law (SPEC §5; paper eqs. 4.4–4.14, 5.1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .gains import Gains


def adaptation_rows(controller: str) -> int:
    """Number of adaptive gain rows: 3 for DSAC (K_e, K_x, K_u), 1 for DMSAC (K_e)."""
    return 3 if controller == "DSAC" else 1


def stacked_gains(gains: Gains, rows: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Γ_P, Γ_I and σ stacked as (rows, 4), row order (e, x_m, u_m)."""
    gamma_p = jnp.stack([gains.gamma_pe, gains.gamma_px, gains.gamma_pu][:rows])
    gamma_i = jnp.stack([gains.gamma_ie, gains.gamma_ix, gains.gamma_iu][:rows])
    sigma = jnp.stack([gains.sigma_e, gains.sigma_x, gains.sigma_u][:rows])
    return gamma_p, gamma_i, sigma


def tustin_integral(
    k_prev: jax.Array,
    g_prev: jax.Array,
    g: jax.Array,
    gamma_i: jax.Array,
    sigma: jax.Array,
    dt: jax.Array,
) -> jax.Array:
    """Tustin update of ``K̇_I = Γ_I ⊙ g − σ ⊙ K_I`` (paper eq. 4.9; SPEC §6 step 2).

    ``K_I,n = ((1 − σ dt/2) K_I,n−1 + (dt/2) Γ_I (g_n−1 + g_n)) / (1 + σ dt/2)``.
    """
    half = 0.5 * dt * sigma
    return ((1.0 - half) * k_prev + 0.5 * dt * gamma_i * (g_prev + g)) / (1.0 + half)


def cartesian_force(k: jax.Array, z: jax.Array) -> jax.Array:
    """``F = Σ_rows Wᵀ (K ⊙ z)`` for gains and signals stacked (rows, 4); returns (2,).

    The sums are written out: in the step a reduction would be a kernel of its own.
    """
    f4 = k[0] * z[0]
    for r in range(1, k.shape[0]):
        f4 = f4 + k[r] * z[r]
    return f4[:2] + f4[2:]


def joint_torque(
    jac: tuple[jax.Array, ...], force: jax.Array, k_v: jax.Array, qd: jax.Array, qd_m: jax.Array
) -> jax.Array:
    """``τ = J(q)ᵀ F + K_v ⊙ (q̇ − q̇_m)`` (paper eq. 4.4), J given as ``(J11, J12, J21, J22)``."""
    j11, j12, j21, j22 = jac
    return jnp.stack([j11 * force[0] + j21 * force[1], j12 * force[0] + j22 * force[1]]) + k_v * (qd - qd_m)
