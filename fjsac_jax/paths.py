"""User paths: the ``--path`` option (square, circle, a random polyline or a CSV file) and the reach check.

A CSV path has a header naming the columns ``t, x, y`` (any order) and one
waypoint per row: the desired point moves along straight segments between
them at constant speed and then rests on the last one (SPEC §3, §7a). Every
waypoint, and every point of every segment, must lie inside the arm's reach
with a margin from the singular (stretched or folded) configurations.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ._validate import csv_table
from .params import PlantParams, default_plant
from .trajectory import Trajectory, circle_trajectory, polyline_trajectory, reverse_trajectory, square_trajectory

#: Built-in paths of ``--path``.
BUILTIN_PATHS = ("square", "circle")
#: The square's speed along a side [m/s] (12.6 m in 15 s): the circle runs at it too.
SQUARE_SPEED = 12.6 / 15.0
#: Radius of the built-in circle [m].
CIRCLE_RADIUS = 6.0
#: Segments per turn of the built-in circle (0.5° each: no corners by the 1° rule, chord error 0.06 mm).
CIRCLE_SEGMENTS = 720
#: Smallest |sin q2| allowed on a path: the elbow stays 11.5° away from stretched and folded.
SINGULARITY_MARGIN = 0.2


def circle_path(duration: float, radius: float = CIRCLE_RADIUS, speed: float = SQUARE_SPEED) -> Trajectory:
    """The built-in circle: ``radius`` about the base at ``speed``, as many turns as ``duration`` needs."""
    period = 2.0 * math.pi * radius / speed
    return circle_trajectory(radius=radius, period=period, segments=CIRCLE_SEGMENTS, turns=duration / period)


def lap_path(text: str, plant: PlantParams | None = None, dt: float = 1e-3) -> Trajectory:
    """One closed lap of a ``--path`` value, for ``--laps``: the square, one turn of the circle, a closed CSV path.

    The circle's turn takes a whole number of steps ``dt`` (its speed changes by under 1e-5), so laps
    split the rows evenly.
    """
    if text.endswith(REVERSED):
        return reverse_trajectory(lap_path(text[: -len(REVERSED)], plant, dt))
    if text == "circle":
        period = round(2.0 * math.pi * CIRCLE_RADIUS / SQUARE_SPEED / dt) * dt
        return circle_trajectory(radius=CIRCLE_RADIUS, period=period, segments=CIRCLE_SEGMENTS, turns=1.0)
    return path_from_option(text, 60.0, plant)


def reach_problem(point: np.ndarray, plant: PlantParams, margin: float = SINGULARITY_MARGIN) -> str | None:
    """Why ``point`` is not a safe end-effector position for ``plant`` (None if it is)."""
    l1, l2 = (float(v) for v in np.asarray(plant.link_lengths))
    r2 = float(np.dot(point, point))
    cos_q2 = (r2 - l1**2 - l2**2) / (2.0 * l1 * l2)
    if abs(cos_q2) > 1.0:
        return f"out of the arm's reach (radius {math.sqrt(r2):.3f} m, reach {abs(l1 - l2):.3f}–{l1 + l2:.3f} m)"
    if math.sqrt(1.0 - cos_q2**2) < margin:
        return (f"too close to a singular configuration (radius {math.sqrt(r2):.3f} m gives |sin q2| = "
                f"{math.sqrt(1.0 - cos_q2**2):.3f} < {margin})")
    return None


def _closest_to_base(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    s = np.clip(-np.dot(a, d) / max(np.dot(d, d), 1e-300), 0.0, 1.0)
    return a + s * d


def check_reach(trajectory: Trajectory, plant: PlantParams | None = None, margin: float = SINGULARITY_MARGIN,
                rows: list[int] | None = None, source: str = "path") -> None:
    """Refuse a path that leaves the safe workspace, naming the waypoint (or its file row).

    The radius is largest at a segment's ends and smallest at its point closest
    to the base, so the ends and that point are checked.

    Raises:
        ValueError: naming the first waypoint or segment that is out of reach.
    """
    plant = plant if plant is not None else default_plant()
    wp = np.asarray(trajectory.waypoints, dtype=np.float64)

    def where(i: int) -> str:
        return f"{source} row {rows[i]}" if rows is not None else f"{source} waypoint {i}"

    for i, point in enumerate(wp):
        problem = reach_problem(point, plant, margin)
        if problem:
            raise ValueError(f"{where(i)} ({point[0]:g}, {point[1]:g}) is {problem}")
    for i in range(len(wp) - 1):
        near = _closest_to_base(wp[i], wp[i + 1])
        problem = reach_problem(near, plant, margin)
        if problem:
            raise ValueError(f"the segment from {where(i)} to {where(i + 1)} passes "
                             f"({near[0]:.3f}, {near[1]:.3f}), which is {problem}")


def load_path_csv(path: str | Path, plant: PlantParams | None = None) -> Trajectory:
    """A :class:`Trajectory` from a CSV file with columns ``t, x, y`` (a header row naming them).

    Args:
        path: the CSV file.
        plant: the arm whose reach the path must respect (the SPEC §1 default).

    Raises:
        ValueError: naming the file and row for a malformed row, a non-increasing time,
            a first time other than 0, fewer than two rows, or a point out of reach.
    """
    path = Path(path)
    lines, header_line, header, names = csv_table(path, "path file", "it needs a header 't,x,y' and at least two rows")
    if sorted(names) != ["t", "x", "y"]:
        raise ValueError(f"{path} row {header_line}: the header must name the columns t, x, y, got {header}")
    order = [names.index(c) for c in ("t", "x", "y")]
    values, numbers = [], []
    for n, row in lines[1:]:
        if len(row) != 3:
            raise ValueError(f"{path} row {n}: expected 3 values (t, x, y), got {len(row)}: {row}")
        try:
            t, x, y = (float(row[i]) for i in order)
        except ValueError:
            raise ValueError(f"{path} row {n}: values must be numbers, got {row}") from None
        if not all(math.isfinite(v) for v in (t, x, y)):
            raise ValueError(f"{path} row {n}: values must be finite, got {row}")
        if not values and t != 0.0:
            raise ValueError(f"{path} row {n}: the first time must be 0, got {t:g}")
        if values and t <= values[-1][0]:
            raise ValueError(f"{path} row {n}: time {t:g} is not after the previous row's {values[-1][0]:g}")
        if values and (x, y) == tuple(values[-1][1:]):
            raise ValueError(f"{path} row {n}: the same point as the previous row (a segment needs length)")
        values.append((t, x, y))
        numbers.append(n)
    if len(values) < 2:
        raise ValueError(f"{path} needs at least two waypoints, got {len(values)}")
    arr = np.asarray(values)
    trajectory = polyline_trajectory(arr[:, 1:], arr[:, 0])
    check_reach(trajectory, plant, rows=numbers, source=str(path))
    return trajectory


#: Prefix of a ``--path`` value naming a random polyline by its seed (``random:7``).
RANDOM = "random:"
#: Random polylines stay in this band of radii about the base [m] on the SPEC arm (the square's sides run
#: at 6.3–8.9 m, the circle at 6 m; the arm reaches 12.6 m, |sin q2| ≥ 0.2 from 1.3 to 12.5 m); it scales
#: with another arm's reach l1 + l2.
RANDOM_RADII = (4.0, 10.5)
#: Corners of a random polyline: at most this many, at least enough that no side is longer than
#: :data:`RANDOM_LONGEST_SEGMENT` on average; each a turn of 20°–160° either way.
RANDOM_MAX_CORNERS = 5
#: Longest mean segment of a random polyline in time [s] (the square's sides take 15 s).
RANDOM_LONGEST_SEGMENT = 16.0
#: No segment of a random polyline is shorter than this in time [s] (the corners' transients settle).
RANDOM_MIN_SEGMENT = 5.0
#: The shortest horizon a random polyline fits in (two corners) [s].
RANDOM_SHORTEST = 3 * RANDOM_MIN_SEGMENT


def random_polyline(seed: int, duration: float = 60.0, speed: float | None = None,
                    plant: PlantParams | None = None) -> Trajectory:
    """A random polyline of the square's family: ``duration`` seconds at ``speed``, drawn from ``seed``.

    It starts at rest at a random point of the band :data:`RANDOM_RADII` and turns by 20°–160°, left or
    right (sharp and shallow corners, both directions), at random times: 3–5 corners over 60 s, no
    segment shorter than :data:`RANDOM_MIN_SEGMENT`, every point in the band. The same seed gives the
    same path. On an arm of another reach ``l1 + l2`` the band and the default speed (the square's)
    scale with it, as the paper's square would: the same seed, the same shape.

    Raises:
        ValueError: for a seed that is not an integer >= 0, or a duration under 15 s (two corners).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"a random path's seed must be an integer >= 0, got {seed!r}")
    if not duration >= RANDOM_SHORTEST:
        raise ValueError(f"a random path needs a duration of at least {RANDOM_SHORTEST:g} s, got {duration!r}")
    rng = np.random.default_rng([int(seed), 0x9A7])
    fewest = max(2, math.ceil(duration / RANDOM_LONGEST_SEGMENT) - 1)
    most = min(max(fewest, RANDOM_MAX_CORNERS), int(duration // RANDOM_MIN_SEGMENT) - 1)
    corners = int(rng.integers(min(fewest, most), most + 1))
    scale = float(np.sum(np.asarray((plant if plant is not None else default_plant()).link_lengths))) / 12.6
    unit_speed = SQUARE_SPEED if speed is None else float(speed) / scale  # drawn on the SPEC arm's scale
    waypoints = None
    while waypoints is None:
        times = _segment_times(rng, corners + 1, duration)
        waypoints = _random_walk(rng, unit_speed * np.diff(times))
    trajectory = polyline_trajectory(scale * waypoints, times, corners="all")
    check_reach(trajectory, plant, source=f"random path {seed}")
    return trajectory


def _segment_times(rng: np.random.Generator, segments: int, duration: float) -> np.ndarray:
    """Arrival times of ``segments`` segments over ``duration``, none shorter than the minimum."""
    spare = duration - segments * RANDOM_MIN_SEGMENT
    lengths = RANDOM_MIN_SEGMENT + spare * rng.dirichlet(np.full(segments, 2.0))
    return np.concatenate([[0.0], np.cumsum(lengths)[:-1], [duration]])


def _random_walk(rng: np.random.Generator, lengths: np.ndarray, tries: int = 64) -> np.ndarray | None:
    """Waypoints of segments of ``lengths``, turning 20°–160° at each corner, inside the band (None: none found)."""
    lo, hi = RANDOM_RADII
    radius, angle = rng.uniform(lo + 1.0, hi - 1.0), rng.uniform(0.0, 2.0 * np.pi)
    points = [radius * np.array([np.cos(angle), np.sin(angle)])]
    heading = rng.uniform(0.0, 2.0 * np.pi, tries)  # the first segment: any direction
    for length in lengths:
        start = points[-1]
        ends = start + length * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        d = ends - start
        s = np.clip(-(d @ start) / (length * length), 0.0, 1.0)
        near = np.linalg.norm(start + s[:, None] * d, axis=1)
        far = np.linalg.norm(ends, axis=1)
        ok = np.flatnonzero((near >= lo) & (far <= hi))
        if not ok.size:
            return None
        points.append(ends[ok[0]])
        turns = rng.choice([-1.0, 1.0], tries) * np.radians(rng.uniform(20.0, 160.0, tries))
        heading = heading[ok[0]] + turns
    return np.asarray(points)


#: Suffix of a ``--path`` value that runs the path backwards (``square:reversed`` is the square clockwise).
REVERSED = ":reversed"


def path_from_option(text: str, duration: float, plant: PlantParams | None = None) -> Trajectory:
    """The trajectory of a ``--path`` value: ``square``, ``circle``, ``random:SEED`` or a CSV file name.

    Each may be followed by ``:reversed``: the same path run backwards in the same time.

    Raises:
        ValueError: for an unknown name, a missing file or an invalid file.
    """
    if text.endswith(REVERSED):
        return reverse_trajectory(path_from_option(text[: -len(REVERSED)], duration, plant))
    if text == "square":
        return square_trajectory()
    if text == "circle":
        return circle_path(duration)
    if text.startswith(RANDOM) and not Path(text).is_file():
        seed = text[len(RANDOM):]
        if not seed.isdigit():
            raise ValueError(f"--path {text!r}: a random path is random:SEED with SEED an integer >= 0")
        return random_polyline(int(seed), duration, plant=plant)
    if not Path(text).is_file():
        raise ValueError(f"--path must be one of {BUILTIN_PATHS}, random:SEED or a CSV file with columns t,x,y "
                         f"(each optionally followed by {REVERSED}); {text!r} is neither")
    return load_path_csv(text, plant)


