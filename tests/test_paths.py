"""User paths: CSV input, reach checks, JAX vs NumPy."""

import json
import math

import jax
import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.numpy_reference import reference_overshoots, reference_simulate

from .conftest import REFERENCE_TOL

#: A user path inside the reach: a 90° turn left, a 90° turn right, then a shallow 45° turn
#: (where the desired point's own progress along the arriving side must not count as overshoot).
POLYLINE_CSV = "t,x,y\n0,6.3,-6.3\n6,6.3,-1.26\n10.5,2.52,-1.26\n16.5,2.52,3.78\n20,0.42,5.88\n"


@pytest.fixture
def polyline_file(tmp_path):
    path = tmp_path / "user_path.csv"
    path.write_text(POLYLINE_CSV)
    return path


def test_csv_path_loads_waypoints_times_and_corners(polyline_file):
    traj = fj.load_path_csv(polyline_file)
    np.testing.assert_allclose(traj.times, [0, 6, 10.5, 16.5, 20])
    np.testing.assert_allclose(traj.waypoints[2], [2.52, -1.26])
    assert list(np.asarray(fj.trajectory.corner_indices(traj))) == [1, 2, 3]  # every interior point turns > 1°


@pytest.mark.parametrize("text, row, words", [
    ("t,x,y\n0,6.3,-6.3\n1,oops,2\n", 3, "numbers"),
    ("t,x,y\n0,6.3,-6.3\n2,6.3,0\n2,5,0\n", 4, "not after"),
    ("t,x,y\n0,6.3,-6.3\n3,6.3,0\n4,20,0\n", 4, "out of the arm's reach"),
    ("t,x,y\n0,6.3,-6.3\n3,6.3\n", 3, "expected 3 values"),
    ("t,x,y\n0,6.3,-6.3\n3,0.3,0.1\n", 3, "singular"),
    ("t,x,y\n0,6.3,-6.3\n3,12.55,0.0\n", 3, "singular"),
])
def test_bad_csv_rows_are_refused_by_row(tmp_path, text, row, words):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=f"row {row}.*{words}|{words}.*row {row}"):
        fj.load_path_csv(path)


def test_a_segment_through_the_base_is_refused(tmp_path):
    path = tmp_path / "through.csv"
    path.write_text("t,x,y\n0,6.3,-6.3\n10,-6.3,6.3\n")  # both ends in reach, the middle passes the base
    with pytest.raises(ValueError, match="segment from .* row 2 to .* row 3"):
        fj.load_path_csv(path)


def test_unknown_path_option_is_refused():
    with pytest.raises(ValueError, match="square.*circle"):
        fj.path_from_option("no_such_file.csv", 60.0)


def test_builtin_circle_runs_at_the_squares_speed():
    traj = fj.circle_path(60.0)
    wp, ts = np.asarray(traj.waypoints), np.asarray(traj.times)
    np.testing.assert_allclose(np.hypot(wp[:, 0], wp[:, 1]), 6.0, rtol=1e-12)
    speed = np.linalg.norm(np.diff(wp, axis=0), axis=1) / np.diff(ts)
    # 60 s at 0.84 m/s on r = 6 m is 1.337 turns: 963 equal chords of about 0.5°, each in 60/963 s.
    n = len(ts) - 1
    assert n == round(720 * 60.0 * 0.84 / (2 * math.pi * 6.0))
    step = 60.0 * 0.84 / 6.0 / n  # the angle of one chord [rad]
    np.testing.assert_allclose(speed, 2 * 6.0 * math.sin(step / 2) / (60.0 / n), rtol=1e-9)
    assert abs(speed[0] - 0.84) < 1e-5  # the chord speed is the arc speed to 3e-6
    assert ts[-1] == pytest.approx(60.0)
    assert len(fj.trajectory.corner_indices(traj)) == 0


def _agree(traj, duration):
    path = (np.asarray(traj.waypoints), np.asarray(traj.times))
    ref = reference_simulate((350.0, 350.0), duration=duration, path=path)
    r = fj.simulate(fj.default_plant(350.0), fj.paper_gains(), fj.SimConfig(duration=duration), trajectory=traj)
    assert not bool(r.diverged)
    for name in ("y", "y_m", "x_rd", "q", "q_m"):
        np.testing.assert_allclose(np.asarray(getattr(r, name)), ref[name], atol=REFERENCE_TOL, err_msg=name)
    np.testing.assert_allclose(np.asarray(r.tau), ref["tau"], atol=1e-4)
    return r, ref, path


def test_jax_matches_numpy_reference_on_a_csv_polyline(polyline_file):
    r, ref, path = _agree(fj.load_path_csv(polyline_file), 22.0)
    expected = reference_overshoots(ref, path)
    assert expected.shape == (3,) and np.all(expected[:2] > 0) and expected[2] >= 0
    # The 45° corner: a real overshoot of centimetres, not the desired point's 2.1 m run along the side.
    assert expected[2] < 0.3
    np.testing.assert_allclose(fj.corner_overshoots(r), expected, atol=REFERENCE_TOL)


def test_jax_matches_numpy_reference_on_the_circle():
    r, ref, path = _agree(fj.circle_path(12.0), 12.0)
    assert reference_overshoots(ref, path).shape == (0,)
    assert fj.corner_overshoots(r).shape == (0,)
    m = fj.compute_metrics(r)
    rms = math.sqrt(np.mean(np.sum((ref["y_m"][:, :2] - ref["y"][:, :2]) ** 2, axis=1)))
    assert float(m.model_error_rms) == pytest.approx(rms, abs=REFERENCE_TOL)


def test_simulate_cli_runs_a_csv_path_and_spells_out_skipped_metrics(polyline_file, capsys):
    from fjsac_jax.commands import simulate as cli

    assert cli.main(["--path", str(polyline_file), "--stiffness", "350", "--duration", "22", "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert len(metrics["corner_overshoots"]) == 3
    assert cli.main(["--path", str(polyline_file) + ".missing"]) == 2
    assert "square" in capsys.readouterr().err


def test_sweep_cli_on_the_circle_writes_no_overshoot_columns(tmp_path):
    import csv

    from fjsac_jax.commands import sweep as sweep_cli

    out = tmp_path / "s"
    assert sweep_cli.main(["--path", "circle", "--num", "2", "--duration", "3", "--out", str(out)]) == 0
    with open(out / "sweep.csv") as fh:
        header = next(csv.reader(fh))
    assert not [h for h in header if h.startswith("overshoot")] and "path_error_rms" in header
    data = json.loads((out / "sweep.json").read_text())
    assert data["path"] == "circle"
    assert data["gain_sets"]["paper DSAC"]["metrics"]["corner_overshoots"] == [[], []]


def test_random_paths_stay_in_their_band_turn_between_20_and_160_degrees_and_repeat_by_seed():
    from fjsac_jax.paths import RANDOM_MIN_SEGMENT, RANDOM_RADII, SQUARE_SPEED, path_from_option, random_polyline

    lo, hi = RANDOM_RADII
    turns, corner_counts = [], set()
    for seed in range(40):
        path = random_polyline(seed, 60.0)
        wp, ts = np.asarray(path.waypoints), np.asarray(path.times)
        assert ts[0] == 0.0 and abs(ts[-1] - 60.0) < 1e-9 and np.all(np.diff(ts) >= RANDOM_MIN_SEGMENT - 1e-9)
        speeds = np.linalg.norm(np.diff(wp, axis=0), axis=1) / np.diff(ts)
        np.testing.assert_allclose(speeds, SQUARE_SPEED, rtol=1e-12)
        # Dense points along every segment (not the generator's closest-point formula) stay in the band.
        s = np.linspace(0.0, 1.0, 401)[:, None, None]
        radii = np.linalg.norm(wp[:-1] + s * np.diff(wp, axis=0), axis=-1)
        assert radii.min() >= lo - 1e-9 and radii.max() <= hi + 1e-9, seed
        d = np.diff(wp, axis=0)
        cos = np.sum(d[:-1] * d[1:], axis=1) / np.linalg.norm(d[:-1], axis=1) / np.linalg.norm(d[1:], axis=1)
        turns += np.degrees(np.arccos(np.clip(cos, -1, 1))).tolist()
        corner_counts.add(wp.shape[0] - 2)
        np.testing.assert_array_equal(np.asarray(path.corners), np.arange(1, wp.shape[0] - 1))
    assert min(turns) >= 20.0 - 1e-9 and max(turns) <= 160.0 + 1e-9
    assert min(turns) < 40.0 and max(turns) > 140.0  # shallow and sharp corners both occur
    assert corner_counts == {3, 4, 5}  # 60 s: no side longer than 16 s on average, at most 5 corners
    again = path_from_option("random:7", 60.0)
    np.testing.assert_array_equal(np.asarray(again.waypoints), np.asarray(random_polyline(7).waypoints))
    assert not np.array_equal(np.asarray(random_polyline(8).waypoints[0]), np.asarray(again.waypoints[0]))
    back = path_from_option("random:7:reversed", 60.0)
    np.testing.assert_array_equal(np.asarray(back.waypoints)[::-1], np.asarray(again.waypoints))
    # On an arm of 0.9 m reach the same seed draws the same shape, 0.9 / 12.6 the size, at the scaled speed.
    small = fj.default_plant()._replace(link_lengths=np.array([0.5, 0.4]))
    scaled = path_from_option("random:7", 60.0, small)
    np.testing.assert_allclose(np.asarray(scaled.waypoints), np.asarray(again.waypoints) * 0.9 / 12.6, rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(scaled.times), np.asarray(again.times))


@pytest.mark.parametrize("text", ["random:x", "random:-1", "random:", "random:1.5"])
def test_a_random_path_needs_a_whole_seed(text):
    from fjsac_jax.paths import path_from_option

    with pytest.raises(ValueError, match="random:SEED"):
        path_from_option(text, 60.0)


def test_a_random_path_refuses_a_horizon_too_short_for_two_corners():
    from fjsac_jax.paths import random_polyline

    with pytest.raises(ValueError, match="at least 15 s"):
        random_polyline(1, 10.0)
    with pytest.raises(ValueError, match="integer >= 0"):
        random_polyline(-3)


@pytest.mark.parametrize("knots", [5, 64, 65, 300])
def test_a_times_segment_count_equals_numpys_search_either_way_it_is_found(knots):
    """``count_at_most`` compares with every time up to 64 and searches beyond: NumPy's count either way."""
    from fjsac_jax.trajectory import COMPARE_ALL_UP_TO, count_at_most

    rng = np.random.default_rng(knots)
    times = np.cumsum(rng.uniform(0.0, 1.0, knots))
    times[knots // 2] = times[knots // 2 - 1]  # a tie, as a rest's repeated time
    times[-1] = np.inf  # an empty corner slot's time
    queries = np.concatenate([times[:-1], times[:-1] - 1e-12, times[:-1] + 1e-12, [-1.0, 1e9],
                              rng.uniform(-1.0, times[-2] + 1.0, 200)])
    got = np.asarray(jax.jit(count_at_most)(times, queries))
    np.testing.assert_array_equal(got, np.searchsorted(times, queries, side="right"))
    assert (knots <= COMPARE_ALL_UP_TO) == (knots in (5, 64))
