"""Boundary checks shared by the public entry points (plain Python, before jit).

Every check that needs concrete values runs when the values are concrete and
steps aside under ``jax.jit`` / ``jax.vmap`` / ``jax.grad`` (a traced value
keeps only its shape checks, which are static).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def is_traced(*trees: Any) -> bool:
    """True when any leaf is a JAX tracer (inside jit / vmap / grad): skip value checks then."""
    return any(
        isinstance(leaf, jax.core.Tracer) for tree in trees for leaf in jax.tree_util.tree_leaves(tree)
    )


def as_array(name: str, value: Any):
    """``value`` as a float array: NumPy float64 when concrete, a JAX array when traced."""
    if is_traced(value):
        arr = jnp.asarray(value)
        if not jnp.issubdtype(arr.dtype, jnp.inexact):
            arr = arr.astype(jnp.zeros(()).dtype)
        return arr
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric, got {value!r}") from exc


def as_vector(name: str, value: Any, size: int, *, batch: bool = False):
    """Return ``value`` as a float array of trailing size ``size`` (scalars broadcast).

    Concrete values come back as float64 NumPy arrays and must be finite;
    traced values come back as JAX arrays with only their shape checked.

    Raises:
        ValueError: if the value is not numeric, has the wrong shape or is not finite.
    """
    arr = as_array(name, value)
    xp = np if isinstance(arr, np.ndarray) else jnp
    if arr.ndim == 0:
        arr = xp.broadcast_to(arr, (size,))
    if arr.shape[-1:] != (size,) or (arr.ndim != 1 and not batch):
        allowed = f"a scalar or shape ({size},)" + (" with leading batch axes" if batch else "")
        raise ValueError(f"{name} must be {allowed}, got shape {tuple(arr.shape)}")
    if xp is np:
        arr = np.array(arr)  # a writable copy, never a view of the caller's array
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def as_scalar(name: str, value: Any, *, batch: bool = False):
    """Return ``value`` as a float scalar (or a (B,) vector with ``batch``); finite when concrete.

    Raises:
        ValueError: if the value is not numeric, has the wrong shape or is not finite.
    """
    arr = as_array(name, value)
    if arr.ndim > (1 if batch else 0):
        raise ValueError(f"{name} must be a scalar{' or a (B,) vector' if batch else ''}, got shape {arr.shape}")
    if isinstance(arr, np.ndarray) and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def require_positive(name: str, arr) -> None:
    """Raise ``ValueError`` unless every entry of ``arr`` is > 0 (skipped when traced)."""
    if not is_traced(arr) and not np.all(np.asarray(arr) > 0):
        raise ValueError(f"{name} must be > 0 everywhere, got {np.asarray(arr).tolist()}")


def require_nonnegative(name: str, arr) -> None:
    """Raise ``ValueError`` unless every entry of ``arr`` is >= 0 (skipped when traced)."""
    if not is_traced(arr) and not np.all(np.asarray(arr) >= 0):
        raise ValueError(f"{name} must be >= 0 everywhere, got {np.asarray(arr).tolist()}")


def csv_lines(path, what: str) -> list[tuple[int, list[str]]]:
    """The non-blank rows of a CSV file with their 1-based row numbers.

    Raises:
        ValueError: naming ``what`` (e.g. "log file") and the path when it cannot be read as text.
    """
    import csv

    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read {what} {path}: {exc}") from None
    return [(n, r) for n, r in enumerate(rows, start=1) if any(cell.strip() for cell in r)]


def csv_table(path, what: str, needs: str) -> tuple[list[tuple[int, list[str]]], int, list[str], list[str]]:
    """A CSV file's rows, its header row number, its header and the header's names (stripped, lower case).

    Raises:
        ValueError: when the file cannot be read, or is empty (``needs`` says what it should hold).
    """
    lines = csv_lines(path, what)
    if not lines:
        raise ValueError(f"{path} is empty; {needs}")
    header_row, header = lines[0]
    return lines, header_row, header, [cell.strip().lower() for cell in header]
