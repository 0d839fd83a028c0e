"""Boundary checks shared by the public entry points (plain Python, before jit)."""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


def is_traced(*trees: Any) -> bool:
    """True when any leaf is a JAX tracer (inside jit / vmap / grad): skip checks then."""
    return any(
        isinstance(leaf, jax.core.Tracer) for tree in trees for leaf in jax.tree_util.tree_leaves(tree)
    )


def as_vector(name: str, value: Any, size: int, *, batch: bool = False) -> np.ndarray:
    """Return ``value`` as a float64 array of trailing size ``size`` (scalars broadcast).

    Raises:
        ValueError: if the value is not numeric, has the wrong shape or is not finite.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric, got {value!r}") from exc
    if arr.ndim == 0:
        arr = np.full((size,), float(arr))
    if arr.shape[-1:] != (size,) or (arr.ndim != 1 and not batch):
        allowed = f"a scalar or shape ({size},)" + (" with leading batch axes" if batch else "")
        raise ValueError(f"{name} must be {allowed}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def require_positive(name: str, arr: np.ndarray) -> None:
    """Raise ``ValueError`` unless every entry of ``arr`` is > 0."""
    if not np.all(arr > 0):
        raise ValueError(f"{name} must be > 0 everywhere, got {np.asarray(arr).tolist()}")


def require_nonnegative(name: str, arr: np.ndarray) -> None:
    """Raise ``ValueError`` unless every entry of ``arr`` is >= 0."""
    if not np.all(arr >= 0):
        raise ValueError(f"{name} must be >= 0 everywhere, got {np.asarray(arr).tolist()}")
