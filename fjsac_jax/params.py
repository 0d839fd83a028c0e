"""Plant parameters of the two-link flexible-joint arm (SPEC §1) and its transmission's losses (SPEC §1b)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from ._validate import as_array, as_scalar, as_vector, is_traced, require_nonnegative, require_positive

#: SPEC §1 defaults: uniform 6.3 m rods of 1 kg, 0.1 kg·m² motors, 500 N·m/rad joints.
PLANT_DEFAULTS = {
    "link_lengths": (6.3, 6.3),
    "link_masses": (1.0, 1.0),
    "motor_inertias": (0.1, 0.1),
    "stiffness": (500.0, 500.0),
}

#: SPEC §1b, the transmission as harmonic drives build it: field -> (default per joint, unit, what it is).
#: All losses zero is SPEC §1 exactly; ``coulomb_velocity`` only matters with ``motor_coulomb``.
TRANSMISSION_FIELDS = {
    "stiffness_cubic": (0.0, "N·m/rad³", "hardening of the spring, k3 in τ_s = k δ + k3 δ³ + D δ̇"),
    "joint_damping": (0.0, "N·m·s/rad", "damping in the transmission, D"),
    "link_viscous": (0.0, "N·m·s/rad", "viscous friction at the link bearing, B_l"),
    "motor_viscous": (0.0, "N·m·s/rad", "viscous friction at the motor, B_m"),
    "motor_coulomb": (0.0, "N·m", "Coulomb friction at the motor, F_c"),
    "coulomb_velocity": (0.01, "rad/s", "velocity over which the Coulomb term turns, v_s in F_c tanh(q̇_m / v_s)"),
}
#: The §1b fields that add a term to the equations of motion (all zero: the lossless arm of SPEC §1).
LOSS_FIELDS = ("stiffness_cubic", "joint_damping", "link_viscous", "motor_viscous", "motor_coulomb")


def _per_joint(value: float) -> np.ndarray:
    return np.full(2, value)


class PlantParams(NamedTuple):
    """Physical parameters of the arm; every field is a traced array.

    Links are uniform slender rods (centre of mass at ``l/2``, inertia ``m l²/12``);
    an optional point payload sits at the tip of link 2. All quantities are
    referred to the link side (gear ratio 1). The last six fields are the
    transmission's of SPEC §1b (a stiffening spring, damping, friction); all
    losses zero is SPEC §1's arm.
    """

    link_lengths: jax.Array  # (2,) l1, l2 [m]
    link_masses: jax.Array  # (2,) m1, m2 [kg]
    motor_inertias: jax.Array  # (2,) J_m1, J_m2 [kg·m²]
    stiffness: jax.Array  # (2,) k1, k2 [N·m/rad]
    payload_mass: jax.Array = np.float64(0.0)  # () point mass at the tip [kg]
    stiffness_cubic: jax.Array = _per_joint(0.0)  # (2,) k3 [N·m/rad³] (SPEC §1b)
    joint_damping: jax.Array = _per_joint(0.0)  # (2,) D [N·m·s/rad]
    link_viscous: jax.Array = _per_joint(0.0)  # (2,) B_l [N·m·s/rad]
    motor_viscous: jax.Array = _per_joint(0.0)  # (2,) B_m [N·m·s/rad]
    motor_coulomb: jax.Array = _per_joint(0.0)  # (2,) F_c [N·m]
    coulomb_velocity: jax.Array = _per_joint(0.01)  # (2,) v_s [rad/s]


def default_plant(stiffness: ArrayLike = 500.0, payload_mass: ArrayLike = 0.0) -> PlantParams:
    """The SPEC §1 default arm with the given joint stiffness.

    Works under ``jax.jit``, ``jax.vmap`` and ``jax.grad``: traced arguments skip
    the value checks (their shapes are still checked).

    Args:
        stiffness: joint stiffness in N·m/rad, a scalar (both joints) or a 2-vector.
        payload_mass: point mass at the end effector in kg (0 in the paper).

    Returns:
        A validated :class:`PlantParams` (float64 NumPy arrays, JAX arrays where traced).

    Example:
        >>> plant = default_plant(200.0)
        >>> plant.stiffness.tolist()
        [200.0, 200.0]
    """
    plant = PlantParams(
        link_lengths=np.array(PLANT_DEFAULTS["link_lengths"]),
        link_masses=np.array(PLANT_DEFAULTS["link_masses"]),
        motor_inertias=np.array(PLANT_DEFAULTS["motor_inertias"]),
        stiffness=as_vector("stiffness", stiffness, 2),
        payload_mass=as_scalar("payload_mass", payload_mass),
    )
    return validate_plant(plant)


def validate_plant(plant: PlantParams, *, batch: bool = False) -> PlantParams:
    """Check shapes, signs and finiteness; return the plant as float arrays.

    Concrete fields are checked and returned as float64 NumPy arrays; traced
    fields (under jit / vmap / grad) keep only their shape checks.

    Args:
        plant: the parameters to check. Scalars broadcast to both joints.
        batch: allow leading batch axes on every field.

    Returns:
        The same parameters as float arrays.

    Raises:
        ValueError: naming the offending field and what is allowed.
    """
    if not isinstance(plant, PlantParams):
        raise ValueError(f"plant must be a PlantParams, got {type(plant).__name__}")
    fields = {}
    for name in ("link_lengths", "link_masses", "motor_inertias", "stiffness"):
        arr = as_vector(name, getattr(plant, name), 2, batch=batch)
        require_positive(name, arr)
        fields[name] = arr
    payload = as_scalar("payload_mass", plant.payload_mass, batch=batch)
    require_nonnegative("payload_mass", payload)
    for name in LOSS_FIELDS:
        arr = as_vector(name, getattr(plant, name), 2, batch=batch)
        require_nonnegative(name, arr)
        fields[name] = arr
    fields["coulomb_velocity"] = as_vector("coulomb_velocity", plant.coulomb_velocity, 2, batch=batch)
    require_positive("coulomb_velocity", fields["coulomb_velocity"])
    return PlantParams(payload_mass=payload, **fields)


def is_lossless(plant: PlantParams) -> bool:
    """Whether ``plant`` is concretely SPEC §1's arm: every §1b loss zero (False when any is traced).

    The closed loop then leaves the §1b terms out of its program (they would add exact zeros).
    """
    if is_traced(*(getattr(plant, name) for name in LOSS_FIELDS)):
        return False
    return all(not np.any(np.asarray(getattr(plant, name))) for name in LOSS_FIELDS)


def stack_plants(plants: list[PlantParams]) -> PlantParams:
    """Stack single plants into one batched :class:`PlantParams` (leading axis)."""
    plants = [validate_plant(p) for p in plants]
    xp = jnp if is_traced(plants) else np
    return PlantParams(*(xp.stack(leaves) for leaves in zip(*plants, strict=True)))


def plant_batch(base: PlantParams | None = None, **fields: ArrayLike) -> PlantParams:
    """A batch of plants that differ from ``base`` in the given fields.

    Each keyword is a sequence of B values, one per batch member: scalars for
    ``payload_mass``, scalars (both joints) or 2-vectors for the others. All
    given sequences must have the same length B. Traced values (under jit /
    vmap / grad) are accepted; only their shapes are checked then.

    Example:
        >>> batch = plant_batch(stiffness=[200.0, 350.0, 500.0])
        >>> batch.stiffness.shape
        (3, 2)
    """
    base = validate_plant(base if base is not None else default_plant())
    if not fields:
        raise ValueError("plant_batch needs at least one field to vary")
    unknown = set(fields) - set(PlantParams._fields)
    if unknown:
        raise ValueError(f"unknown plant fields {sorted(unknown)}; allowed: {PlantParams._fields}")
    values = {name: _as_batch(name, v) for name, v in fields.items()}
    sizes = {name: int(np.shape(v)[0]) for name, v in values.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"all varied fields need the same number of values, got {sizes}")
    (size,) = set(sizes.values())
    out = {}
    for name in PlantParams._fields:
        base_value = getattr(base, name)
        if name not in values:
            xp = jnp if is_traced(base_value) else np
            out[name] = xp.broadcast_to(base_value, (size, *np.shape(base_value)))
            continue
        arr = values[name]
        xp = jnp if is_traced(arr) else np
        if np.ndim(base_value) == 0:  # a scalar field (the payload)
            if arr.ndim != 1:
                raise ValueError(f"{name} values must be scalars, got shape {tuple(arr.shape)}")
            out[name] = arr
        elif arr.ndim == 1:
            out[name] = xp.broadcast_to(arr[:, None], (size, 2))
        elif arr.ndim == 2 and arr.shape[1] in (1, 2):
            out[name] = xp.broadcast_to(arr, (size, 2))
        else:
            raise ValueError(f"{name} values must be scalars or 2-vectors, got shape {tuple(arr.shape)}")
    return validate_plant(PlantParams(**out), batch=True)


def _as_batch(name: str, value: ArrayLike):
    """A sequence of per-member values as a float array with a leading batch axis."""
    arr = as_array(name, value)
    return arr[None] if arr.ndim == 0 else arr


#: Fields of a plant file: name -> (entries: 2 for per-joint pairs, 1 for scalars; scalar allowed for pairs).
PLANT_FILE_FIELDS = {"link_lengths": 2, "link_masses": 2, "motor_inertias": 2, "stiffness": 2, "payload_mass": 1,
                     **{name: 2 for name in TRANSMISSION_FIELDS}}
#: Plant-file fields that may be 0 (the rest must be > 0).
ZERO_ALLOWED = ("payload_mass", *LOSS_FIELDS)


def plant_to_dict(plant: PlantParams) -> dict[str, Any]:
    """The JSON-ready dict of one concrete plant (the :func:`save_plant` format).

    The §1b transmission fields are written only for an arm that has losses (a lossless arm's
    file is SPEC §1's five fields).
    """
    if is_traced(plant):
        raise ValueError("plant_to_dict needs a concrete plant: call it outside jax.jit / vmap / grad")
    plant = validate_plant(plant)
    written = [n for n in PLANT_FILE_FIELDS if n not in TRANSMISSION_FIELDS or not is_lossless(plant)]
    out: dict[str, Any] = {name: [float(v) for v in np.asarray(getattr(plant, name))] for name in written
                           if name != "payload_mass"}
    out["payload_mass"] = float(np.asarray(plant.payload_mass))
    return out


def plant_from_dict(data: Any, source: str = "plant data") -> PlantParams:
    """A plant from a dict with any of the :class:`PlantParams` fields; missing ones keep SPEC §1's (and §1b's zeros).

    ``stiffness`` (and any per-joint field) may be one number for both joints.

    Raises:
        ValueError: naming ``source`` and the field for an unknown field, a wrong length, a
            non-numeric, non-finite or non-positive value (a negative payload or loss).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{source}: a plant file holds a JSON object of plant fields, got {type(data).__name__}")
    unknown = sorted(set(data) - set(PLANT_FILE_FIELDS))
    if unknown:
        raise ValueError(f"{source}: unknown field {unknown[0]!r}; allowed: {', '.join(PLANT_FILE_FIELDS)}")
    fields: dict[str, Any] = {name: np.array(value, dtype=np.float64) for name, value in PLANT_DEFAULTS.items()}
    fields["payload_mass"] = np.float64(0.0)
    fields.update({name: _per_joint(value[0]) for name, value in TRANSMISSION_FIELDS.items()})
    for name, value in data.items():
        entries = PLANT_FILE_FIELDS[name]
        values = value if isinstance(value, list) else [value]
        if entries == 1 and isinstance(value, list) or len(values) not in ((1, entries) if entries == 2 else (1,)):
            what = "a number" if entries == 1 else "a number or a list of 2"
            raise ValueError(f"{source}: field {name!r} must be {what}, got {value!r}")
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
            raise ValueError(f"{source}: field {name!r} must be numeric, got {value!r}")
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"{source}: field {name!r} must be finite, got {value!r}")
        if name in ZERO_ALLOWED and min(values) < 0:
            raise ValueError(f"{source}: field {name!r} must be >= 0, got {value!r}")
        if name not in ZERO_ALLOWED and min(values) <= 0:
            raise ValueError(f"{source}: field {name!r} must be > 0, got {value!r}")
        fields[name] = np.float64(values[0]) if entries == 1 else np.broadcast_to(
            np.asarray(values, np.float64), (2,)).copy()
    return validate_plant(PlantParams(**fields))


def save_plant(path: str | os.PathLike[str], plant: PlantParams) -> None:
    """Write ``plant`` as a plant file (JSON), atomically.

    Example:
        >>> save_plant("arm.json", default_plant(stiffness=[420.0, 380.0]))  # doctest: +SKIP
    """
    from .files import write_json_atomic

    write_json_atomic(path, plant_to_dict(plant))


def load_plant(path: str | os.PathLike[str]) -> PlantParams:
    """A plant file: a JSON object with any of the :class:`PlantParams` fields (the rest SPEC §1's).

    Raises:
        ValueError: naming the file (and the field) if it cannot be read, is not JSON or holds a
            bad field.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read plant file {path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"plant file {path} is not valid JSON: {exc}") from None
    return plant_from_dict(data, f"plant file {path}")


