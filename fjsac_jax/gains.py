"""Adaptation gains of DSAC / DMSAC (SPEC §5) and their JSON form."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from ._validate import as_vector, is_traced, require_nonnegative
from .files import write_json_atomic

#: Controller variants: DSAC (paper eq. 4.4) and DMSAC (eq. 5.1, no feedforward).
CONTROLLERS = ("DSAC", "DMSAC")
#: Gain fields that only DSAC uses.
FEEDFORWARD_FIELDS = ("gamma_px", "gamma_ix", "gamma_pu", "gamma_iu", "sigma_x", "sigma_u")


class Gains(NamedTuple):
    """Adaptation gains; each 4-vector is a diagonal ordered like ``e = (x, y, ẋ, ẏ)``."""

    gamma_pe: jax.Array  # (4,) Γ_Pe, proportional feedback adaptation
    gamma_ie: jax.Array  # (4,) Γ_Ie, integral feedback adaptation
    gamma_px: jax.Array  # (4,) Γ_Px, proportional state feedforward
    gamma_ix: jax.Array  # (4,) Γ_Ix, integral state feedforward
    gamma_pu: jax.Array  # (4,) Γ_Pu, proportional command feedforward
    gamma_iu: jax.Array  # (4,) Γ_Iu, integral command feedforward
    sigma_e: jax.Array  # (4,) σ_e, leakage of K_Ie
    sigma_x: jax.Array  # (4,) σ_x, leakage of K_Ix
    sigma_u: jax.Array  # (4,) σ_u, leakage of K_Iu
    k_v: jax.Array  # (2,) K_v, joint damping correction [N·m·s/rad]


def check_controller(controller: str) -> str:
    """Return ``controller`` if it is a known variant, else raise ``ValueError``."""
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    return controller


def paper_gains(controller: str = "DSAC") -> Gains:
    """The paper's hand-tuned gains (eq. 4.4 for DSAC, eq. 5.1 for DMSAC; SPEC §5).

    DMSAC has no feedforward terms; its feedforward fields are zeros (unused).

    Example:
        >>> paper_gains("DMSAC").k_v.tolist()
        [35.0, 35.0]
    """
    check_controller(controller)
    v = lambda *xs: np.array(xs, dtype=np.float64)  # noqa: E731
    if controller == "DSAC":
        return Gains(
            gamma_pe=v(80, 80, 50, 50),
            gamma_ie=v(120, 120, 150, 150),
            gamma_px=v(0.1, 0.1, 2, 2),
            gamma_ix=v(0.2, 0.2, 2, 2),
            gamma_pu=v(0.1, 0.1, 2, 2),
            gamma_iu=v(0.2, 0.2, 2, 2),
            sigma_e=v(0.75, 0.75, 0.15, 0.15),
            sigma_x=v(0.9, 0.9, 0.4, 0.4),
            sigma_u=v(0.9, 0.9, 0.4, 0.4),
            k_v=v(120, 120),
        )
    zeros = np.zeros(4)
    return Gains(
        gamma_pe=v(150, 150, 25, 25),
        gamma_ie=v(150, 150, 25, 25),
        gamma_px=zeros,
        gamma_ix=zeros,
        gamma_pu=zeros,
        gamma_iu=zeros,
        sigma_e=v(0.008, 0.008, 0.023, 0.023),
        sigma_x=zeros,
        sigma_u=zeros,
        k_v=v(35, 35),
    )


def validate_gains(gains: Gains, *, batch: bool = False) -> Gains:
    """Check every gain is finite, non-negative and of the right shape.

    Args:
        gains: the gains to check; ``k_v`` may be a scalar (both joints).
        batch: allow leading batch axes.

    Returns:
        The gains as float64 NumPy arrays; traced fields (under jit / vmap / grad)
        as JAX arrays with only their shapes checked.

    Raises:
        ValueError: naming the offending field and what is allowed.
    """
    if not isinstance(gains, Gains):
        raise ValueError(f"gains must be a Gains, got {type(gains).__name__}")
    out = {}
    for name in Gains._fields:
        arr = as_vector(name, getattr(gains, name), 2 if name == "k_v" else 4, batch=batch)
        require_nonnegative(name, arr)
        out[name] = arr
    return Gains(**out)


def gains_to_dict(gains: Gains, controller: str) -> dict[str, Any]:
    """The JSON-ready dict of ``gains`` (the ``save_gains`` format)."""
    check_controller(controller)
    if is_traced(gains):
        raise ValueError("gains_to_dict needs concrete gains: call it outside jax.jit / vmap / grad")
    gains = validate_gains(gains)
    out: dict[str, Any] = {"controller": controller}
    for name in Gains._fields:
        if controller == "DMSAC" and name in FEEDFORWARD_FIELDS:
            continue
        out[name] = [float(x) for x in np.asarray(getattr(gains, name))]
    return out


def gains_from_dict(data: dict[str, Any]) -> tuple[Gains, str]:
    """Inverse of :func:`gains_to_dict`; DMSAC dicts may omit feedforward keys.

    Raises:
        ValueError: on a missing key, an unknown key or an invalid value.
    """
    if not isinstance(data, dict):
        raise ValueError(f"gains data must be a JSON object, got {type(data).__name__}")
    controller = check_controller(data.get("controller", ""))
    unknown = set(data) - set(Gains._fields) - {"controller"}
    if unknown:
        raise ValueError(f"unknown gain keys {sorted(unknown)}; allowed: {Gains._fields}")
    fields = {}
    for name in Gains._fields:
        if name in data:
            fields[name] = data[name]
        elif controller == "DMSAC" and name in FEEDFORWARD_FIELDS:
            fields[name] = np.zeros(4)
        else:
            raise ValueError(f"gains file for {controller} is missing key {name!r}")
    return validate_gains(Gains(**fields)), controller


def save_gains(path: str | os.PathLike[str], gains: Gains, controller: str) -> None:
    """Write ``gains`` as JSON, atomically (a temporary file renamed into place).

    Example:
        >>> save_gains("gains.json", paper_gains("DSAC"), "DSAC")  # doctest: +SKIP
    """
    write_json_atomic(path, gains_to_dict(gains, controller))


def load_gains(path: str | os.PathLike[str]) -> tuple[Gains, str]:
    """Read a gains JSON file written by :func:`save_gains`.

    Returns:
        ``(gains, controller)``.

    Raises:
        ValueError: if the file is not valid JSON or not a valid gains set.
    """
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from exc
    return gains_from_dict(data)
