"""Logged runs of an arm: the CSV a user records, read and checked before anything uses it.

A log has a header row and a column ``t`` (seconds from 0, strictly
increasing, at any rate up to the simulator's step) plus any of the measured
columns of :data:`LOG_COLUMNS`: the end-effector position ``x, y`` [m], the link
angles ``q1, q2`` and motor angles ``qm1, qm2`` [rad], and the joint torques
``tau1, tau2`` [N·m]. A bad file is refused with a ``ValueError`` naming the
file and the row.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ._validate import csv_table

#: Measured columns a log may hold: name -> (what it is, unit, largest plausible magnitude).
LOG_COLUMNS = {
    "x": ("end-effector x", "m", 1e3),
    "y": ("end-effector y", "m", 1e3),
    "q1": ("link angle 1", "rad", 100.0),
    "q2": ("link angle 2", "rad", 100.0),
    "qm1": ("motor angle 1", "rad", 100.0),
    "qm2": ("motor angle 2", "rad", 100.0),
    "tau1": ("joint torque 1", "N·m", 1e6),
    "tau2": ("joint torque 2", "N·m", 1e6),
}


class RunLog(NamedTuple):
    """A measured run: sample times and the measured columns (NumPy, float64)."""

    t: np.ndarray  # (N,) sample times [s], from 0, strictly increasing
    columns: dict[str, np.ndarray]  # name -> (N,) values, in LOG_COLUMNS order
    source: str  # the file it came from
    start: float = 0.0  # where on the run (which starts at rest at 0) the first sample sits [s]


def load_log(path: str | Path, dt: float = 1e-3) -> RunLog:
    """Read and check a logged run.

    Args:
        path: the CSV file (a header row naming ``t`` and measured columns).
        dt: the simulator step; samples closer together than it are refused.

    Raises:
        ValueError: naming the file (and row) for an unreadable file, a missing ``t``, no
            measured column, an unknown column, a malformed or non-finite row, a time
            that is negative, not after the previous one or closer than ``dt`` to it, or
            an angle above 100 rad (degrees, or a unit slip).
    """
    path = Path(path)
    lines, header_row, header, names = csv_table(path, "log file", "a log needs a header with 't' and measured columns")
    if "t" not in names:
        raise ValueError(f"{path} row {header_row}: no column 't' (time in s) in the header {header}")
    unknown = [n for n in names if n != "t" and n not in LOG_COLUMNS]
    if unknown:
        raise ValueError(f"{path} row {header_row}: unknown column {unknown[0]!r}; allowed: t, "
                         f"{', '.join(LOG_COLUMNS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"{path} row {header_row}: a column is named twice in {header}")
    measured = [n for n in LOG_COLUMNS if n in names]
    if not measured:
        raise ValueError(f"{path} row {header_row}: no measured column; give any of {', '.join(LOG_COLUMNS)}")
    index = {n: names.index(n) for n in ["t", *measured]}
    values = []
    for n, row in lines[1:]:
        if len(row) != len(names):
            raise ValueError(f"{path} row {n}: expected {len(names)} values, got {len(row)}: {row}")
        try:
            numbers = {name: float(row[i]) for name, i in index.items()}
        except ValueError:
            raise ValueError(f"{path} row {n}: values must be numbers, got {row}") from None
        if not all(math.isfinite(v) for v in numbers.values()):
            raise ValueError(f"{path} row {n}: values must be finite (no NaN or inf), got {row}")
        t = numbers["t"]
        if not values and t != 0.0:
            raise ValueError(f"{path} row {n}: the first time must be 0 s, got {t:g}")
        if values and t <= values[-1][0]:
            raise ValueError(f"{path} row {n}: time {t:g} s is not after the previous row's {values[-1][0]:g}")
        if values and t - values[-1][0] < dt * (1 - 1e-9):
            raise ValueError(f"{path} row {n}: samples {t - values[-1][0]:g} s apart; the simulator's step is "
                             f"{dt:g} s, so a log can be at most 1/dt = {1 / dt:g} Hz")
        for name in measured:
            limit = LOG_COLUMNS[name][2]
            if abs(numbers[name]) > limit:
                what, unit, _ = LOG_COLUMNS[name]
                raise ValueError(f"{path} row {n}: {name} = {numbers[name]:g} {unit} is not a plausible {what} "
                                 f"(|value| <= {limit:g} {unit}; degrees instead of radians?)")
        values.append([t] + [numbers[name] for name in measured])
    if len(values) < 2:
        raise ValueError(f"{path} needs at least two samples, got {len(values)}")
    arr = np.asarray(values, np.float64)
    return RunLog(arr[:, 0], {name: arr[:, i + 1] for i, name in enumerate(measured)}, str(path))


def save_log(path: str | Path, t: np.ndarray, columns: dict[str, np.ndarray]) -> None:
    """Write a log CSV (``t`` then the given columns, in :data:`LOG_COLUMNS` order)."""
    names = [n for n in LOG_COLUMNS if n in columns]
    unknown = set(columns) - set(LOG_COLUMNS)
    if unknown:
        raise ValueError(f"unknown log columns {sorted(unknown)}; allowed: {', '.join(LOG_COLUMNS)}")
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["t", *names])
        for i in range(len(t)):
            writer.writerow([repr(float(t[i]))] + [repr(float(columns[n][i])) for n in names])
