"""Identification from logs a real loop writes: sampled, delayed, noisy, disturbed, saturating (NumPy-made logs)."""

import json

import jax
import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.commands import identify
from fjsac_jax.logs import RunLog, load_log, save_log
from fjsac_jax.numpy_reference import reference_simulate

#: The true arm: both stiffnesses and the payload off the SPEC values.
TRUE = {"k1": 430.0, "k2": 540.0, "payload": 0.6}
NAMES = ["k1", "k2", "payload"]
#: The paper's DSAC gains (SPEC §5) with K_v = 15: K_v h / J_m = 0.3 at 500 Hz, well inside the sampled limit.
GAINS = {"gamma_pe": [80, 80, 50, 50], "gamma_ie": [120, 120, 150, 150], "gamma_px": [0.1, 0.1, 2, 2],
         "gamma_ix": [0.2, 0.2, 2, 2], "gamma_pu": [0.1, 0.1, 2, 2], "gamma_iu": [0.2, 0.2, 2, 2],
         "sigma_e": [0.75, 0.75, 0.15, 0.15], "sigma_x": [0.9, 0.9, 0.4, 0.4], "sigma_u": [0.9, 0.9, 0.4, 0.4],
         "k_v": [15.0, 15.0]}
#: The realistic loop: in-loop noise σ (position, velocity, motor velocity), disturbance σ and hold, limit.
LOOP_NOISE, DISTURBANCE, HOLD, LIMIT = (1e-3, 1e-2, 1e-2), 0.5, 0.05, 30.0
#: Log noise on the sensors the controller does not use (motor angles, torques).
LOG_NOISE = {"qm1": 1e-4, "qm2": 1e-4, "tau1": 0.05, "tau2": 0.05}
RATE = 100


def realistic_log(seed: int, duration: float, every: int = 2, delay: int = 1, k_v: float = 15.0) -> RunLog:
    """A 100 Hz log of the true arm on a sampled, delayed, noisy, disturbed, limited loop (NumPy reference).

    x, y are what the controller measured (the noisy samples it acted on); q_m and τ (held, clipped) carry
    log noise of their own.
    """
    rng = np.random.default_rng(seed)
    steps = round(duration / 1e-3) + 1
    instants = steps // every + 1
    noise = rng.standard_normal((instants, 6))
    dist = np.repeat(rng.standard_normal((steps // round(HOLD / 1e-3) + 1, 2)), round(HOLD / 1e-3), axis=0)[:steps]
    ref = reference_simulate((TRUE["k1"], TRUE["k2"]), gains={**GAINS, "k_v": [k_v, k_v]}, duration=steps * 1e-3,
                             payload_mass=TRUE["payload"], control_every=every, delay=delay, noise=noise,
                             noise_sigma=LOOP_NOISE, disturbance=dist, disturbance_sigma=DISTURBANCE,
                             torque_limit=(LIMIT, LIMIT))
    rows = np.arange(0, steps, round(1000 / RATE))
    measured = ref["y"][:, :2] + LOOP_NOISE[0] * noise[np.arange(steps) // every, :2]
    columns = {"x": measured[rows, 0], "y": measured[rows, 1]}
    for c, (field, j) in {"qm1": ("q_m", 0), "qm2": ("q_m", 1), "tau1": ("tau", 0), "tau2": ("tau", 1)}.items():
        columns[c] = ref[field][rows, j] + LOG_NOISE[c] * rng.standard_normal(len(rows))
    return RunLog(ref["t"][rows], columns, f"seed {seed}")


@pytest.fixture(scope="module")
def gains_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("gains") / "gains.json"
    fj.save_gains(path, fj.paper_gains("DSAC")._replace(k_v=np.array([15.0, 15.0])), "DSAC")
    return path


@pytest.fixture(scope="module")
def realistic_csv(tmp_path_factory):
    """24 s of the square (past the first corner) from the realistic loop, as a CSV."""
    log = realistic_log(7, 24.0)
    path = tmp_path_factory.mktemp("log") / "real.csv"
    save_log(path, log.t, log.columns)
    return path


@pytest.mark.xdist_group("identify")
def test_a_realistic_loop_log_is_identified_with_honest_errors(realistic_csv, gains_file, tmp_path):
    out = tmp_path / "id"
    assert identify.main(["--log", str(realistic_csv), "--gains", str(gains_file), "--control-rate", "500",
                          "--delay", "1", "--torque-limit", "30", "--out", str(out)]) == 0
    report = json.loads((out / "identification.json").read_text())
    est = report["estimates"]
    assert report["method_used"] == "shooting", "a noisy loop's log is not explained by the noise-free replay"
    for name in ("k1", "k2"):
        assert abs(est[name]["value"] / TRUE[name] - 1) < 0.01, (name, est[name])
    assert abs(est["payload"]["value"] - TRUE["payload"]) < 0.03, est["payload"]
    for name, truth in TRUE.items():
        assert abs(est[name]["value"] - truth) <= 3 * est[name]["std_error"], (name, est[name])
    # The residual is the position sensors' noise, and nothing in it follows the torque.
    for column in ("x", "y"):
        assert 0.8e-3 < report["noise"][column] < 1.25e-3, report["noise"]
    assert not report["residual_analysis"]["flags"], report["residual_analysis"]["flags"]
    # The lossless arm gets no §1b term, the motors' friction included: the disturbance is not taken for it.
    tested = {t["name"]: t for t in report["selection"]["terms"]}
    assert {"motor_coulomb1", "motor_coulomb2", "joint_damping1", "stiffness_cubic2"} <= set(tested)
    assert not [n for n, t in tested.items() if t["kept"]], tested
    # The replay check ran the stated delay and its neighbours; the stated one fits best.
    delays = [c["delay"] for c in report["loop_check"]["candidates"]]
    assert delays == [0, 1, 2] and report["loop_check"]["best"] == 1
    assert (out / "residuals.png").exists() and (out / "fit.png").exists()
    md = (out / "identification.md").read_text()
    assert "control every 2 ms (500 Hz), delay 1 period(s), torque limit [30.0, 30.0] N·m" in md
    assert "| 1 (used) |" in md


@pytest.mark.xdist_group("identify")
def test_a_log_cut_from_a_moving_arm_is_identified_as_well(realistic_csv):
    """Shooting needs no rest at the first sample: 12 s from a moving arm do as well as the first 12 s from rest."""
    from fjsac_jax.identify import equation_error_start, start_values
    from fjsac_jax.shooting import fit_shooting, make_shooting_problem, make_windows

    full = load_log(realistic_csv)

    def part(start, end):
        keep = (full.t >= start - 1e-9) & (full.t < end - 1e-9)
        return RunLog(full.t[keep] - start, {c: v[keep] for c, v in full.columns.items()}, f"{start}-{end} s")

    base = fj.default_plant()
    truth = np.array([TRUE[n] for n in NAMES])
    fits = []
    rest, moving = part(0.0, 12.0), part(12.0, 24.0)
    speed = np.hypot(*(np.mean(np.diff(moving.columns[c][:11])) / 0.01 for c in ("x", "y")))
    assert speed > 0.5, speed  # the arm is at full speed on the path at the cut log's first sample
    for log in (rest, moving):
        first = equation_error_start(base, NAMES, log, start_values(base, NAMES))
        fit = fit_shooting(make_shooting_problem(base, NAMES, make_windows(base, log, 1e-3), 1e-3), first.values)
        assert np.all(np.abs(fit.values - truth) <= 3 * fit.std_errors), (log.source, fit.values, fit.std_errors)
        assert np.all(np.abs(fit.values[:2] / truth[:2] - 1) < 0.02), (log.source, fit.values)
        fits.append(fit)
    from_rest, from_moving = fits
    assert np.all(from_moving.std_errors < 3 * from_rest.std_errors), (from_rest.std_errors, from_moving.std_errors)


@pytest.mark.xdist_group("identify")
def test_coverage_over_noise_seeds_on_the_realistic_loop():
    """Reduced coverage study (docs/identification.md has the full one): 6 logs that differ in their seeds."""
    from fjsac_jax.identify import equation_error_start, start_values
    from fjsac_jax.shooting import fit_shooting, make_shooting_problem, make_windows

    base = fj.default_plant()
    truth = np.array([TRUE[n] for n in NAMES])
    values, errors = [], []
    for seed in range(6):
        log = realistic_log(100 + seed, 20.0)
        first = equation_error_start(base, NAMES, log, start_values(base, NAMES))
        fit = fit_shooting(make_shooting_problem(base, NAMES, make_windows(base, log, 1e-3), 1e-3), first.values)
        values.append(fit.values)
        errors.append(fit.std_errors)
    values, errors = np.array(values), np.array(errors)
    within = np.mean(np.abs(values - truth) <= 2 * errors, axis=0)
    spread = np.std(values, axis=0, ddof=1)
    median = np.median(errors, axis=0)
    assert np.all(within >= 4 / 6), (within, values, errors)
    assert np.all(median <= 3 * spread) and np.all(median >= spread / 3), (median, spread)
    assert np.all(np.abs(values[:, :2] / truth[:2] - 1) < 0.01) and np.all(np.abs(values[:, 2] - truth[2]) < 0.03)


def test_white_level_reads_the_noise_of_a_smooth_signal():
    from fjsac_jax.shooting import white_level

    t = np.arange(0.0, 60.0, 0.01)
    smooth = np.stack([0.3 * np.sin(0.7 * t) + 0.01 * t**2, np.cos(1.3 * t)], axis=1)
    sigma = np.array([1e-4, 3e-4])
    noisy = smooth + sigma * np.random.default_rng(3).standard_normal(smooth.shape)
    np.testing.assert_allclose(white_level(noisy), sigma, rtol=0.05)
    assert np.all(white_level(smooth) < 1e-6)  # the motion itself: its sixth differences vanish


@pytest.mark.xdist_group("identify")
def test_the_encoders_noise_carried_through_the_drive_is_the_spread_of_refits():
    """The link side's input-noise covariance (linearised, random probes) against refits under fresh noise.

    One exact motion, its motor angles logged with fresh noise each time (the outputs nearly exact): the
    estimates' spread over the refits is what the noise in the drive does to them.
    """
    from fjsac_jax import shooting as sh
    from fjsac_jax.named import internal_slope, to_internal

    ref = reference_simulate((TRUE["k1"], TRUE["k2"]), gains=GAINS, duration=8.01, payload_mass=TRUE["payload"])
    rows = np.arange(0, 8001, 10)
    clean = {"x": ref["y"][rows, 0], "y": ref["y"][rows, 1], "qm1": ref["q_m"][rows, 0], "qm2": ref["q_m"][rows, 1]}
    base, truth, sigma = fj.default_plant(), np.array([TRUE[n] for n in NAMES]), 2e-4
    fits = []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        columns = {c: v + (sigma if c.startswith("qm") else 1e-5) * rng.standard_normal(v.shape)
                   for c, v in clean.items()}
        problem = sh.make_shooting_problem(base, NAMES, sh.make_windows(base, RunLog(ref["t"][rows], columns, ""),
                                                                        1e-3), 1e-3)
        fits.append((sh.fit_shooting(problem, truth), problem))
    spread = np.std([f.values for f, _ in fits], axis=0, ddof=1)
    fit, problem = fits[0]
    np.testing.assert_allclose(problem.windows.drive_noise, sigma, rtol=0.15)
    u = to_internal(NAMES, fit.values)
    pred, ju, jd = (np.asarray(a) for a in problem.jacobian(u, fit.delta))
    noise = np.array([fit.noise[c] for c in problem.windows.columns])
    _, a, b = sh._weighted(pred, ju, jd, problem.windows, noise)
    modelled = np.sqrt(np.diag(sh._input_noise_covariance(problem, u, fit.delta, a, b, noise)))
    modelled *= np.abs(internal_slope(NAMES, fit.values))
    assert np.all(modelled > 0.6 * spread) and np.all(modelled < 1.6 * spread), (modelled, spread)
    assert np.all(fit.std_errors >= modelled * (1 - 1e-9))  # the reported errors include it


@pytest.mark.xdist_group("identify")
def test_delay_auto_finds_two_periods_at_250_hz():
    from fjsac_jax.identify import LoggedRun
    from fjsac_jax.loopcheck import AUTO_DELAYS, replay_check

    log = realistic_log(3, 10.0, every=4, delay=2, k_v=7.5)
    base = fj.default_plant()
    gains = fj.paper_gains("DSAC")._replace(k_v=np.array([7.5, 7.5]))
    trajectory = fj.path_from_option("square", float(log.t[-1]), base)
    stated = fj.LoopSpec(4e-3, 0, settings=fj.loop_settings(torque_limit=LIMIT))
    check = replay_check(base, NAMES, np.array([TRUE[n] for n in NAMES]) * [1.01, 0.99, 1.0],
                         LoggedRun(log, gains, "DSAC", trajectory, loop=stated), AUTO_DELAYS)
    scores = {c["delay"]: c["score"] for c in check["candidates"]}
    assert check["best"] == 2 and sorted(scores) == list(AUTO_DELAYS), scores


def test_the_logged_positions_are_what_the_controller_measured(tmp_path, gains_file):
    """fjsac-simulate --log on a noisy loop: x, y are the controller's samples (reference + the same draws)."""
    from fjsac_jax.commands import simulate as cli

    path = tmp_path / "run.csv"
    args = ["--plant", str(tmp_path / "arm.json"), "--gains", str(gains_file), "--duration", "1.0",
            "--control-rate", "500", "--delay", "1", "--noise", "pos=1e-3,vel=1e-2", "--seed", "5",
            "--log", str(path), "--log-rate", "250", "--log-start", "0.2", "--log-noise", "angle=1e-4"]
    (tmp_path / "arm.json").write_text(json.dumps({"stiffness": [TRUE["k1"], TRUE["k2"]],
                                                   "payload_mass": TRUE["payload"]}))
    assert cli.main(args) == 0
    log = load_log(path)
    noise, _ = fj.loop_draws(jax.random.PRNGKey(5), 1000, 2, 1e-3, 0.05)
    ref = reference_simulate((TRUE["k1"], TRUE["k2"]), gains=GAINS, duration=1.0, payload_mass=TRUE["payload"],
                             control_every=2, delay=1, noise=noise, noise_sigma=(1e-3, 1e-2, 0.0))
    steps = np.arange(200, 1000, 4)  # from 0.2 s, every 4 ms: each a control instant
    np.testing.assert_allclose(log.t, (steps - 200) * 1e-3, atol=1e-12)
    measured = ref["y"][steps, :2] + 1e-3 * noise[steps // 2, :2]
    np.testing.assert_allclose(np.stack([log.columns["x"], log.columns["y"]], axis=1), measured, atol=1e-9)
    # The motor angles carry the log noise (a sensor the controller does not use), the torque the held one.
    assert 0.5e-4 < np.std(log.columns["qm1"] - ref["q_m"][steps, 0]) < 2e-4
    np.testing.assert_allclose(log.columns["tau1"], ref["tau"][steps, 0], atol=1e-8)


def test_rate_warnings_catch_a_torque_that_steps_between_the_stated_instants():
    from fjsac_jax.loopcheck import rate_warnings

    t = np.arange(400) * 1e-3
    rng = np.random.default_rng(0)
    held = np.repeat(rng.standard_normal((100, 2)), 4, axis=0)  # a 250 Hz controller logged at 1 kHz
    log = RunLog(t, {"x": t, "tau1": held[:, 0], "tau2": held[:, 1]}, "log")
    assert rate_warnings(log, fj.LoopSpec(4e-3), 1e-3) == []
    warned = rate_warnings(log, fj.LoopSpec(8e-3), 1e-3)  # stated 125 Hz: the torque changes inside each stated period
    assert len(warned) == 1 and "faster than stated" in warned[0]
    uneven = RunLog(np.concatenate([t[:10], t[10:] + 5e-4]), log.columns, "log")
    assert "not evenly spaced" in rate_warnings(uneven, fj.LoopSpec(), 1e-3)[0]


def test_residual_analysis_flags_structure_and_passes_white_noise():
    from fjsac_jax.residuals import correlation_analysis

    rng = np.random.default_rng(1)
    g, s = 20, 200
    white, drive = rng.standard_normal((g, s, 1)), rng.standard_normal((g, s, 1))
    ar, u = np.zeros((g, s, 1)), np.zeros((g, s, 1))  # a coloured residual, a slowly varying input
    for i in range(1, s):
        ar[:, i] = 0.8 * ar[:, i - 1] + white[:, i]
        u[:, i] = 0.9 * u[:, i - 1] + drive[:, i]
    lagged = np.concatenate([np.zeros((g, 3, 1)), u[:, : s - 3]], axis=1) + white  # follows the input 3 samples late
    mask = np.ones((g, s))
    result = correlation_analysis(np.concatenate([white, ar, lagged], axis=2), mask, ["w", "ar", "lag"], u, ["u"])
    assert result["columns"]["w"]["flags"] == []
    assert any("not white" in f for f in result["columns"]["ar"]["flags"])
    assert any("3 samples earlier" in f for f in result["columns"]["lag"]["flags"])


def test_the_cluster_covariance_holds_for_clustered_errors():
    """Regression with errors shared inside clusters: white-noise errors are too small, cluster-robust ones are not."""
    from fjsac_jax.identify import cluster_covariance

    rng = np.random.default_rng(2)
    g, k = 30, 40
    x = rng.standard_normal((g, k, 2)) + rng.standard_normal((g, 1, 2))  # regressors that vary by cluster too
    estimates, jack, white = [], [], []
    for _ in range(300):
        e = rng.standard_normal((g, 1)) + 0.3 * rng.standard_normal((g, k))  # mostly a shared cluster error
        y = x @ np.array([1.0, -2.0]) + e
        a, r_all = x.reshape(-1, 2), y.reshape(-1)
        beta = np.linalg.lstsq(a, r_all, rcond=None)[0]
        res = (r_all - a @ beta).reshape(g, k)
        estimates.append(beta)
        jack.append(np.sqrt(np.diag(cluster_covariance(list(x), list(res)))))
        white.append(np.sqrt(np.diag(np.linalg.inv(a.T @ a)) * np.sum(res**2) / (g * k - 2)))
    spread = np.std(estimates, axis=0)
    assert np.all(np.abs(np.median(jack, axis=0) / spread - 1) < 0.25), (np.median(jack, axis=0), spread)
    assert np.all(np.median(white, axis=0) < 0.5 * spread)


@pytest.mark.parametrize("extra, words", [
    (["--delay", "two"], "--delay must be a whole number"),
    (["--window", "-1"], "--window must be a time > 0"),
    (["--fit", "k1", "motor_inertia", "--method", "shooting"], None),
    (["--control-rate", "300"], "whole multiple of dt"),
])
def test_bad_loop_flags_are_refused_in_one_line(tmp_path, capsys, extra, words):
    log = tmp_path / "run.csv"
    log.write_text("t,x,y,qm1,qm2\n" + "".join(f"{i / 100},{6.3},{-6.3},0,-1.57\n" for i in range(600)))
    out = tmp_path / "id"
    code = identify.main(["--log", str(log), "--out", str(out), *extra])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1 and not out.exists(), err
    assert (words or "needs the logged torques tau1, tau2") in err


def test_the_replay_is_kept_only_where_it_is_white_and_agrees_with_shooting():
    from fjsac_jax.loopcheck import replay_rejected

    rng = np.random.default_rng(3)
    white = 1e-3 * rng.standard_normal((3000, 2))
    drift = np.cumsum(white, axis=0) * 0.05 + white  # what a replay of a noisy loop leaves
    shooting = (np.array([420.0, 560.0, 0.5]), np.array([0.3, 1.5, 0.002]))
    close, far = np.array([420.2, 559.0, 0.501]), np.array([420.2, 548.0, 0.501])
    assert replay_rejected(NAMES, shooting, close, white, ["x", "y"]) is None
    assert "not white" in replay_rejected(NAMES, shooting, close, drift, ["x", "y"])
    assert "k2 548 is 8.0 standard errors" in replay_rejected(NAMES, shooting, far, white, ["x", "y"])
