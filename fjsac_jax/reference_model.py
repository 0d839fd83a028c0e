"""Second-order reference model per Cartesian axis (SPEC §4; paper eq. 3.1)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._validate import as_scalar, require_positive
from .config import SimConfig


class ReferenceModel(NamedTuple):
    """Reference-model numbers as traced arrays (so they can be fitted or swept)."""

    omega_n: jax.Array  # () natural frequency [rad/s]
    zeta: jax.Array  # () damping ratio
    beta: jax.Array  # () velocity feed-in (0: position only, 1: no lag)


def reference_from_config(config: SimConfig) -> ReferenceModel:
    """The :class:`ReferenceModel` that ``config`` describes."""
    return ReferenceModel(np.float64(config.omega_n), np.float64(config.zeta), np.float64(config.beta))


def reference_derivative(
    ref: ReferenceModel, x_m: jax.Array, u_m: jax.Array
) -> jax.Array:
    """``ẋ_m`` for ``x_m = [p_m; v_m]`` (4,) and command ``u_m = [x_rd; ẋ_rd]`` (4,).

    ``ṗ_m = v_m``, ``v̇_m = ω_n² (x_rd − p_m) + 2ζω_n (β ẋ_rd − v_m)``.
    """
    p_m, v_m = x_m[:2], x_m[2:]
    x_rd, xd_rd = u_m[:2], u_m[2:]
    w2, two_zw = ref.omega_n**2, 2.0 * ref.zeta * ref.omega_n
    return jnp.concatenate([v_m, w2 * (x_rd - p_m) + two_zw * (ref.beta * xd_rd - v_m)])


def validate_reference(ref: ReferenceModel) -> ReferenceModel:
    """Check ω_n > 0, ζ > 0 and a finite β when concrete (shapes only, when traced).

    Raises:
        ValueError: naming the offending field.
    """
    if not isinstance(ref, ReferenceModel):
        raise ValueError(f"reference must be a ReferenceModel, got {type(ref).__name__}")
    fields = {name: as_scalar(name, getattr(ref, name)) for name in ReferenceModel._fields}
    require_positive("omega_n", fields["omega_n"])
    require_positive("zeta", fields["zeta"])
    return ReferenceModel(**fields)
