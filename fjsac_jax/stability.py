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
    """``max(K_v / J_m, √(k (1/J_m + 1/M_min)))`` in 1/s, per batch member."""
    jm = np.asarray(plant.motor_inertias)
    damping = np.asarray(gains.k_v) / jm
    omega = np.sqrt(np.asarray(plant.stiffness) * (1.0 / jm + 1.0 / min_link_inertia(plant)[..., None]))
    return np.maximum(damping, omega).max(axis=-1)


def check_step_size(plant: PlantParams, gains: Gains, dt: float) -> None:
    """Refuse a ``dt`` too large for the fast modes instead of producing NaN.

    Raises:
        ValueError: if ``dt · max(K_v / J_m, ω) > 2`` for any batch member.
    """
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
