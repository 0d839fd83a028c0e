"""DSAC / DMSAC adaptive control law (SPEC §5; paper eqs. 4.4–4.14, 5.1)."""

from __future__ import annotations

from typing import NamedTuple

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


class ControlLaw(NamedTuple):
    """The controller's numbers as one step uses them: gains stacked (rows, 4), K_v (2,), the control period."""

    gamma_p: jax.Array  # (rows, 4) proportional adaptation gains, rows (e, x_m, u_m)
    gamma_i: jax.Array  # (rows, 4) integral adaptation gains
    sigma: jax.Array  # (rows, 4) leakage
    k_v: jax.Array  # (2,) motor-velocity feedback
    period: jax.Array  # () the Tustin step: the control period (dt on the ideal loop)


def control_law(gains: Gains, controller: str, period: jax.Array) -> ControlLaw:
    """The :class:`ControlLaw` of ``gains`` for ``controller`` at control period ``period``."""
    gamma_p, gamma_i, sigma = stacked_gains(gains, adaptation_rows(controller))
    return ControlLaw(gamma_p, gamma_i, sigma, gains.k_v, period)


def control_step(
    law: ControlLaw,
    adapt: jax.Array,
    y: jax.Array,
    jac: tuple[jax.Array, ...],
    qd: jax.Array,
    qd_m: jax.Array,
    x_m: jax.Array,
    u_m: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One control instant of DSAC / DMSAC: the torque from what the controller sees (SPEC §5–6).

    This is the controller of every loop the simulator runs (and of the exported code): the
    ideal loop calls it every step with the exact output, the sampled loop at each control
    instant with the (noisy, delayed) measurement.

    Args:
        law: the gains stacked, K_v and the Tustin step.
        adapt: (2, rows, 4): ``K_I`` and the product ``g = e ⊙ z`` of the previous instant.
        y: (4,) the measured end-effector position and velocity ``[x, y, ẋ, ẏ]``.
        jac: ``(J11, J12, J21, J22)`` of the measured link angles.
        qd: (2,) link rates (the K_v term).
        qd_m: (2,) motor rates (the K_v term).
        x_m: (4,) the reference-model state now.
        u_m: (4,) the command ``[x_rd; ẋ_rd]`` now.

    Returns:
        ``(τ, adapt_new, K)``: the commanded joint torque (2,), ``[K_I, g]`` of this instant, and
        the adaptive gains ``K = Γ_P ⊙ g + K_I`` (rows, 4) in force.
    """
    rows = law.gamma_p.shape[0]
    e = x_m - y
    z = jnp.stack([e, x_m, u_m][:rows])
    g = e * z
    k_int = tustin_integral(adapt[0], adapt[1], g, law.gamma_i, law.sigma, law.period)
    k = law.gamma_p * g + k_int
    tau = joint_torque(jac, cartesian_force(k, z), law.k_v, qd, qd_m)
    return tau, jnp.stack([k_int, g]), k
