"""Scenarios: one batch whose members have their own paths (padded), checked against the NumPy reference."""

import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.numpy_reference import reference_overshoots, reference_simulate
from tuning.aggregate import Aggregation

from .conftest import REFERENCE_TOL

#: Horizon of the mixed-path batch: the square's first corner and both of the polyline's.
DURATION = 16.0
#: A short user polyline (a 90° left turn, then a 45° turn) and its reverse, by hand.
POLY = (np.array([[6.3, -6.3], [6.3, -1.26], [2.52, -1.26], [0.42, 0.84]]), np.array([0.0, 6.0, 10.5, 14.0]))


@pytest.fixture(scope="module")
def mixed():
    """Three members on three paths of different lengths (5, 4 and 257 waypoints) in one batch."""
    paths = [fj.square_trajectory(), fj.polyline_trajectory(*POLY), fj.circle_path(DURATION)]
    plants = fj.plant_batch(stiffness=[[180.0, 260.0], [420.0, 420.0], [700.0, 350.0]])
    members = fj.Scenario(plants, fj.stack_trajectories(paths))
    cfg = fj.SimConfig(duration=DURATION)
    return paths, plants, members, cfg


def test_stacked_paths_are_padded_with_rests_and_empty_corner_slots(mixed):
    paths, _, members, _ = mixed
    wp, ts, corners = (np.asarray(a) for a in members.trajectory)
    n = max(len(p.waypoints) for p in paths)
    assert wp.shape == (3, n, 2) and ts.shape == (3, n) and corners.shape == (3, 3)
    np.testing.assert_array_equal(wp[1, 4:], np.repeat(POLY[0][-1:], n - 4, axis=0))  # rests on the last point
    assert np.all(np.diff(ts, axis=1) > 0)
    np.testing.assert_array_equal(corners[1], [1, 2, 0])  # two corners, one empty slot
    np.testing.assert_array_equal(corners[2], [0, 0, 0])  # the circle has none
    back = fj.member_path(members, 1)
    np.testing.assert_array_equal(back.waypoints, POLY[0])
    np.testing.assert_array_equal(back.corners, [1, 2])


@pytest.mark.slow
def test_every_member_of_a_mixed_path_batch_matches_the_numpy_reference(mixed):
    _, plants, members, cfg = mixed
    batch = fj.simulate_batch(members, fj.paper_gains(), cfg)
    swept = fj.sweep(members, fj.paper_gains(), cfg)
    square = fj.square_trajectory()
    # The square's first three waypoints: within 16 s only its first corner is reached.
    refs = [(np.asarray(square.waypoints)[:3], np.asarray(square.times)[:3]), POLY,
            (np.asarray(mixed[0][2].waypoints), np.asarray(mixed[0][2].times))]
    for i, path in enumerate(refs):
        ref = reference_simulate(tuple(np.asarray(plants.stiffness)[i]), duration=DURATION,
                                 path=None if i == 0 else path)
        for name in ("y", "y_m", "x_rd", "q", "q_m"):
            np.testing.assert_allclose(np.asarray(getattr(batch, name))[i], ref[name], atol=REFERENCE_TOL,
                                       err_msg=f"member {i} {name}")
        expected = reference_overshoots(ref, path)
        got = np.asarray(swept.metrics.corner_overshoots)[i]
        np.testing.assert_allclose(got[: expected.size], expected, atol=REFERENCE_TOL)
        assert np.all(np.isnan(got[expected.size:]))  # empty slots report nothing
        rms = np.sqrt(np.mean(np.sum((ref["y_m"][:, :2] - ref["y"][:, :2]) ** 2, axis=1)))
        assert float(np.asarray(swept.metrics.model_error_rms)[i]) == pytest.approx(rms, abs=REFERENCE_TOL)


def test_padding_a_path_changes_no_metric():
    cfg = fj.SimConfig(duration=14.0)  # both corners of the polyline, then its rest
    plants = fj.plant_batch(stiffness=[230.0, 610.0])
    square = fj.polyline_trajectory(*POLY)
    padded = fj.pad_trajectory(square, 9, 6)
    a = fj.sweep(plants, fj.paper_gains(), cfg, trajectory=square).metrics
    b = fj.sweep(plants, fj.paper_gains(), cfg, trajectory=padded).metrics
    for name in fj.Metrics._fields:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if x.ndim == 2:  # per corner / per segment: the extra entries are empty (NaN)
            assert np.all(np.isnan(y[:, x.shape[1]:])), name
            y = y[:, : x.shape[1]]
        np.testing.assert_allclose(x, y, atol=1e-12, rtol=0, err_msg=name)


def test_reversed_square_is_the_square_clockwise():
    cw = fj.reverse_trajectory(fj.square_trajectory())
    np.testing.assert_allclose(cw.waypoints, [[6.3, -6.3], [-6.3, -6.3], [-6.3, 6.3], [6.3, 6.3], [6.3, -6.3]])
    np.testing.assert_allclose(cw.times, [0, 15, 30, 45, 60])
    poly = fj.polyline_trajectory(*POLY)
    back = fj.reverse_trajectory(poly)
    np.testing.assert_array_equal(back.corners, [1, 2])  # the 45° turn comes first backwards
    twice = fj.reverse_trajectory(back)
    np.testing.assert_allclose(twice.waypoints, poly.waypoints)
    np.testing.assert_allclose(twice.times, poly.times, atol=1e-12)
    # Backwards in time: x_rd'(t) = x_rd(T − t).
    for t in (0.0, 3.7, 8.2, 13.9):
        np.testing.assert_allclose(fj.trajectory.desired_state(back, t)[0],
                                   fj.trajectory.desired_state(poly, 14.0 - t)[0], atol=1e-12)
    assert fj.path_from_option("square:reversed", 60.0).waypoints.tolist() == cw.waypoints.tolist()


def test_scenario_grid_puts_every_plant_on_every_path():
    plants = fj.plant_batch(stiffness=[200.0, 800.0])
    grid = fj.scenario_grid(plants, [fj.square_trajectory(), fj.circle_path(10.0)])
    assert fj.scenario_size(grid) == 4
    np.testing.assert_array_equal(np.asarray(grid.plant.stiffness)[:, 0], [200, 800, 200, 800])
    assert np.asarray(grid.trajectory.corners)[:2].tolist() == [[1, 2, 3]] * 2
    assert np.asarray(grid.trajectory.corners)[2:].tolist() == [[0, 0, 0]] * 2
    one = fj.scenario_grid(plants, [fj.square_trajectory()])
    assert np.ndim(one.trajectory.waypoints) == 2  # one path stays shared (its commands are computed once)
    with pytest.raises(ValueError, match="one path per batch member"):
        fj.simulate_batch(fj.Scenario(plants, grid.trajectory), fj.paper_gains(), fj.SimConfig(duration=1.0))


def test_the_objective_over_two_paths_sees_each_member_as_alone():
    from tuning.objective import make_objective
    from tuning.parametrization import make_parametrization

    param = make_parametrization(fj.paper_gains(), "DSAC")
    cfg = fj.SimConfig(duration=14.0, save_every=10)
    plants = fj.plant_batch(stiffness=[250.0, 600.0])
    square, back = fj.polyline_trajectory(*POLY), fj.reverse_trajectory(fj.polyline_trajectory(*POLY))
    both = make_objective(param, fj.scenario_grid(plants, [square, back]), cfg, aggregation=Aggregation("mean"))
    for j, path in enumerate((square, back)):
        alone = make_objective(param, plants, cfg, trajectory=path, aggregation=Aggregation("mean"))
        for name in ("overshoot", "tracking", "oscillation", "peak_torque"):  # each member's start terms
            np.testing.assert_allclose(np.asarray(getattr(both.reference, name))[2 * j: 2 * j + 2],
                                       np.asarray(getattr(alone.reference, name)), rtol=1e-12, err_msg=name)
    # Backwards the polyline is a different task: its members' start terms differ.
    assert np.all(np.abs(np.asarray(both.reference.tracking)[2:] / np.asarray(both.reference.tracking)[:2] - 1) > 1e-3)
