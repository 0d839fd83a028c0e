"""Step-size check against the known fast modes (SPEC §6 "Numerical safety")."""

from __future__ import annotations

import math

import numpy as np

from .gains import Gains
from .params import PlantParams

#: Largest allowed ``dt · |λ|`` (RK4 is stable up to about 2.7 on the real axis).
MAX_DT_LAMBDA = 2.0


def min_link_inertia(plant: PlantParams) -> np.ndarray:
    """Smallest eigenvalue of M(q) over all configurations (batch-aware).

    M depends on q2 only; its smallest eigenvalue is minimised on a fine grid.
    """
    l1, l2 = plant.link_lengths[..., 0:1], plant.link_lengths[..., 1:2]
    m1, m2 = plant.link_masses[..., 0:1], plant.link_masses[..., 1:2]
    mp = np.asarray(plant.payload_mass)[..., None]
    c2 = np.cos(np.linspace(0.0, np.pi, 721))
    i2 = m2 * l2**2 / 12.0
    m22 = m2 * l2**2 / 4.0 + i2 + mp * l2**2
    cross = (m2 * l1 * l2 / 2.0 + mp * l1 * l2) * c2
    m12 = m22 + cross
    m11 = m1 * l1**2 / 3.0 + m2 * l1**2 + mp * l1**2 + m22 + 2.0 * cross
    lam_min = 0.5 * (m11 + m22 - np.sqrt((m11 - m22) ** 2 + 4.0 * m12**2))
    return lam_min.min(axis=-1)


def fast_mode_rate(plant: PlantParams, gains: Gains) -> np.ndarray:
    """``max((K_v + B_m + D) / J_m + (D + B_l) / M_min, √(k (1/J_m + 1/M_min)))`` in 1/s, per batch member.

    Without the §1b losses (SPEC §1) the damping rate is SPEC §6's ``K_v / J_m``; the joint
    damping acts on both sides of the spring, the bearing's on the link (a bound, not an
    eigenvalue). The Coulomb term's own rate is :func:`coulomb_rate`'s.
    """
    jm = np.asarray(plant.motor_inertias)
    joint_damping = np.asarray(plant.joint_damping)
    link = (joint_damping + np.asarray(plant.link_viscous)) / min_link_inertia(plant)[..., None]
    damping = (np.asarray(gains.k_v) + np.asarray(plant.motor_viscous) + joint_damping) / jm
    if np.any(link):
        damping = damping + link
    omega = np.sqrt(np.asarray(plant.stiffness) * (1.0 / jm + 1.0 / min_link_inertia(plant)[..., None]))
    return np.maximum(damping, omega).max(axis=-1)


def coulomb_rate(plant: PlantParams) -> np.ndarray:
    """The Coulomb term's slope at rest ``F_c / (v_s J_m)`` in 1/s (SPEC §1b), per joint (and batch member)."""
    return np.asarray(plant.motor_coulomb) / (np.asarray(plant.coulomb_velocity) * np.asarray(plant.motor_inertias))


def check_step_size(plant: PlantParams, gains: Gains, dt: float) -> None:
    """Refuse a ``dt`` too large for the fast modes instead of producing NaN.

    Raises:
        ValueError: if ``dt · max(K_v / J_m, ω) > 2`` for any batch member, or the Coulomb
            friction's ``F_c dt / (v_s J_m) > 2`` (naming the smallest ``coulomb_velocity`` the step allows).
    """
    coulomb = coulomb_rate(plant)
    if dt * np.max(coulomb) > MAX_DT_LAMBDA:
        worst = np.unravel_index(int(np.argmax(coulomb)), np.shape(coulomb))
        fc, v_s = (float(np.asarray(getattr(plant, f))[worst]) for f in ("motor_coulomb", "coulomb_velocity"))
        smallest = fc * dt / (MAX_DT_LAMBDA * float(np.asarray(plant.motor_inertias)[worst]))
        raise ValueError(
            f"coulomb_velocity {v_s:g} rad/s (joint {worst[-1] + 1}, motor_coulomb {fc:g} N·m) is too small for the "
            f"step dt={dt}: the Coulomb friction's slope F_c dt / (v_s J_m) = {dt * float(np.max(coulomb)):.3g} "
            f"exceeds {MAX_DT_LAMBDA}; use coulomb_velocity >= {smallest:.3g} rad/s (or a smaller motor_coulomb)"
        )
    rate = np.max(fast_mode_rate(plant, gains))
    if dt * rate > MAX_DT_LAMBDA:
        raise ValueError(
            f"dt={dt} is too large for the fastest mode ({rate:.1f} 1/s from k_v / motor_inertias "
            f"or the joint oscillation of stiffness): need dt * rate <= {MAX_DT_LAMBDA}, "
            f"i.e. dt <= {MAX_DT_LAMBDA / rate:.3g} s"
        )


def sampling_limit(delay: int) -> float:
    """The largest stable ``K_v h / J_m`` of the sampled motor-damping loop with ``delay`` periods.

    ``v_{c+1} = v_c − a v_{c−D}`` is stable for ``0 < a < 2 sin(π / (2 (2D + 1)))``: 2 without delay, 1 with
    one period.
    """
    return 2.0 * math.sin(math.pi / (2.0 * (2 * delay + 1)))
