"""The realistic loop (noise, disturbance, torque limits, sampled control with delay) against the NumPy reference."""

import importlib
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.compilation import count_compilations
from fjsac_jax.loop import LoopSettings
from fjsac_jax.numpy_reference import reference_simulate
from fjsac_jax.simulate import _rollout_jit, prepare, rollout
from fjsac_jax.stability import sampling_limit
from fjsac_jax.system import System, static_config
from tuning.aggregate import Aggregation
from tuning.run import stable_start

from .conftest import EXACT_TOL, REFERENCE_TOL

#: Short horizon: the first side, with the start transient (the largest torques of the first seconds).
DURATION = 3.0
K = 350.0
#: Each non-ideality alone, then all of them; a torque limit low enough to bind in the first seconds.
NOISE = dict(noise_pos=1e-3, noise_vel=1e-2, noise_motor_vel=1e-2)
DIST = dict(disturbance=0.5, disturbance_time=0.05)
LIMIT = dict(torque_limit=[4.0, 2.0])
CASES = {"noise": NOISE, "disturbance": DIST, "torque limit": LIMIT}


def _reference(settings: dict, key, control_every=1, delay=0, gains=None):
    loop = fj.loop_settings(**settings)
    noise, dist = fj.loop_draws(key, round(DURATION / 1e-3), control_every, 1e-3, float(loop.disturbance_time))
    return reference_simulate(
        (K, K), gains=None if gains is None else fj.gains_to_dict(gains, "DSAC"), duration=DURATION,
        control_every=control_every, delay=delay, noise=noise,
        noise_sigma=(float(loop.noise_pos), float(loop.noise_vel), float(loop.noise_motor_vel)), disturbance=dist,
        disturbance_sigma=float(loop.disturbance),
        torque_limit=None if np.all(np.isinf(np.asarray(loop.torque_limit))) else np.asarray(loop.torque_limit))


def _agree(rollout, ref):
    for name in ("y", "y_m", "q", "q_m"):
        np.testing.assert_allclose(np.asarray(getattr(rollout, name)), ref[name], atol=REFERENCE_TOL, err_msg=name)
    np.testing.assert_allclose(np.asarray(rollout.tau), ref["tau"], atol=1e-4)


@pytest.fixture(scope="module")
def each_alone():
    """One batch, one program: each non-ideality alone, its own key per member."""
    names = list(CASES)
    loops = [fj.loop_settings(**CASES[n]) for n in names]
    batch = LoopSettings(*(jnp.stack(v) for v in zip(*loops, strict=True)))
    keys = jnp.stack([jax.random.PRNGKey(i + 7) for i in range(len(names))])
    r = fj.simulate_batch(fj.plant_batch(stiffness=[K] * len(names)), fj.paper_gains(),
                          fj.SimConfig(duration=DURATION), loop=batch, key=keys)
    return names, keys, r


@pytest.mark.xdist_group("loop")
def test_each_non_ideality_matches_the_numpy_reference(each_alone):
    names, keys, r = each_alone
    ideal = reference_simulate((K, K), duration=DURATION)
    for i, name in enumerate(names):
        member = jax.tree_util.tree_map(lambda a: a[i], r)
        assert not bool(member.diverged), name
        _agree(member, _reference(CASES[name], keys[i]))
        # Each one changes the run (so the agreement is not the ideal loop's twice).
        assert np.max(np.abs(np.asarray(member.y[:, :2]) - ideal["y"][:, :2])) > 1e-5, name
    limited = np.asarray(r.tau[names.index("torque limit")])
    np.testing.assert_allclose(np.max(np.abs(limited), axis=0), LIMIT["torque_limit"], rtol=1e-12)
    assert np.all(np.max(np.abs(ideal["tau"]), axis=0) > LIMIT["torque_limit"])  # the limit binds on both


# K_v under the sampled motor loop's limit 2 sin(π / (2(2D + 1))) J_m / h (docs/loop.md): 50 at 500 Hz with
# one period of delay (the paper's 120 is unstable there), 6.2 at 100 Hz with two. At 100 Hz the ten plant
# steps of a period run in the scanned hold, at 500 Hz in the unrolled one.
@pytest.mark.xdist_group("loop")
@pytest.mark.parametrize("period, delay, k_v, seed", [(2e-3, 1, 40.0, 3), (1e-2, 2, 3.0, 4)],
                         ids=["500 Hz, one period of delay", "100 Hz, two periods of delay"])
def test_sampled_control_with_delay_and_everything_on_matches_the_reference(period, delay, k_v, seed):
    settings = {**NOISE, **DIST, **LIMIT}
    key = jax.random.PRNGKey(seed)
    config = fj.SimConfig(duration=DURATION, control_period=period, delay=delay)
    gains = fj.paper_gains()._replace(k_v=k_v)
    r = fj.simulate(fj.default_plant(K), gains, config, loop=fj.loop_settings(**settings), key=key)
    assert not bool(r.diverged)
    _agree(r, _reference(settings, key, control_every=config.control_every, delay=delay, gains=gains))
    # Zero-order hold: the torque changes only at the control instants.
    tau = np.asarray(r.tau).reshape(-1, config.control_every, 2)
    np.testing.assert_array_equal(tau, np.broadcast_to(tau[:, :1], tau.shape))


@pytest.mark.xdist_group("loop")
def test_a_delay_given_as_a_value_runs_each_delay_up_to_the_buffers_in_one_program():
    """System.delay: one program (the buffer sized for two periods) runs delays 0, 1 and 2 as the reference does."""
    settings = {**NOISE, **LIMIT}
    key = jax.random.PRNGKey(12)
    config = fj.SimConfig(duration=DURATION, control_period=2e-3, delay=2)
    gains = fj.paper_gains()._replace(k_v=30.0)
    plant, g, trajectory, reference = prepare(fj.default_plant(K), gains, config, None, None)
    system = System(plant, g, reference, trajectory, config.dt, config.divergence_bound, fj.loop_settings(**settings))

    @jax.jit
    def delayed(system_, key_):
        return rollout(system_, static_config(config), key_)

    with count_compilations() as counts:
        for delay in (0, 1, 2):
            r = delayed(system._replace(delay=np.int32(delay)), key)
            assert not bool(r.diverged)
            _agree(r, _reference(settings, key, control_every=2, delay=delay, gains=gains))
    assert counts["delayed"] == 1, dict(counts)
    for bad in (3, -1, 1.0):  # checked where concrete, before anything runs
        with pytest.raises(ValueError, match="System.delay must be a whole number of periods from 0 to the static"):
            rollout(system._replace(delay=np.asarray(bad)), static_config(config), key)


@pytest.mark.xdist_group("loop")
def test_the_realistic_step_with_everything_off_is_the_ideal_step():
    """Off is the SPEC §6 program itself (bit for bit); the realistic step forced on computes it to round-off."""
    config = fj.SimConfig(duration=1.0)
    plant, gains = fj.default_plant(K), fj.paper_gains()
    ideal = fj.simulate(plant, gains, config)
    off = fj.simulate(plant, gains, fj.SimConfig(duration=1.0, control_period=1e-3, delay=0), loop=fj.ideal_loop())
    for name in ("y", "y_m", "tau", "q", "q_m"):
        np.testing.assert_array_equal(np.asarray(getattr(off, name)), np.asarray(getattr(ideal, name)), name)
    fj_plant, fj_gains, trajectory, reference = prepare(plant, gains, config, None, None)
    system = System(fj_plant, fj_gains, reference, trajectory, config.dt, config.divergence_bound, fj.ideal_loop())
    forced = _rollout_jit(system, static_config(config, realistic=True), jax.random.PRNGKey(0))
    for name in ("y", "y_m", "tau", "q", "q_m"):
        np.testing.assert_allclose(np.asarray(getattr(forced, name)), np.asarray(getattr(ideal, name)),
                                   atol=EXACT_TOL, rtol=0, err_msg=name)


@pytest.mark.xdist_group("loop")
def test_the_same_key_gives_the_same_run_and_another_key_another(each_alone):
    names, keys, r = each_alone
    i = names.index("noise")
    again = fj.simulate(fj.default_plant(K), fj.paper_gains(), fj.SimConfig(duration=DURATION),
                        loop=fj.loop_settings(**NOISE), key=keys[i])
    np.testing.assert_allclose(np.asarray(again.y), np.asarray(r.y[i]), atol=1e-12)
    other = fj.simulate(fj.default_plant(K), fj.paper_gains(), fj.SimConfig(duration=DURATION),
                        loop=fj.loop_settings(**NOISE), key=jax.random.PRNGKey(99))
    assert np.max(np.abs(np.asarray(other.y) - np.asarray(again.y))) > 1e-6


@pytest.mark.xdist_group("loop")
def test_the_paper_gains_cannot_run_a_500_hz_loop():
    """K_v h / J_m = 2.4 > 2: the sampled motor-damping loop is unstable, and the run says so."""
    config = fj.SimConfig(duration=1.0, control_period=2e-3)
    r = fj.simulate(fj.default_plant(K), fj.paper_gains(), config, loop=fj.ideal_loop())
    assert bool(r.diverged) and float(r.diverged_time) < 1.0
    ok = fj.simulate(fj.default_plant(K), fj.paper_gains()._replace(k_v=40.0), config, loop=fj.ideal_loop())
    assert not bool(ok.diverged)


@pytest.mark.parametrize("kwargs, words", [
    (dict(noise_pos=-1e-3), "noise_pos"),
    (dict(noise_vel=float("nan")), "noise_vel"),
    (dict(disturbance=-0.1), "disturbance"),
    (dict(disturbance_time=0.0), "disturbance_time"),
    (dict(torque_limit=0.0), "torque_limit"),
    (dict(torque_limit=[30.0, -1.0]), "torque_limit"),
])
def test_bad_loop_settings_are_refused(kwargs, words):
    with pytest.raises(ValueError, match=words):
        fj.loop_settings(**kwargs)


@pytest.mark.parametrize("kwargs, words", [
    (dict(control_period=1.5e-3), "whole multiple of dt"),
    (dict(control_period=0.0), "control_period"),
    (dict(control_period=5e-4), "whole multiple of dt"),
    (dict(delay=-1), "delay"),
    (dict(delay=1.5), "delay"),
])
def test_bad_sampling_settings_are_refused(kwargs, words):
    with pytest.raises(ValueError, match=words):
        fj.SimConfig(**kwargs)


def test_repeated_paths_keep_every_corner_and_the_lap_joins():
    two = fj.repeat_trajectory(fj.square_trajectory(), 2)
    assert np.asarray(two.times)[-1] == 120.0 and np.asarray(two.waypoints).shape == (9, 2)
    # The square's corners in both laps, and its start corner where the laps meet (SPEC §3 corners C1..C3, C0).
    assert np.asarray(two.corners).tolist() == [1, 2, 3, 4, 5, 6, 7]
    circle = fj.repeat_trajectory(fj.circle_trajectory(), 3)
    assert np.asarray(circle.corners).size == 0 and np.asarray(circle.times)[-1] == pytest.approx(180.0)
    with pytest.raises(ValueError, match="closed path"):
        fj.repeat_trajectory(fj.polyline_trajectory([[6.3, -6.3], [6.3, 0.0]], [0.0, 5.0]), 2)
    with pytest.raises(ValueError, match="laps"):
        fj.repeat_trajectory(fj.square_trajectory(), 0)


def test_simulate_laps_reports_the_adaptive_gains_norm_per_lap(tmp_path, capsys):
    import json

    from fjsac_jax.commands import simulate as cli

    path = tmp_path / "triangle.csv"  # a closed 3 s triangle near the square's first corner
    path.write_text("t,x,y\n0,6.3,-6.3\n1,6.3,-5.3\n2,5.3,-5.8\n3,6.3,-6.3\n")
    assert cli.main(["--path", str(path), "--laps", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    norms = result["adaptive_gain_norm_per_lap"]
    assert len(norms) == 3 and all(n > 0 for n in norms)
    assert result["last_over_first_lap"] == pytest.approx(norms[-1] / norms[0])
    assert len(result["corner_overshoots"]) == 8  # 2 corners a lap and the 2 lap joins


@pytest.mark.xdist_group("loop")
def test_a_sweep_over_a_scenario_runs_each_members_loop_and_key():
    """fj.sweep and fj.simulate_batch on the same Scenario (loops and keys per member) give the same metrics."""
    plants = fj.plant_batch(stiffness=[200.0, 200.0, 700.0])
    scenario = fj.with_loop(fj.scenario_grid(plants, [fj.square_trajectory()]), fj.loop_settings(**NOISE, **DIST),
                            keys=np.stack([np.asarray(jax.random.PRNGKey(i)) for i in (5, 6, 5)]))
    config = fj.SimConfig(duration=DURATION)
    swept = fj.sweep(scenario, fj.paper_gains(), config).metrics
    runs = fj.simulate_batch(scenario, fj.paper_gains(), config)
    direct = jax.vmap(fj.compute_metrics)(runs)
    np.testing.assert_allclose(swept.model_error_rms, np.asarray(direct.model_error_rms), rtol=1e-9)
    np.testing.assert_allclose(swept.torque_peak, np.asarray(direct.torque_peak), rtol=1e-9)
    # Same plant, other key: another run; the loop is on (not the ideal run's numbers).
    assert swept.model_error_rms[0] != swept.model_error_rms[1]
    ideal = fj.sweep(plants, fj.paper_gains(), config).metrics
    assert np.all(swept.model_error_rms != ideal.model_error_rms)


@pytest.mark.xdist_group("loop")
def test_tuning_loss_gradient_through_the_realistic_loop_matches_central_differences():
    """The tuning objective over members on the realistic loop (fixed keys): jax.grad against central differences."""
    from tuning.losses import LossWeights
    from tuning.objective import make_objective
    from tuning.parametrization import make_parametrization

    start = fj.paper_gains()._replace(k_v=25.0)  # under the 500 Hz, one-period-delay limit J_m / h = 50
    p = make_parametrization(start, "DSAC")
    realistic = fj.loop_settings(**NOISE, **DIST, torque_limit=30.0)
    members = fj.with_loop(fj.scenario_grid(fj.plant_batch(stiffness=[300.0, 700.0]), [fj.square_trajectory()]),
                           realistic, keys=np.stack([np.asarray(jax.random.PRNGKey(i)) for i in (1, 2)]))
    cfg = fj.SimConfig(duration=16.0, save_every=10, control_period=2e-3, delay=1)
    obj = make_objective(p, members, cfg, aggregation=Aggregation("mean"))
    w = LossWeights()
    theta = p.init()
    (value, _), grad = obj.value_and_grad(theta, w)
    assert np.isfinite(float(value))
    h = 1e-5
    for entry in ("gamma_pe[0]", "sigma_e[2]", "k_v[0]"):
        i = p.names.index(entry)
        e = jnp.zeros_like(theta).at[i].set(h)
        fd = (float(obj.loss_jit(theta + e, w)[0]) - float(obj.loss_jit(theta - e, w)[0])) / (2 * h)
        assert abs(float(grad[i])) > 1e-4, entry
        assert float(grad[i]) == pytest.approx(fd, rel=1e-3), (entry, float(grad[i]), fd)


@pytest.mark.xdist_group("loop")
def test_sweep_at_500_hz_finds_the_paper_dsac_gains_unstable_and_dmsac_stable(tmp_path):
    """K_v h / J_m: DSAC 120 · 0.002 / 0.1 = 2.4 > 2 (unstable), DMSAC 35 · 0.002 / 0.1 = 0.7 (stable)."""
    import json

    from fjsac_jax.commands import sweep

    out = tmp_path / "sweep"
    assert sweep.main(["--duration", "1", "--num", "2", "--k-min", "300", "--k-max", "700", "--control-rate", "500",
                       "--out", str(out)]) == 0
    result = json.loads((out / "sweep.json").read_text())
    counts = {name: entry["diverged_count"] for name, entry in result["gain_sets"].items()}
    assert counts == {"paper DSAC": 2, "paper DMSAC": 0}
    assert result["loop"]["control_period"] == pytest.approx(2e-3) and "control every 2 ms" in result["loop"][
        "description"]


def test_tuning_members_on_a_noisy_loop_use_fixed_train_keys_and_fresh_held_out_keys():
    import argparse

    from fjsac_jax.commands import tune
    from tuning.members import build_members

    args = tune.build_parser().parse_args(["--quick", "--control-rate", "500", "--delay", "1", "--noise",
                                           "pos=1e-3", "--torque-limit", "30"])
    settings = tune.spec_from_args(args)
    loop = settings.loop
    assert loop.noise_samples == 2 and loop.spec.control_period == pytest.approx(2e-3)
    # One period of delay halves the sampled damping loop's limit: K_v h / J_m < 1, so K_v < 0.1 / 0.002 = 50.
    assert sampling_limit(0) == pytest.approx(2.0) and sampling_limit(1) == pytest.approx(1.0)
    assert loop.k_v_sampling_limit == pytest.approx(50.0)
    start = stable_start(fj.paper_gains(), settings, fj.SimConfig(control_period=2e-3,
                                                                                            delay=1))
    np.testing.assert_allclose(start.k_v, [25.0, 25.0])
    members = build_members(settings)
    train_keys = {tuple(k) for k in np.asarray(members.train.key)}
    held_keys = {tuple(k) for k in np.asarray(members.held_out.members.key)}
    n_train = len(settings.members.train_k)
    assert len(train_keys) == 2 * n_train  # each train member on two fixed keys of its own
    assert not train_keys & held_keys  # the held-out draws are fresh
    assert float(np.asarray(members.train.loop.noise_pos)[0]) == 1e-3
    # The same settings give the same keys (a deterministic loss), another seed others.
    again = build_members(tune.spec_from_args(args))
    np.testing.assert_array_equal(np.asarray(again.train.key), np.asarray(members.train.key))
    other = build_members(tune.spec_from_args(argparse.Namespace(**{**vars(args), "seed": 1})))
    assert not {tuple(k) for k in np.asarray(other.train.key)} & train_keys


def test_the_draws_are_standard_normal_independent_and_held():
    """What the generator promises: N(0, 1), uncorrelated numbers and streams, one disturbance per hold."""
    steps, hold = 60_000, 0.05
    noise, dist = fj.loop_draws(jax.random.PRNGKey(11), steps, 2, 1e-3, hold)
    n = noise.shape[0]
    assert noise.shape == (30_000, 6) and dist.shape == (steps, 2)
    # Moments of every entry, within four standard errors.
    assert np.all(np.abs(noise.mean(axis=0)) < 4 / np.sqrt(n))
    assert np.all(np.abs(noise.std(axis=0) - 1) < 4 / np.sqrt(2 * n))
    p2 = 2 * 0.0227501  # P(|ν| > 2) of the standard normal
    assert abs(np.mean(np.abs(noise) > 2) - p2) < 4 * np.sqrt(p2 * (1 - p2) / noise.size)
    # No correlation between entries, between instants, or with the disturbance stream.
    corr = np.corrcoef(np.concatenate([noise[:-1], noise[1:]], axis=1), rowvar=False)
    assert np.max(np.abs(corr - np.eye(12))) < 4 / np.sqrt(n)
    # The disturbance: constant over each 50-step hold, a fresh N(0, 1) pair for each.
    blocks = dist.reshape(-1, 50, 2)
    np.testing.assert_array_equal(blocks, np.broadcast_to(blocks[:, :1], blocks.shape))
    per_hold = blocks[:, 0]
    assert np.all(np.abs(per_hold.mean(axis=0)) < 4 / np.sqrt(len(per_hold)))
    assert np.all(np.abs(per_hold.std(axis=0) - 1) < 4 / np.sqrt(2 * len(per_hold)))
    assert np.all(np.abs(np.diff(per_hold, axis=0)) > 0)
    assert abs(np.corrcoef(per_hold[:, 0], noise[::25, 0][: len(per_hold)])[0, 1]) < 4 / np.sqrt(len(per_hold))
    # The same numbers in a float32 run.
    noise32, dist32 = fj.loop_draws(jax.random.PRNGKey(11), 1000, 2, 1e-3, hold, dtype=jnp.float32)
    np.testing.assert_array_equal(noise32, noise[:500].astype(np.float32))
    np.testing.assert_array_equal(dist32, dist[:1000].astype(np.float32))


@pytest.mark.xdist_group("loop")
def test_recording_and_batching_do_not_change_a_sampled_run(monkeypatch):
    """Rows every 7th step (control every 2nd, a horizon that ends mid-period), small draw chunks, a batch."""
    sim = importlib.import_module("fjsac_jax.simulate")  # the module (fj.simulate is the function)
    scan = importlib.import_module("fjsac_jax.scan")

    settings = fj.loop_settings(**NOISE, **DIST, torque_limit=[4.0, 2.0])
    gains = fj.paper_gains()._replace(k_v=40.0)
    every = fj.SimConfig(duration=0.301, control_period=2e-3, delay=1, record_gains=True)
    sparse = every.replace(save_every=7)
    keys = jnp.stack([jax.random.PRNGKey(5), jax.random.PRNGKey(6)])
    full = fj.simulate(fj.default_plant(K), gains, every, loop=settings, key=keys[0])
    monkeypatch.setattr(scan, "DRAW_BUDGET", 6)  # draws made 6 steps at a time: a fresh program
    p, g, trajectory, reference = prepare(fj.default_plant(K), gains, sparse, None, None)
    fresh = jax.jit(sim.rollout, static_argnames=("static",))
    decimated = fresh(System(p, g, reference, trajectory, sparse.dt, sparse.divergence_bound, settings),
                      static_config(sparse), keys[0])
    monkeypatch.undo()
    batch = fj.simulate_batch(fj.plant_batch(stiffness=[K, 2 * K]), gains, sparse, loop=settings, key=keys)
    assert full.y.shape == (301, 4) and decimated.y.shape == (43, 4)
    for name in ("y", "y_m", "tau", "q", "q_m", "adaptive_gains", "t"):
        a, b = np.asarray(getattr(full, name))[::7], np.asarray(getattr(decimated, name))
        np.testing.assert_allclose(b, a, atol=1e-12, rtol=0, err_msg=name)
        np.testing.assert_allclose(np.asarray(getattr(batch, name))[0], b, atol=1e-12, rtol=0, err_msg=name)
    assert np.max(np.abs(np.asarray(batch.y[1]) - np.asarray(batch.y[0]))) > 1e-6


@pytest.mark.xdist_group("loop")
def test_a_sweep_keeps_the_control_instants_when_its_time_chunk_is_not_a_whole_number_of_periods():
    """3 ms control and 1 000-step metric chunks: the chunks must still start on control instants."""
    plants = fj.plant_batch(stiffness=[300.0, 600.0])
    loop = fj.loop_settings(**NOISE, **DIST, torque_limit=30.0)
    keys = np.stack([np.asarray(jax.random.PRNGKey(i)) for i in (8, 9)])
    scenario = fj.with_loop(fj.scenario_grid(plants, [fj.square_trajectory()]), loop, keys=keys)
    # K_v = 20: under the limit 2 sin(π/6) J_m / h = 33 of 3 ms with one period of delay.
    gains = fj.paper_gains()._replace(k_v=20.0)
    config = fj.SimConfig(duration=DURATION, control_period=3e-3, delay=1)
    swept = fj.sweep(scenario, gains, config, time_chunk=1000).metrics
    direct = jax.vmap(fj.compute_metrics)(fj.simulate_batch(scenario, gains, config))
    assert not np.any(swept.diverged)
    np.testing.assert_allclose(swept.model_error_rms, np.asarray(direct.model_error_rms), rtol=1e-9)
    np.testing.assert_allclose(swept.torque_peak, np.asarray(direct.torque_peak), rtol=1e-9)


def test_a_loop_spec_is_the_ideal_loop_only_without_rate_delay_noise_or_limit_and_survives_json():
    import argparse

    from fjsac_jax.options import loop_from_args

    assert fj.LoopSpec().ideal and fj.LoopSpec(settings=fj.ideal_loop()).ideal
    sampled = fj.LoopSpec(2e-3, 1, settings=fj.loop_settings(noise_pos=1e-3, torque_limit=[30.0, 20.0]))
    for loop in (fj.LoopSpec(2e-3), fj.LoopSpec(delay=1), fj.LoopSpec(settings=fj.loop_settings(torque_limit=5.0)),
                 sampled):
        assert not loop.ideal
        assert fj.LoopSpec.from_json(json.loads(json.dumps(loop.to_json()))) == loop
    assert sampled.torque_limit == (30.0, 20.0) and fj.LoopSpec(2e-3).torque_limit is None
    config = sampled.config(fj.SimConfig(duration=1.0))
    assert (config.control_every, config.delay, config.hold_command) == (2, 1, False)
    assert "control every 2 ms (500 Hz), delay 1 period(s)" in sampled.describe(1e-3)
    flags = dict(noise=None, disturbance=None, torque_limit=None, delay=0, seed=0)
    every_step, _ = loop_from_args(argparse.Namespace(control_rate=1000.0, **flags), 1e-3)
    assert every_step.ideal  # one control instant per integration step is the ideal loop's rate
    half, _ = loop_from_args(argparse.Namespace(control_rate=500.0, **flags), 1e-3)
    assert half.control_period == pytest.approx(2e-3) and not half.ideal


def test_simulate_takes_the_whole_loop_as_one_loop_spec():
    settings = fj.loop_settings(**NOISE, torque_limit=20.0)
    spec = fj.LoopSpec(2e-3, 1, settings=settings)
    config = fj.SimConfig(duration=0.3)
    key = jax.random.PRNGKey(4)
    whole = fj.simulate(fj.default_plant(K), fj.paper_gains()._replace(k_v=40.0), config, loop=spec, key=key)
    halves = fj.simulate(fj.default_plant(K), fj.paper_gains()._replace(k_v=40.0),
                         config.replace(control_period=2e-3, delay=1), loop=settings, key=key)
    for name in ("y", "tau", "q_m"):
        np.testing.assert_array_equal(np.asarray(getattr(whole, name)), np.asarray(getattr(halves, name)))
    batch = fj.simulate_batch(fj.plant_batch(stiffness=[K, 2 * K]), fj.paper_gains()._replace(k_v=40.0), config,
                              loop=spec, key=key)
    np.testing.assert_allclose(np.asarray(batch.y[0]), np.asarray(whole.y), atol=EXACT_TOL, rtol=0)  # batch-last
    ideal = fj.simulate(fj.default_plant(K), fj.paper_gains(), config, loop=fj.LoopSpec())
    np.testing.assert_array_equal(np.asarray(ideal.y), np.asarray(fj.simulate(fj.default_plant(K), fj.paper_gains(),
                                                                              config).y))
