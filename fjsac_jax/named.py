"""The named plant parameters: what ``--fit`` (``fjsac-identify``) and ``--uncertain`` (``fjsac-tune``) can name.

Stiffness and payload are absolute values; motor inertias and link masses are factors on the
base arm's (the ``--plant`` file's, or SPEC §1's), so a range or an estimate reads the same for
every arm. This module is the one place that maps a name onto the plant.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .params import PlantParams


class NamedParameter(NamedTuple):
    """One name: what it is, its unit, the :class:`PlantParams` field and joints it sets, how."""

    what: str
    unit: str  # of the value as given and reported ("×" for a factor)
    field: str  # PlantParams field
    joints: tuple[int, ...]  # entries of the field it sets; () for a scalar field
    factor: bool  # a factor on the base arm's value (else the value itself)


#: Every name, in the order the help lists them.
PARAMETERS = {
    "k": NamedParameter("joint stiffness, both joints", "N·m/rad", "stiffness", (0, 1), False),
    "k1": NamedParameter("joint-1 stiffness", "N·m/rad", "stiffness", (0,), False),
    "k2": NamedParameter("joint-2 stiffness", "N·m/rad", "stiffness", (1,), False),
    "payload": NamedParameter("tip payload mass", "kg", "payload_mass", (), False),
    "motor_inertia": NamedParameter("both motor inertias, factor on the base arm's", "×", "motor_inertias", (0, 1),
                                    True),
    "motor_inertia1": NamedParameter("motor-1 inertia, factor", "×", "motor_inertias", (0,), True),
    "motor_inertia2": NamedParameter("motor-2 inertia, factor", "×", "motor_inertias", (1,), True),
    "link_mass1": NamedParameter("link-1 mass, factor", "×", "link_masses", (0,), True),
    "link_mass2": NamedParameter("link-2 mass, factor", "×", "link_masses", (1,), True),
}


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
    """Whether a name's value may be 0 (the payload, ≥ 0); every other one must be > 0."""
    return PARAMETERS[name].field == "payload_mass"


def physical_value(base: PlantParams, name: str) -> float:
    """The base arm's value of what ``name`` sets, in physical units (the geometric mean over its joints)."""
    p = PARAMETERS[name]
    value = np.asarray(getattr(base, p.field), float)
    if len(p.joints) == 2:
        return float(np.sqrt(value[0] * value[1]))
    return float(value[p.joints[0]]) if p.joints else float(value)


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
