import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.compilation import count_compilations
from fjsac_jax.numpy_reference import reference_overshoots, reference_simulate

from .conftest import REFERENCE_TOL

SHORT = fj.SimConfig(duration=3.0)


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["DSAC", "DMSAC"])
@pytest.mark.parametrize("k", [500.0, 200.0])
def test_jax_matches_numpy_reference_full_paper_case(controller, k):
    ref = reference_simulate((k, k), controller=controller)
    r = fj.simulate(fj.default_plant(k), fj.paper_gains(controller), fj.SimConfig(controller=controller))
    assert not bool(r.diverged)
    for name in ("y", "y_m", "x_rd", "q", "q_m"):
        np.testing.assert_allclose(np.asarray(getattr(r, name)), ref[name], atol=REFERENCE_TOL, err_msg=name)
    np.testing.assert_allclose(np.asarray(r.t), ref["t"], atol=1e-12)
    np.testing.assert_allclose(np.asarray(r.tau), ref["tau"], atol=1e-4)
    np.testing.assert_allclose(fj.corner_overshoots(r), reference_overshoots(ref), atol=REFERENCE_TOL)


def test_beta_one_matches_numpy_reference():
    ref = reference_simulate((350.0, 350.0), beta=1.0, duration=16.0)
    r = fj.simulate(fj.default_plant(350.0), fj.paper_gains(), fj.SimConfig(duration=16.0, beta=1.0))
    np.testing.assert_allclose(np.asarray(r.y), ref["y"], atol=REFERENCE_TOL)


def test_rows_start_at_initial_state():
    r = fj.simulate(fj.default_plant(), fj.paper_gains(), SHORT)
    assert r.t.shape == (3000,)
    np.testing.assert_allclose(r.q[0], [0.0, -np.pi / 2], atol=1e-14)
    np.testing.assert_allclose(r.y[0], [6.3, -6.3, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(r.y_m[0], [6.3, -6.3, 0.0, 0.0], atol=1e-14)
    np.testing.assert_allclose(r.x_rd[1], [6.3, -6.3 + 0.84e-3], atol=1e-12)


def test_desired_trajectory_corners_and_velocities():
    traj = fj.square_trajectory()
    from fjsac_jax.trajectory import desired_state

    for t, pos, vel in [
        (0.0, (6.3, -6.3), (0, 0.84)),
        (7.5, (6.3, 0.0), (0, 0.84)),
        (15.0, (6.3, 6.3), (-0.84, 0)),
        (45.0, (-6.3, -6.3), (0.84, 0)),
        (60.0, (6.3, -6.3), (0, 0)),
        (70.0, (6.3, -6.3), (0, 0)),
    ]:
        p, v = desired_state(traj, np.float64(t))
        np.testing.assert_allclose(p, pos, atol=1e-12)
        np.testing.assert_allclose(v, vel, atol=1e-12)


def test_decimation_keeps_every_nth_row():
    full = fj.simulate(fj.default_plant(), fj.paper_gains(), SHORT)
    dec = fj.simulate(fj.default_plant(), fj.paper_gains(), SHORT.replace(save_every=10))
    assert dec.y.shape == (300, 4)
    np.testing.assert_allclose(dec.y, full.y[::10], atol=1e-13)
    np.testing.assert_allclose(dec.tau, full.tau[::10], atol=1e-11)


def test_vmap_batch_equals_loop_of_single_runs():
    ks = [150.0, 400.0, 900.0]
    batch = fj.simulate_batch(fj.plant_batch(stiffness=ks), fj.paper_gains(), SHORT)
    assert batch.y.shape == (3, 3000, 4)
    for i, k in enumerate(ks):
        single = fj.simulate(fj.default_plant(k), fj.paper_gains(), SHORT)
        np.testing.assert_allclose(batch.y[i], single.y, atol=1e-12)
        np.testing.assert_allclose(batch.tau[i], single.tau, atol=1e-9)


def test_changing_numbers_does_not_retrace():
    g = fj.paper_gains()
    fj.simulate(fj.default_plant(500.0), g, SHORT)
    with count_compilations() as counts:
        fj.simulate(fj.default_plant(321.0), g._replace(gamma_pe=g.gamma_pe * 1.1), SHORT)
        fj.simulate(fj.default_plant([250.0, 600.0]), g._replace(k_v=np.array([90.0, 100.0])), SHORT.replace(beta=1.0))
    assert counts["rollout"] == 0
    with count_compilations() as counts:
        fj.simulate(fj.default_plant(500.0), g, SHORT.replace(duration=2.0))  # new shape: must trace
    assert counts["rollout"] == 1


def test_diverging_member_is_flagged_and_does_not_poison_batch():
    g = fj.paper_gains()
    unstable = g._replace(gamma_pe=g.gamma_pe * 1e4, gamma_ie=g.gamma_ie * 1e4)
    cfg = fj.SimConfig(duration=20.0)
    single = fj.simulate(fj.default_plant(500.0), unstable, cfg)
    assert bool(single.diverged)
    assert 0 < float(single.diverged_time) < 20.0
    assert np.all(np.isfinite(np.asarray(single.y)))
    m = fj.compute_metrics(single)
    assert np.all(np.isinf(np.asarray(m.corner_overshoots)))
    # Batched gains: one diverging member next to a sane one.
    gains = fj.Gains(*(np.stack([a, b]) for a, b in zip(g, unstable, strict=True)))
    batch = fj.simulate_batch(fj.plant_batch(stiffness=[500.0, 500.0]), gains, cfg, gains_batched=True)
    assert batch.diverged.tolist() == [False, True]
    good = fj.simulate(fj.default_plant(500.0), g, cfg)
    np.testing.assert_allclose(batch.y[0], good.y, atol=1e-12)


def test_float32_runs_close_to_float64():
    r64 = fj.simulate(fj.default_plant(), fj.paper_gains(), SHORT)
    r32 = fj.simulate(fj.default_plant(), fj.paper_gains(), SHORT.replace(dtype="float32"))
    assert r32.y.dtype == np.float32
    assert np.abs(np.asarray(r32.y[:, :2]) - np.asarray(r64.y[:, :2])).max() < 1e-3


def test_float64_without_x64_is_a_clear_error():
    # In 32-bit mode JAX would silently truncate a float64 run to float32.
    import jax

    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(ValueError, match="jax_enable_x64"):
            fj.simulate(fj.default_plant(), fj.paper_gains(), SHORT.replace(dtype="float64"))
        r = fj.simulate(fj.default_plant(), fj.paper_gains(), SHORT.replace(dtype="float32"))
        assert r.y.dtype == np.float32
    finally:
        jax.config.update("jax_enable_x64", True)


def test_other_trajectories_through_the_same_interface():
    circle = fj.circle_trajectory(radius=8.0, period=30.0, segments=120)
    r = fj.simulate(fj.default_plant(), fj.paper_gains(), fj.SimConfig(duration=10.0), trajectory=circle)
    assert not bool(r.diverged)
    radius = np.linalg.norm(np.asarray(r.y[-1, :2]))
    assert abs(radius - 8.0) < 0.1
    # SPEC §7a: a closed-form path (the circle) has no corners, even at 3° per segment.
    assert fj.corner_overshoots(r).shape == (0,)


@pytest.mark.parametrize("controller", ["DSAC", "DMSAC"])
def test_batch_last_loop_equals_single_runs_with_per_member_gains(controller):
    # Batches run with the member axis last inside the scan; each member must still be
    # exactly its own single run, recorded adaptive gains included.
    cfg = SHORT.replace(controller=controller, record_gains=True)
    g = fj.paper_gains(controller)
    members = [g, g._replace(gamma_pe=g.gamma_pe * 2.0, k_v=g.k_v * 0.5), g._replace(sigma_e=g.sigma_e + 1.0)]
    stiffness = [180.0, 450.0, 700.0]
    gains = fj.Gains(*(np.stack(f) for f in zip(*members, strict=True)))
    batch = fj.simulate_batch(fj.plant_batch(stiffness=stiffness), gains, cfg, gains_batched=True)
    rows = 3 if controller == "DSAC" else 1
    assert batch.adaptive_gains.shape == (3, 3000, rows, 4)
    for i, (k, gi) in enumerate(zip(stiffness, members, strict=True)):
        single = fj.simulate(fj.default_plant(k), gi, cfg)
        np.testing.assert_allclose(batch.y[i], single.y, atol=1e-12)
        np.testing.assert_allclose(batch.q_m[i], single.q_m, atol=1e-12)
        np.testing.assert_allclose(batch.adaptive_gains[i], single.adaptive_gains, rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(batch.t[i], single.t)
