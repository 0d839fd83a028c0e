"""Log-space parametrisation of any subset of the gains, with bounds and frozen entries."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from fjsac_jax.gains import FEEDFORWARD_FIELDS, Gains, validate_gains
from fjsac_jax.stability import MAX_DT_LAMBDA

#: Fields that can be tuned, in flattening order.
FIELDS = Gains._fields
_SIZES = {name: 2 if name == "k_v" else 4 for name in FIELDS}


def entry_names() -> list[str]:
    """Names of the 38 flattened entries, e.g. ``gamma_pe[0]``."""
    return [f"{name}[{i}]" for name in FIELDS for i in range(_SIZES[name])]


def flatten_gains(gains: Gains) -> jax.Array:
    """All gain entries as one (38,) vector."""
    return jnp.concatenate([jnp.ravel(jnp.broadcast_to(g, (_SIZES[n],))) for n, g in zip(FIELDS, gains, strict=True)])


def unflatten_gains(flat: jax.Array) -> Gains:
    """Inverse of :func:`flatten_gains`."""
    out, i = [], 0
    for name in FIELDS:
        out.append(flat[i : i + _SIZES[name]])
        i += _SIZES[name]
    return Gains(*out)


@dataclasses.dataclass(frozen=True)
class GainParametrization:
    """θ = log(gain) for the free entries; frozen entries keep their base value.

    Attributes:
        base: (38,) starting gains, flattened (NumPy, float64).
        free: (38,) bool, which entries are tuned.
        lower, upper: (38,) bounds in gain units, applied by projection after each step.
    """

    base: np.ndarray
    free: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    def __hash__(self) -> int:
        return hash((self.base.tobytes(), self.free.tobytes(), self.lower.tobytes(), self.upper.tobytes()))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, GainParametrization) and hash(self) == hash(other)

    @property
    def names(self) -> list[str]:
        """Names of the free entries, in θ order."""
        return [n for n, f in zip(entry_names(), self.free, strict=True) if f]

    def init(self) -> jax.Array:
        """θ of the base gains (free entries only)."""
        return jnp.asarray(np.log(self.base[self.free]))

    def to_gains(self, theta: jax.Array) -> Gains:
        """Gains for θ (differentiable)."""
        flat = jnp.asarray(self.base).at[np.flatnonzero(self.free)].set(jnp.exp(theta))
        return unflatten_gains(flat)

    def project(self, theta: jax.Array) -> jax.Array:
        """Clip θ into the log-bounds."""
        return jnp.clip(theta, np.log(self.lower[self.free]), np.log(self.upper[self.free]))


def make_parametrization(
    base: Gains,
    controller: str,
    *,
    tune: Iterable[str] | None = None,
    freeze: Iterable[str] = (),
    span: float = 20.0,
    bounds: dict[str, tuple[float, float]] | None = None,
    motor_inertias: np.ndarray | None = None,
    dt: float = 1e-3,
) -> GainParametrization:
    """Build the tunable set.

    Args:
        base: starting gains (the paper's or a file's).
        controller: ``"DSAC"`` or ``"DMSAC"`` (DMSAC never tunes the feedforward gains).
        tune: field names or entries (``"gamma_pe"``, ``"sigma_x[2]"``) to tune; all by default.
        freeze: fields or entries to keep fixed.
        span: default bounds ``[base / span, base · span]``.
        bounds: explicit ``{field_or_entry: (lower, upper)}`` overrides.
        motor_inertias: (2,) for the K_v stability cap ``K_v ≤ 0.9 · 2 J_m / dt``.
        dt: the simulation step for that cap.

    Raises:
        ValueError: for unknown names, a zero base value on a tuned entry, or bad bounds.
    """
    base_flat = np.asarray(flatten_gains(validate_gains(base)), dtype=np.float64)
    names = entry_names()
    index = {n: i for i, n in enumerate(names)}

    def select(items: Iterable[str]) -> np.ndarray:
        mask = np.zeros(len(names), bool)
        for item in items:
            if item in FIELDS:
                mask |= np.array([n.startswith(item + "[") for n in names])
            elif item in index:
                mask[index[item]] = True
            else:
                raise ValueError(f"unknown gain entry {item!r}; use a field of {FIELDS} or e.g. 'gamma_pe[0]'")
        return mask

    free = select(tune) if tune is not None else np.ones(len(names), bool)
    free &= ~select(freeze)
    if controller == "DMSAC":
        free &= ~select(FEEDFORWARD_FIELDS)
    if np.any(base_flat[free] <= 0):
        bad = [n for n, f, b in zip(names, free, base_flat, strict=True) if f and b <= 0]
        raise ValueError(f"cannot tune entries whose starting value is 0 in log space: {bad}; freeze them")
    if span <= 1:
        raise ValueError(f"span must be > 1, got {span}")
    lower, upper = base_flat / span, base_flat * span
    jm = np.asarray(motor_inertias if motor_inertias is not None else [0.1, 0.1], dtype=np.float64)
    kv_cap = 0.9 * MAX_DT_LAMBDA * jm / dt
    kv = select(["k_v"])
    upper[kv] = np.minimum(upper[kv], kv_cap)
    for item, (lo, hi) in (bounds or {}).items():
        mask = select([item])
        if not 0 < lo < hi:
            raise ValueError(f"bounds for {item} must satisfy 0 < lower < upper, got {(lo, hi)}")
        lower[mask], upper[mask] = lo, hi
    if np.any(base_flat[free] < lower[free]) or np.any(base_flat[free] > upper[free]):
        raise ValueError("starting gains lie outside the bounds")
    return GainParametrization(base_flat, free, lower, upper)
