"""Flexible-joint arm dynamics and kinematics (SPEC §1, §1b, §2; paper eqs. 2.1–2.5)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name
from jax.typing import ArrayLike

from .fastmath import sincos, tanh
from .params import PlantParams

#: ``checkpoint_name`` of the RK4 stage derivatives (see :func:`fjsac_jax.simulate.run_loop`).
RK4_STAGE = "rk4_stage"


def _inertia_coefficients(plant: PlantParams) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Constants ``(a, b, d)`` with M11 = a + 2b c2, M12 = d + b c2, M22 = d, h = −b s2."""
    l1, l2 = plant.link_lengths[..., 0], plant.link_lengths[..., 1]
    m1, m2 = plant.link_masses[..., 0], plant.link_masses[..., 1]
    mp = plant.payload_mass
    i1, i2 = m1 * l1**2 / 12.0, m2 * l2**2 / 12.0
    d = m2 * l2**2 / 4.0 + i2 + mp * l2**2
    a = m1 * l1**2 / 4.0 + i1 + m2 * l1**2 + mp * l1**2 + d
    b = m2 * l1 * l2 / 2.0 + mp * l1 * l2
    return a, b, d


def mass_matrix(plant: PlantParams, q: ArrayLike) -> jax.Array:
    """Link inertia matrix M(q), 2×2 (SPEC §1).

    Example:
        >>> mass_matrix(default_plant(), jnp.zeros(2)).shape  # doctest: +SKIP
        (2, 2)
    """
    q = jnp.asarray(q)
    a, b, d = _inertia_coefficients(plant)
    c2 = sincos(q[1])[1]
    m11, m12 = a + 2.0 * b * c2, d + b * c2
    return jnp.array([[m11, m12], [m12, d]])


def coriolis_matrix(plant: PlantParams, q: ArrayLike, qd: ArrayLike) -> jax.Array:
    """Centripetal–Coriolis matrix C(q, q̇), 2×2, with Ṁ − 2C skew-symmetric (SPEC §1)."""
    q, qd = jnp.asarray(q), jnp.asarray(qd)
    _, b, _ = _inertia_coefficients(plant)
    h = -b * sincos(q[1])[0]
    return jnp.array([[h * qd[1], h * (qd[0] + qd[1])], [-h * qd[0], jnp.zeros_like(h)]])


def kinematic_terms(plant: PlantParams, q: ArrayLike) -> tuple[jax.Array, ...]:
    """Scalars ``(x, y, J11, J12, J21, J22)`` of Ω(q) and J(q), from one sin/cos pass.

    The closed-loop step uses the scalars directly: stacking them into a matrix
    and multiplying costs extra kernels per step on the CPU.
    """
    q = jnp.asarray(q)
    l1, l2 = plant.link_lengths[0], plant.link_lengths[1]
    (s1, c1), (s12, c12) = sincos(q[0]), sincos(q[0] + q[1])
    return (l1 * c1 + l2 * c12, l1 * s1 + l2 * s12, -l1 * s1 - l2 * s12, -l2 * s12, l1 * c1 + l2 * c12, l2 * c12)


def forward_kinematics(plant: PlantParams, q: ArrayLike) -> jax.Array:
    """End-effector position x_r = Ω(q), shape (2,) (paper eq. 2.4)."""
    return jnp.stack(kinematic_terms(plant, q)[:2])


def jacobian(plant: PlantParams, q: ArrayLike) -> jax.Array:
    """Manipulator Jacobian J(q) with ẋ_r = J(q) q̇, 2×2 (paper eq. 2.3)."""
    _, _, j11, j12, j21, j22 = kinematic_terms(plant, q)
    return jnp.stack([jnp.stack([j11, j12]), jnp.stack([j21, j22])])


def inverse_kinematics(plant: PlantParams, x: ArrayLike, elbow: float = -1.0) -> jax.Array:
    """Joint angles that put the end effector at ``x``; ``elbow=-1`` picks q2 < 0."""
    x = jnp.asarray(x)
    l1, l2 = plant.link_lengths[0], plant.link_lengths[1]
    c2 = (x[0] ** 2 + x[1] ** 2 - l1**2 - l2**2) / (2.0 * l1 * l2)
    q2 = elbow * jnp.arccos(jnp.clip(c2, -1.0, 1.0))
    q1 = jnp.arctan2(x[1], x[0]) - jnp.arctan2(l2 * jnp.sin(q2), l1 + l2 * jnp.cos(q2))
    return jnp.array([q1, q2])


def plant_derivative(plant: PlantParams, state: jax.Array, tau: jax.Array, losses: bool = True) -> jax.Array:
    """Time derivative of the plant state ``[q, q̇, q_m, q̇_m]`` (8,) under torque τ (2,).

    Link side ``M q̈ + C q̇ + B_l q̇ + τ_s = 0``; motor side
    ``J_m q̈_m − τ_s + B_m q̇_m + F_c tanh(q̇_m / v_s) = τ`` with the transmission torque
    ``τ_s = k δ + k3 δ³ + D δ̇``, ``δ = q − q_m`` (SPEC §1b; with every loss zero SPEC §1's
    ``τ_s = k δ``). ``losses=False`` leaves the §1b terms out of the program: only for a plant
    known to be lossless (:func:`fjsac_jax.params.is_lossless`), where they add exact zeros.
    The 2×2 solve is written out.
    """
    q1, q2, qd1, qd2 = state[0], state[1], state[2], state[3]
    qm1, qm2, qmd1, qmd2 = state[4], state[5], state[6], state[7]
    a, b, d = _inertia_coefficients(plant)
    s2, c2 = sincos(q2)
    m11, m12 = a + 2.0 * b * c2, d + b * c2
    h = -b * s2
    spring1 = plant.stiffness[0] * (q1 - qm1)
    spring2 = plant.stiffness[1] * (q2 - qm2)
    # Right-hand side −C q̇ − τ_s, with C q̇ = [h (2 q̇1 q̇2 + q̇2²), −h q̇1²].
    r1 = -h * (2.0 * qd1 * qd2 + qd2 * qd2) - spring1
    r2 = h * qd1 * qd1 - spring2
    f1, f2 = tau[0] + spring1, tau[1] + spring2  # J_m q̈_m
    if losses:
        (e1, e2), (g1, g2) = _transmission_losses(plant, state)
        r1, r2 = r1 - e1, r2 - e2
        f1, f2 = f1 + g1, f2 + g2
    det = m11 * d - m12 * m12
    qdd1 = (d * r1 - m12 * r2) / det
    qdd2 = (m11 * r2 - m12 * r1) / det
    qmdd1 = f1 / plant.motor_inertias[0]
    qmdd2 = f2 / plant.motor_inertias[1]
    return jnp.stack([qd1, qd2, qdd1, qdd2, qmd1, qmd2, qmdd1, qmdd2])


def _transmission_losses(plant: PlantParams, state: jax.Array):
    """The §1b terms per joint: what the link side loses and the motor gains.

    The link ``k3 δ³ + D δ̇ + B_l q̇``, the motor ``k3 δ³ + D δ̇ − B_m q̇_m − F_c tanh(q̇_m / v_s)``.
    """
    link, motor = [], []
    for j in range(2):
        delta, rate, motor_rate = state[j] - state[4 + j], state[2 + j] - state[6 + j], state[6 + j]
        spring = plant.stiffness_cubic[j] * delta * delta * delta + plant.joint_damping[j] * rate
        friction = plant.motor_viscous[j] * motor_rate + plant.motor_coulomb[j] * tanh(
            motor_rate / plant.coulomb_velocity[j])
        link.append(spring + plant.link_viscous[j] * state[2 + j])
        motor.append(spring - friction)
    return link, motor


def rk4_step(f, x: jax.Array, dt: jax.Array) -> jax.Array:
    """One classical Runge–Kutta 4 step of ``ẋ = f(x)`` (inputs held constant)."""
    # Named so a checkpoint policy can keep just the four stage derivatives.
    k1 = checkpoint_name(f(x), RK4_STAGE)
    k2 = checkpoint_name(f(x + 0.5 * dt * k1), RK4_STAGE)
    k3 = checkpoint_name(f(x + 0.5 * dt * k2), RK4_STAGE)
    k4 = checkpoint_name(f(x + dt * k3), RK4_STAGE)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def total_energy(plant: PlantParams, state: jax.Array) -> jax.Array:
    """Kinetic plus spring energy ``½q̇ᵀMq̇ + ½q̇_mᵀJ_m q̇_m + Σ (½ k δ² + ¼ k3 δ⁴)``, δ = q − q_m.

    Conserved with τ = 0 and no damping or friction; the §1b losses only ever take from it.
    """
    q, qd, qm, qmd = state[0:2], state[2:4], state[4:6], state[6:8]
    kinetic = 0.5 * qd @ mass_matrix(plant, q) @ qd + 0.5 * jnp.sum(plant.motor_inertias * qmd**2)
    delta = q - qm
    return kinetic + jnp.sum(0.5 * plant.stiffness * delta**2 + 0.25 * plant.stiffness_cubic * delta**4)
