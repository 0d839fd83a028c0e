"""Several uncertain plant parameters at once: ``--uncertain NAME=LO:HI ...``.

A box of ranges over the plant (joint stiffness per joint or both, tip payload,
motor inertia as a factor on the default) is sampled three ways: a seeded Latin
hypercube for the train members (every range cut into N equal strata, one point
in each, strata paired at random, and the points of the outermost strata moved
onto the box's faces, so the train members reach every end of every range), the
2^d corners of the box for the guard members (constraint-only, as in
:func:`tuning.objective.make_objective`) and the held-out check, and a fresh
seeded uniform sample for the held-out evaluation.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from fjsac_jax.named import LOSS_NAMES, PARAMETERS, check_names, may_be_zero, physical_value, with_values
from fjsac_jax.params import PlantParams

#: What ``--uncertain`` can vary (:data:`fjsac_jax.named.PARAMETERS`): name -> what it is, with its unit.
UNCERTAIN_PARAMETERS = {name: f"{p.what} [{p.unit}]" for name, p in PARAMETERS.items()}


def parse_uncertain(items: list[str]) -> dict[str, tuple[float, float]]:
    """``["k1=150:900", "payload=0:2"]`` → ``{"k1": (150, 900), "payload": (0, 2)}``.

    Raises:
        ValueError: for an unknown name, a malformed range, LO ≥ HI, a value out
            of its physical range (stiffness and inertia factors > 0, payload ≥ 0),
            a name given twice, or two names that set the same plant entry.
    """
    box: dict[str, tuple[float, float]] = {}
    allowed = ", ".join(UNCERTAIN_PARAMETERS)
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or name not in UNCERTAIN_PARAMETERS:
            raise ValueError(f"--uncertain takes NAME=LO:HI with NAME one of {allowed}; got {item!r}")
        lo_text, colon, hi_text = text.partition(":")
        try:
            lo, hi = float(lo_text), float(hi_text)
        except ValueError:
            lo = hi = math.nan
        if not colon or not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"--uncertain {name}: the range must be LO:HI with two finite numbers, got {text!r}")
        if not lo < hi:
            raise ValueError(f"--uncertain {name}: LO must be below HI, got {lo:g}:{hi:g}")
        if may_be_zero(name) and lo < 0:
            raise ValueError(f"--uncertain {name}: the value must be >= 0 {PARAMETERS[name].unit}, got {lo:g}")
        if not may_be_zero(name) and lo <= 0:
            raise ValueError(f"--uncertain {name}: values must be > 0, got {lo:g}")
        if name in box:
            raise ValueError(f"--uncertain {name} is given twice")
        box[name] = (lo, hi)
    check_names(box, "--uncertain")
    return box


def latin_hypercube(n: int, dims: int, seed: int, faces: bool = False) -> np.ndarray:
    """``n`` points in ``[0, 1]^dims``, one in each of the n strata of every axis (seeded).

    With ``faces`` (and n ≥ 2) the point of each axis's lowest stratum sits on 0 and
    that of its highest on 1: every face of the box holds a train point.
    """
    if n < 1 or dims < 1:
        raise ValueError(f"a Latin hypercube needs n >= 1 and dims >= 1, got {n}, {dims}")
    rng = np.random.default_rng(seed)
    strata = np.stack([rng.permutation(n) for _ in range(dims)], axis=1)
    points = (strata + rng.random((n, dims))) / n
    if faces and n >= 2:
        points = np.where(strata == 0, 0.0, np.where(strata == n - 1, 1.0, points))
    return points


def uniform_sample(n: int, dims: int, seed: int) -> np.ndarray:
    """``n`` independent uniform points in ``[0, 1)^dims`` (seeded)."""
    if n < 1:
        raise ValueError(f"the sample needs n >= 1, got {n}")
    return np.random.default_rng(seed).random((n, dims))


def box_corners(dims: int, tied: tuple[int, ...] = ()) -> np.ndarray:
    """The corners of the unit box, (2^dims, dims); the axes ``tied`` move together (one axis of the product).

    The §1b losses of an identified arm are tied so (:func:`samples`): each is known to a few
    standard errors, and six of them as free axes would make 64 times the corners.
    """
    free = [i for i in range(dims) if i not in tied]
    axes = len(free) + (1 if tied else 0)
    out = []
    for corner in itertools.product((0.0, 1.0), repeat=axes):
        point = np.zeros(dims)
        point[free] = corner[:len(free)]
        if tied:
            point[list(tied)] = corner[-1]
        out.append(point)
    return np.asarray(out)


def scale(box: dict[str, tuple[float, float]], unit: np.ndarray) -> np.ndarray:
    """Unit-box points mapped onto the ranges of ``box`` (columns in its order)."""
    lo = np.array([r[0] for r in box.values()])
    hi = np.array([r[1] for r in box.values()])
    return lo + np.asarray(unit) * (hi - lo)


def plants_at(base: PlantParams, box: dict[str, tuple[float, float]], points: np.ndarray) -> PlantParams:
    """A batch of plants: ``base`` with the box's parameters set to each row of ``points``."""
    return with_values(base, list(box), np.atleast_2d(np.asarray(points, dtype=np.float64)))


def samples(box: dict[str, tuple[float, float]], train: int, evaluate: int, seed: int) -> dict[str, Any]:
    """The train (Latin hypercube touching every face), guard (box corners) and held-out (fresh uniform) points.

    The corners move the §1b losses together (all at their low ends, then all at their high ends).

    The held-out sample uses its own stream (``seed + 1``), so it never repeats
    a train point; the box corners are held out too.
    """
    dims = len(box)
    tied = tuple(i for i, name in enumerate(box) if name in LOSS_NAMES)
    corners = scale(box, box_corners(dims, tied if len(tied) > 1 else ()))
    return {
        "names": list(box),
        "box": {name: list(r) for name, r in box.items()},
        "seed": seed,
        "train": scale(box, latin_hypercube(train, dims, seed, faces=True)).tolist(),
        "guard": corners.tolist(),
        "eval": np.concatenate([scale(box, uniform_sample(evaluate, dims, seed + 1)), corners]).tolist(),
        "eval_corners": int(corners.shape[0]),
    }


def box_from_identification(path, base: PlantParams, sigmas: float = 3.0) -> dict[str, tuple[float, float]]:
    """The ``--uncertain`` box of what a fit left uncertain: each estimate ± ``sigmas`` standard errors.

    Reads ``identification.json`` (from ``fjsac-identify``). Stiffness and payload are
    absolute; inertia and mass factors are re-expressed on ``base`` (the tuned arm, usually
    the fit's ``plant.json``) from their physical values. The box is clipped to physical
    values (stiffness and factors at least a tenth of the estimate, payload at least 0).

    Raises:
        ValueError: naming the file if it is not a readable identification result.
    """
    import json
    from pathlib import Path

    path = Path(path)
    try:
        data = json.loads(path.read_text())
        estimates = data["estimates"]
        if not isinstance(estimates, dict) or not estimates:
            raise TypeError("no estimates")
        box = {}
        for name, e in estimates.items():
            if name not in UNCERTAIN_PARAMETERS:
                raise KeyError(name)
            value, se = float(e["value"]), float(e["std_error"])
            if e.get("physical_value") is not None:  # a factor: on the tuned arm's value
                reference = physical_value(base, name)
                value, se = float(e["physical_value"]) / reference, float(e["physical_std_error"]) / reference
            if not (math.isfinite(value) and math.isfinite(se) and se >= 0):
                raise ValueError(f"{name}: estimate {value!r} ± {se!r}")
            lo = max(value - sigmas * se, 0.0 if may_be_zero(name) else 0.1 * value)
            hi = max(value + sigmas * se, lo + 1e-9 * max(abs(value), 1.0))
            box[name] = (lo, hi)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"--uncertain-from: {path} is not a readable fjsac-identify result "
                         f"({type(exc).__name__}: {exc})") from None
    check_names(box, f"--uncertain-from: {path} fits")
    return box

