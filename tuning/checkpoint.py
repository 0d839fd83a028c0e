"""Checkpoints of a tuning run: arrays, optimiser state and JSON metadata in one ``.npz``.

Writes are atomic (a temporary file renamed into place). Reads refuse a
truncated, foreign or mismatched file with a ``ValueError`` that names it and
says what to do, instead of a traceback from inside NumPy.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

CHECKPOINT_NAME = "checkpoint.npz"
#: Version of the checkpoint layout (bumped when it changes).
FORMAT = 2


def save_checkpoint(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any],
                    history: list[dict[str, Any]], opt_state) -> None:
    """Atomically write the loop's arrays, metadata, history and flattened optimiser state."""
    leaves = jax.tree_util.tree_leaves(opt_state)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez(
        tmp,
        meta=np.array(json.dumps({**meta, "format": FORMAT})),
        history=np.array(json.dumps(history)),
        **{f"a_{name}": np.asarray(value) for name, value in arrays.items()},
        **{f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)},
    )
    os.replace(tmp, path)


def _advice(path: Path) -> str:
    return (f"delete it (or the whole output folder) to start again, or start a new run from the last good "
            f"gains with --init-gains {path.parent / 'gains.json'}")


def _read(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any], list[dict[str, Any]]]:
    """Arrays, metadata and history of a checkpoint; ``ValueError`` naming the file if unreadable."""
    if not path.exists():
        raise ValueError(f"--resume: no checkpoint at {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            content = {name: np.asarray(data[name]) for name in data.files}
        meta = json.loads(str(content.pop("meta")))
        history = json.loads(str(content.pop("history")))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise ValueError(f"checkpoint {path} is unreadable or corrupted ({type(exc).__name__}: {exc}); "
                         f"{_advice(path)}") from None
    if not isinstance(meta, dict) or not isinstance(history, list):
        raise ValueError(f"checkpoint {path} is corrupted (bad metadata); {_advice(path)}")
    if meta.get("format") != FORMAT:
        raise ValueError(f"checkpoint {path} has layout {meta.get('format')!r}, this version reads {FORMAT}; "
                         f"{_advice(path)}")
    return content, meta, history


def inspect_checkpoint(path: Path) -> dict[str, Any]:
    """The metadata of a checkpoint, after checking that it can be read (before a resume writes anything).

    Raises:
        ValueError: naming ``path`` if it is missing, truncated or not a checkpoint of this version.
    """
    return _read(path)[1]


def load_checkpoint(path: Path, opt_template, expect: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, Any],
                                                                             list[dict[str, Any]], Any]:
    """Inverse of :func:`save_checkpoint`.

    Args:
        path: the checkpoint file.
        opt_template: an optimiser state of the expected structure and shapes.
        expect: metadata entries that must match (e.g. the method and chain count).

    Returns:
        ``(arrays, meta, history, opt_state)``.

    Raises:
        ValueError: naming ``path`` when it is missing, unreadable, corrupted or from
            another run, with what the user can do.
    """
    content, meta, history = _read(path)
    advice = _advice(path)
    for key, value in expect.items():
        if meta.get(key) != value:
            raise ValueError(f"checkpoint {path} was written with {key}={meta.get(key)!r}, this run has "
                             f"{key}={value!r}; {advice}")
    leaves, treedef = jax.tree_util.tree_flatten(opt_template)
    restored = []
    for i, template in enumerate(leaves):
        value = content.get(f"opt_{i}")
        if value is None or value.shape != np.shape(template):
            raise ValueError(f"checkpoint {path} does not match this run's optimiser state (entry {i}); {advice}")
        restored.append(value.astype(np.asarray(template).dtype))
    arrays = {name[2:]: value for name, value in content.items() if name.startswith("a_")}
    return arrays, meta, history, jax.tree_util.tree_unflatten(treedef, restored)
