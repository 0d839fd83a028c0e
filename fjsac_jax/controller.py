"""DSAC / DMSAC adaptive control law (SPEC §5; paper eqs. 4.4–4.14, 5.1)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .dynamics import rk4_step
from .gains import Gains
from .reference_model import ReferenceModel, reference_derivative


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


class ControllerState(NamedTuple):
    """What the controller carries from one instant to the next: its reference model and its adaptation."""

    x_m: jax.Array  # (4,) the reference model's state [p_m; v_m]
    k_i: jax.Array  # (rows, 4) the integral gains K_I
    g_prev: jax.Array  # (rows, 4) the last instant's products g = e ⊙ z


class Measurement(NamedTuple):
    """What the controller is given at an instant (exact on the ideal loop; noisy and delayed on the sampled one)."""

    y: jax.Array  # (4,) end-effector position and velocity [x, y, ẋ, ẏ]
    jac: tuple[jax.Array, ...]  # (J11, J12, J21, J22) of the link angles
    qd: jax.Array  # (2,) link rates (the K_v term)
    qd_m: jax.Array  # (2,) motor rates (the K_v term)


class Controller(NamedTuple):
    """DSAC / DMSAC as a value (a pytree): its law and its reference model; the state is :class:`ControllerState`.

    :meth:`step` is the control instant (the torque, the adaptation's Tustin step), :meth:`advance`
    the reference model between instants (one RK4 step under the command it is given). Every loop
    the simulator runs, and the exported code, is this controller: the loop decides what it
    measures, how often it steps and which command the reference model gets.
    """

    law: ControlLaw
    reference: ReferenceModel

    def init(self, start: jax.Array) -> ControllerState:
        """At rest on the path's first point ``start`` (2,): x_m = [start; 0], K_I = 0, g = 0."""
        rows = self.law.gamma_p.shape[0]
        zeros = jnp.zeros((rows, 4), start.dtype)
        return ControllerState(jnp.concatenate([start, jnp.zeros(2, start.dtype)]), zeros, zeros)

    def step(self, state: ControllerState, seen: Measurement, u_m: jax.Array
             ) -> tuple[jax.Array, ControllerState, jax.Array]:
        """One control instant (SPEC §5–6): ``(τ, state after it, K)`` from the measurement and the command ``u_m``.

        The reference model is not moved (:meth:`advance` does that); ``K = Γ_P ⊙ g + K_I`` (rows, 4)
        are the adaptive gains in force.
        """
        law = self.law
        rows = law.gamma_p.shape[0]
        x_m = state.x_m
        e = x_m - seen.y
        z = jnp.stack([e, x_m, u_m][:rows])
        g = e * z
        k_int = tustin_integral(state.k_i, state.g_prev, g, law.gamma_i, law.sigma, law.period)
        k = law.gamma_p * g + k_int
        tau = joint_torque(seen.jac, cartesian_force(k, z), law.k_v, seen.qd, seen.qd_m)
        return tau, ControllerState(x_m, k_int, g), k

    def gains_in_force(self, state: ControllerState) -> jax.Array:
        """``K = Γ_P ⊙ g + K_I`` (rows, 4) of the last instant (held until the next)."""
        return self.law.gamma_p * state.g_prev + state.k_i

    def rate(self, x_m: jax.Array, u_m: jax.Array) -> jax.Array:
        """The reference model's ``ẋ_m`` under the command ``u_m`` (the loop integrates it with the plant)."""
        return reference_derivative(self.reference, x_m, u_m)

    def advance(self, state: ControllerState, u_m: jax.Array, dt: jax.Array) -> ControllerState:
        """The reference model over ``dt``: one RK4 step under the command ``u_m``."""
        return state._replace(x_m=rk4_step(lambda x: reference_derivative(self.reference, x, u_m), state.x_m, dt))


def make_controller(gains: Gains, controller: str, period: jax.Array, reference: ReferenceModel) -> Controller:
    """The :class:`Controller` ``controller`` ("DSAC" or "DMSAC") with ``gains`` at control period ``period``."""
    return Controller(control_law(gains, controller, period), reference)
