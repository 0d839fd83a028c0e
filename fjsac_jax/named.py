"""The named plant parameters: what ``--fit`` (``fjsac-identify``) and ``--uncertain`` (``fjsac-tune``) can name.

Stiffness, payload and the transmission's losses (SPEC §1b) are absolute values; motor inertias
and link masses are factors on the base arm's (the ``--plant`` file's, or SPEC §1's), so a range
or an estimate reads the same for every arm. Each name carries its own rules: where it lives in
the plant, its unit, whether it may be zero (then it is fitted on a linear scale, bounded below
by 0; a positive one on a log scale), which side of the arm's equations it enters (the link
side, which the logged motor angles drive, or the motor side, which needs the logged torques),
and a typical magnitude (what "not determined by the log" is judged against for a value that
may be 0). This module is the one place that maps a name onto the plant.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .params import LOSS_FIELDS, TRANSMISSION_FIELDS, PlantParams


class NamedParameter(NamedTuple):
    """One name: what it is, its unit, the :class:`PlantParams` field and joints it sets, and its rules."""

    what: str
    unit: str  # of the value as given and reported ("×" for a factor)
    field: str  # PlantParams field
    joints: tuple[int, ...]  # entries of the field it sets; () for a scalar field
    factor: bool  # a factor on the base arm's value (else the value itself)
    zero_ok: bool = False  # may be 0 (fitted on a linear scale, >= 0); else > 0 (a log scale)
    side: str = "link"  # "link": in the link-side equations; "motor": only in the motor side's
    typical: float = 1.0  # a magnitude to judge a zero-allowed value's standard error against


def _stiffness(what: str, joints: tuple[int, ...]) -> NamedParameter:
    return NamedParameter(what, "N·m/rad", "stiffness", joints, False)


def _factor(what: str, field: str, joints: tuple[int, ...], side: str) -> NamedParameter:
    return NamedParameter(what, "×", field, joints, True, side=side)


#: The §1b losses: name stem -> (field, side, typical magnitude).
_LOSSES = {"stiffness_cubic": ("stiffness_cubic", "link", 1e4), "joint_damping": ("joint_damping", "link", 1.0),
           "link_viscous": ("link_viscous", "link", 1.0), "motor_viscous": ("motor_viscous", "motor", 1.0),
           "motor_coulomb": ("motor_coulomb", "motor", 1.0)}


def _loss_names() -> dict[str, NamedParameter]:
    out = {}
    for stem, (field, side, typical) in _LOSSES.items():
        unit, what = TRANSMISSION_FIELDS[field][1], TRANSMISSION_FIELDS[field][2].split(",")[0]
        for suffix, joints, which in (("", (0, 1), "both joints"), ("1", (0,), "joint 1"), ("2", (1,), "joint 2")):
            out[stem + suffix] = NamedParameter(f"{what}, {which}", unit, field, joints, False, True, side, typical)
    return out


#: Every name, in the order the help lists them.
PARAMETERS = {
    "k": _stiffness("joint stiffness, both joints", (0, 1)),
    "k1": _stiffness("joint-1 stiffness", (0,)),
    "k2": _stiffness("joint-2 stiffness", (1,)),
    "payload": NamedParameter("tip payload mass", "kg", "payload_mass", (), False, True),
    "motor_inertia": _factor("both motor inertias, factor on the base arm's", "motor_inertias", (0, 1), "motor"),
    "motor_inertia1": _factor("motor-1 inertia, factor", "motor_inertias", (0,), "motor"),
    "motor_inertia2": _factor("motor-2 inertia, factor", "motor_inertias", (1,), "motor"),
    "link_mass1": _factor("link-1 mass, factor", "link_masses", (0,), "link"),
    "link_mass2": _factor("link-2 mass, factor", "link_masses", (1,), "link"),
    **_loss_names(),
}
#: The names of the §1b losses (each also per joint, ``joint_damping1``, ...; the bare name ties both joints).
LOSS_NAMES = tuple(n for n, p in PARAMETERS.items() if p.field in LOSS_FIELDS)


def check_names(names, flag: str) -> list[str]:
    """``names`` checked for ``flag``: known, none twice, no two that set the same plant entry.

    Raises:
        ValueError: naming the flag and the offending names.
    """
    names = list(names)
    for name in names:
        if name not in PARAMETERS:
            raise ValueError(f"{flag}: unknown parameter {name!r}; allowed: {', '.join(PARAMETERS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"{flag} names a parameter twice: {names}")
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            pa, pb = PARAMETERS[a], PARAMETERS[b]
            if pa.field == pb.field and (set(pa.joints) & set(pb.joints) or not pa.joints):
                raise ValueError(f"{flag} {a} and {b} both set the same plant entry; give one of them")
    return names


def may_be_zero(name: str) -> bool:
    """Whether a name's value may be 0 (the payload and the §1b losses, ≥ 0); every other one must be > 0."""
    return PARAMETERS[name].zero_ok


def motor_side(names) -> bool:
    """Whether any of ``names`` enters only the motor side's equations (a fit of it needs the logged torques)."""
    return any(PARAMETERS[n].side == "motor" for n in names)


def sets_losses(names) -> bool:
    """Whether any of ``names`` sets a §1b loss (the program must then keep the §1b terms)."""
    return any(PARAMETERS[n].field in LOSS_FIELDS for n in names)


def physical_value(base: PlantParams, name: str) -> float:
    """The base arm's value of what ``name`` sets, in physical units (the mean over its joints).

    The geometric mean for a positive parameter (√(k1 k2) for ``k``), the arithmetic one for one that may be 0.
    """
    p = PARAMETERS[name]
    value = np.asarray(getattr(base, p.field), float)
    if len(p.joints) == 2:
        return float(0.5 * (value[0] + value[1])) if p.zero_ok else float(np.sqrt(value[0] * value[1]))
    return float(value[p.joints[0]]) if p.joints else float(value)


def to_internal(names, values) -> np.ndarray:
    """Result units to a fit's coordinates: log for a positive parameter, one that may be 0 over its typical value."""
    return np.asarray([v / PARAMETERS[n].typical if PARAMETERS[n].zero_ok else math.log(v)
                       for n, v in zip(names, values, strict=True)])


def from_internal(names, u):
    """Inverse of :func:`to_internal` (traced values allowed)."""
    return jnp.stack([u[i] * PARAMETERS[n].typical if PARAMETERS[n].zero_ok else jnp.exp(u[i])
                      for i, n in enumerate(names)])


def internal_lower(names) -> np.ndarray:
    """The fit coordinates' lower bounds: 0 for a zero-allowed parameter, none (−inf) for a log one."""
    return np.asarray([0.0 if PARAMETERS[n].zero_ok else -np.inf for n in names])


def internal_slope(names, values) -> np.ndarray:
    """``d value / d u`` of each parameter at ``values`` (the chain rule from fit coordinates to result units)."""
    return np.asarray([PARAMETERS[n].typical if PARAMETERS[n].zero_ok else v
                       for n, v in zip(names, values, strict=True)])


def undetermined(names, values, std_errors, limit: float) -> list[str]:
    """The names whose standard error exceeds ``limit`` times their value (their typical magnitude if they may be 0)."""
    out = []
    for n, v, s in zip(names, values, std_errors, strict=True):
        scale = PARAMETERS[n].typical if PARAMETERS[n].zero_ok else abs(v)
        if not np.isfinite(s) or s > limit * scale:
            out.append(n)
    return out


def physical_bounds(names, start) -> tuple[np.ndarray, np.ndarray]:
    """Physical bounds for a first estimate: [0, inf) where 0 is allowed, else a twentieth to twenty times ``start``."""
    start = np.asarray(start, float)
    zero = np.array([PARAMETERS[n].zero_ok for n in names])
    return np.where(zero, 0.0, 0.05 * start), np.where(zero, np.inf, 20.0 * start)


def base_values(base: PlantParams, names) -> np.ndarray:
    """The base arm's value of each name, as the name gives it (1 for a factor; √(k1 k2) for ``k``)."""
    return np.asarray([1.0 if PARAMETERS[n].factor else physical_value(base, n) for n in names], float)


def _set(array, joint: int | None, value):
    """``array`` with entry ``joint`` of its last axis (the whole array for None) set to ``value``."""
    if isinstance(array, np.ndarray):
        array = array.copy()
        if joint is None:
            array[...] = value
        else:
            array[..., joint] = value
        return array
    return jnp.broadcast_to(value, array.shape) if joint is None else array.at[..., joint].set(value)


def with_values(base: PlantParams, names, values) -> PlantParams:
    """``base`` with each named parameter set to its value.

    ``values`` is (len(names),) for one arm (traced values allowed: the fit differentiates through
    it) or (B, len(names)) NumPy for a batch, which comes out with a leading batch axis.
    """
    values = values if not isinstance(values, list | tuple) else np.asarray(values, float)
    batch = np.ndim(values) == 2
    fields = {}
    for field, value in base._asdict().items():
        value = np.asarray(value, np.float64) if batch or isinstance(values, np.ndarray) else jnp.asarray(value)
        if batch:
            value = np.tile(value, (np.shape(values)[0],) + (1,) * np.ndim(value))
        fields[field] = value
    for column, name in enumerate(names):
        p = PARAMETERS[name]
        v = values[..., column]
        for joint in p.joints or (None,):
            value = v * getattr(base, p.field)[joint] if p.factor else v
            fields[p.field] = _set(fields[p.field], joint, value)
    return PlantParams(**fields)
