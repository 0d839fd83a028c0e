import numpy as np

import fjsac_jax as fj
from fjsac_jax.metrics import OVERSHOOT_WINDOW


def _synthetic(square_offset=0.0):
    """A rollout that follows the desired square exactly, plus hand-placed overshoots."""
    traj = fj.square_trajectory()
    t = 1e-3 * np.arange(60_000)
    # The square's x_rd (SPEC §3), piecewise linear through the corners, written out independently.
    times, corners = [0, 15, 30, 45, 60], np.array([(6.3, -6.3), (6.3, 6.3), (-6.3, 6.3), (-6.3, -6.3), (6.3, -6.3)])
    xrd = np.stack([np.interp(t, times, corners[:, 0]), np.interp(t, times, corners[:, 1])], axis=1)
    pos = xrd.copy()
    # Corner 1 (t = 15 s, arriving upward): run 0.05 m past it at t = 15.2 s.
    pos[15_200, 1] += 0.05
    # Corner 2 (t = 30 s, arriving leftward): 0.02 m at t = 34.9 s (inside the window) ...
    pos[34_900, 0] -= 0.02
    # ... and 0.5 m just after the window closes: must not count.
    pos[35_100, 0] -= 0.5
    pos[:, 1] += square_offset
    y = np.concatenate([pos, np.zeros_like(pos)], axis=1)
    zeros = np.zeros((t.size, 2))
    return fj.Rollout(
        t=t, y=y, y_m=np.concatenate([xrd, zeros], 1), x_rd=xrd, tau=np.ones((t.size, 2)) * [3.0, -4.0],
        q=zeros, q_m=zeros + 0.01, diverged=np.bool_(False), diverged_time=np.inf, trajectory=traj,
    )


def test_corner_overshoot_windows():
    o = np.asarray(fj.corner_overshoots(_synthetic()))
    np.testing.assert_allclose(o, [0.05, 0.02, 0.0], atol=1e-12)
    assert OVERSHOOT_WINDOW == 5.0


def test_other_metrics_on_synthetic_rollout():
    m = fj.compute_metrics(_synthetic(square_offset=0.01))
    # Model-following error: p_m = x_rd here.
    assert abs(float(m.model_error_max) - np.hypot(0.5, 0.01)) < 1e-9
    assert float(m.torque_peak) == 4.0
    np.testing.assert_allclose(float(m.torque_rms), np.sqrt((9 + 16) / 2))
    np.testing.assert_allclose(float(m.deflection_peak), 0.01)
    # Sides 1 and 3 run along y, so a y offset is along-track there; sides 0 and 2 see 0.01 m
    # cross-track (side 2 also sees the two impulses, inside its window [32, 45)).
    osc = np.asarray(m.residual_oscillation)
    np.testing.assert_allclose(osc[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(osc[1], 0.01, atol=1e-12)
    np.testing.assert_allclose(osc[3], 0.01, atol=1e-12)


def test_unreached_corners_are_nan():
    r = fj.simulate(fj.default_plant(), fj.paper_gains(), fj.SimConfig(duration=20.0))
    o = np.asarray(fj.corner_overshoots(r))
    assert np.isfinite(o[0]) and np.isnan(o[1:]).all()


def test_batched_metrics_match_single():
    batch = fj.simulate_batch(fj.plant_batch(stiffness=[200.0, 800.0]), fj.paper_gains(), fj.SimConfig(duration=20.0))
    m = fj.compute_metrics(batch)
    assert m.torque_peak.shape == (2,)
    single = fj.compute_metrics(fj.simulate(fj.default_plant(800.0), fj.paper_gains(), fj.SimConfig(duration=20.0)))
    np.testing.assert_allclose(m.corner_overshoots[1, 0], single.corner_overshoots[0], atol=1e-12)
