"""The transmission as harmonic drives build it (SPEC §1b): simulated, checked, identified."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax import named
from fjsac_jax.commands import identify
from fjsac_jax.dynamics import plant_derivative, rk4_step, total_energy
from fjsac_jax.logs import save_log
from fjsac_jax.numpy_reference import reference_simulate
from fjsac_jax.params import is_lossless
from fjsac_jax.simulate import _rollout_jit, prepare
from fjsac_jax.system import System, static_config

from .conftest import REFERENCE_TOL

#: A harmonic drive's terms, different per joint: a spring 20-35 % stiffer at 0.05 rad, damping,
#: bearing and motor friction (Coulomb 3 % of a 30 N·m limit).
TERMS = {"stiffness_cubic": [18000.0, 12000.0], "joint_damping": [0.9, 0.7], "link_viscous": [0.3, 0.2],
         "motor_viscous": [0.4, 0.25], "motor_coulomb": [0.9, 0.8], "coulomb_velocity": [0.02, 0.015]}
K = (430.0, 540.0)
DURATION = 3.0
#: Low K_v: inside the sampled motor loop's limit at 500 Hz with one period of delay (docs/loop.md).
LOW_KV = fj.paper_gains("DSAC")._replace(k_v=np.array([15.0, 15.0]))


def _arm(terms=TERMS, stiffness=K, payload=0.0):
    return fj.validate_plant(fj.default_plant(list(stiffness), payload)._replace(
        **{name: np.broadcast_to(np.asarray(v, float), (2,)).copy() for name, v in terms.items()}))


def test_each_term_changes_the_run_and_the_whole_matches_the_numpy_reference_on_both_loops():
    ideal = fj.simulate(_arm(), fj.paper_gains(), fj.SimConfig(duration=DURATION))
    ref = reference_simulate(K, duration=DURATION, transmission=TERMS)
    lossless = reference_simulate(K, duration=DURATION)
    for name in ("y", "y_m", "q", "q_m", "tau"):
        np.testing.assert_allclose(np.asarray(getattr(ideal, name)), ref[name], atol=REFERENCE_TOL, err_msg=name)
    assert np.max(np.abs(ref["q_m"] - lossless["q_m"])) > 1e-3  # the terms matter on this horizon
    sampled = fj.simulate(_arm(), LOW_KV, fj.SimConfig(duration=DURATION, control_period=0.002, delay=1),
                          loop=fj.loop_settings(torque_limit=30.0))
    ref = reference_simulate(K, gains=fj.gains_to_dict(LOW_KV, "DSAC"), duration=DURATION, control_every=2,
                             delay=1, torque_limit=(30.0, 30.0), transmission=TERMS)
    for name in ("y", "q", "q_m"):
        np.testing.assert_allclose(np.asarray(getattr(sampled, name)), ref[name], atol=REFERENCE_TOL, err_msg=name)
    assert not bool(sampled.diverged)


def test_zero_terms_are_spec_1_exactly_with_or_without_the_terms_in_the_program():
    plant = fj.default_plant(list(K))
    assert is_lossless(plant) and not is_lossless(_arm())
    config = fj.SimConfig(duration=1.0)
    plant_, gains, trajectory, reference = prepare(plant, fj.paper_gains(), config, None, None)
    system = System(plant_, gains, reference, trajectory, config.dt, config.divergence_bound)
    without = _rollout_jit(system, static_config(config, plant=plant_))
    kept = _rollout_jit(system, static_config(config))
    assert not static_config(config, plant=plant_).losses and static_config(config).losses
    for name in ("y", "q_m", "tau"):
        np.testing.assert_array_equal(np.asarray(getattr(without, name)), np.asarray(getattr(kept, name)))


def test_energy_is_conserved_by_the_cubic_spring_and_only_taken_by_the_losses():
    def energy_track(terms):
        plant = jax.tree_util.tree_map(jnp.asarray, _arm(terms))
        x0 = jnp.array([0.1, -1.4, 0.5, -0.3, 0.05, -1.45, -0.2, 0.4])

        def step(x, _):
            x = rk4_step(lambda s: plant_derivative(plant, s, jnp.zeros(2)), x, 1e-4)
            return x, total_energy(plant, x)

        return np.asarray(jax.lax.scan(step, x0, None, length=20000)[1])

    spring = energy_track({"stiffness_cubic": [18000.0, 12000.0]})
    assert np.ptp(spring) < 1e-8 * spring[0]
    lossy = energy_track(TERMS)
    assert np.all(np.diff(lossy) <= 1e-12 * lossy[0]) and lossy[-1] < 0.9 * lossy[0]


def test_terms_stay_differentiable_and_traced_terms_keep_them_in_the_program():
    config = fj.SimConfig(duration=0.5)

    def final_qm(damping):
        plant = fj.default_plant(list(K))._replace(joint_damping=jnp.stack([damping, damping]))
        return fj.simulate(plant, fj.paper_gains(), config).q_m[-1, 0]

    grad = float(jax.grad(final_qm)(jnp.asarray(0.8)))
    h = 1e-4
    fd = (float(final_qm(jnp.asarray(0.8 + h))) - float(final_qm(jnp.asarray(0.8 - h)))) / (2 * h)
    assert grad != 0.0 and abs(grad - fd) <= 1e-6 * max(abs(fd), 1e-9) + 1e-10


def test_plant_files_take_the_terms_by_name_and_refuse_bad_ones(tmp_path):
    path = tmp_path / "arm.json"
    fj.save_plant(path, _arm(payload=0.4))
    back = fj.load_plant(path)
    for name, value in TERMS.items():
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), value)
    assert "joint_damping" not in json.loads(json.dumps(fj.plant_to_dict(fj.default_plant())))
    assert float(fj.plant_from_dict({"joint_damping": 0.5}).joint_damping[1]) == 0.5  # a scalar for both joints
    bad = {"joint_damping": -0.1, "coulomb_velocity": 0.0, "motor_coulomb": [1.0, float("nan")],
           "stiffness_quartic": 1.0}
    for name, value in bad.items():
        with pytest.raises(ValueError, match=name):
            fj.plant_from_dict({name: value})
    with pytest.raises(ValueError, match=r"coulomb_velocity >= 0\.0[0-9]* rad/s"):
        fj.simulate(_arm({"motor_coulomb": 3.0, "coulomb_velocity": 0.01}), fj.paper_gains(),
                    fj.SimConfig(duration=0.1))


def test_simulate_refuses_a_coulomb_slope_the_step_cannot_run_in_one_line_and_writes_nothing(tmp_path):
    arm = tmp_path / "arm.json"
    arm.write_text(json.dumps({"motor_coulomb": 2.0, "coulomb_velocity": 0.005}))
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "fjsac_jax.commands.simulate", "--plant", str(arm), "--duration",
                           "1", "--out", str(out), "--log", str(tmp_path / "run.csv")], capture_output=True, text=True)
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "coulomb_velocity >= 0.01 rad/s" in done.stderr
    assert not out.exists() and not (tmp_path / "run.csv").exists()


def test_named_loss_parameters_tie_both_joints_or_set_one():
    base = fj.default_plant()
    both = named.with_values(base, ["joint_damping", "motor_coulomb2"], np.array([0.6, 1.5]))
    np.testing.assert_array_equal(np.asarray(both.joint_damping), [0.6, 0.6])
    np.testing.assert_array_equal(np.asarray(both.motor_coulomb), [0.0, 1.5])
    with pytest.raises(ValueError, match="same plant entry"):
        named.check_names(["joint_damping", "joint_damping1"], "--fit")
    assert named.may_be_zero("stiffness_cubic1") and not named.may_be_zero("k1")
    assert named.motor_side(["k1", "motor_coulomb"]) and not named.motor_side(["k1", "joint_damping2"])


#: The log of the identification test: an arm with a stiffening spring, joint damping and Coulomb friction at
#: the motors (no bearing or motor viscous friction), on a 500 Hz loop with one period of delay.
ARM_TERMS = {"stiffness_cubic": [20000.0, 16000.0], "joint_damping": [1.0, 0.9], "motor_coulomb": [0.9, 0.9]}
LOG_NOISE = {"x": 1e-3, "y": 1e-3, "qm1": 1e-4, "qm2": 1e-4, "tau1": 0.05, "tau2": 0.05}


@pytest.fixture(scope="module")
def lossy_log(tmp_path_factory):
    folder = tmp_path_factory.mktemp("lossy")
    gains = folder / "gains.json"
    fj.save_gains(gains, LOW_KV, "DSAC")
    ref = reference_simulate(K, gains=fj.gains_to_dict(LOW_KV, "DSAC"), duration=30.0, control_every=2, delay=1,
                             torque_limit=(30.0, 30.0), payload_mass=0.5, transmission=ARM_TERMS)
    rng = np.random.default_rng(5)
    rows = np.arange(0, len(ref["t"]), 10)
    signals = {"x": ref["y"][:, 0], "y": ref["y"][:, 1], "qm1": ref["q_m"][:, 0], "qm2": ref["q_m"][:, 1],
               "tau1": ref["tau"][:, 0], "tau2": ref["tau"][:, 1]}
    columns = {c: v[rows] + LOG_NOISE[c] * rng.standard_normal(len(rows)) for c, v in signals.items()}
    save_log(folder / "run.csv", ref["t"][rows], columns)
    return folder


def test_the_default_fit_finds_the_arms_terms_and_no_others(lossy_log):
    out = lossy_log / "identify"
    code = identify.main(["--log", str(lossy_log / "run.csv"), "--gains", str(lossy_log / "gains.json"),
                          "--control-rate", "500", "--delay", "1", "--torque-limit", "30", "--method", "shooting",
                          "--out", str(out)])
    assert code == 0
    report = json.loads((out / "identification.json").read_text())
    kept = {t["name"] for t in report["selection"]["terms"] if t["kept"]}
    assert kept == {"stiffness_cubic1", "stiffness_cubic2", "joint_damping1", "joint_damping2", "motor_coulomb1",
                    "motor_coulomb2"}
    est = report["estimates"]
    truth = {"k1": K[0], "k2": K[1], "payload": 0.5, "stiffness_cubic1": 20000.0, "stiffness_cubic2": 16000.0,
             "joint_damping1": 1.0, "joint_damping2": 0.9, "motor_coulomb1": 0.9, "motor_coulomb2": 0.9}
    for name, value in truth.items():
        # Within 10 % or 3 standard errors: a 2-SE promise holds for 95 % of seeds, not for every one.
        assert abs(est[name]["value"] - value) <= max(0.1 * value, 3 * est[name]["std_error"]), name
    for name in ("k1", "k2"):
        assert abs(est[name]["value"] - truth[name]) <= 0.01 * truth[name], name
    plant = fj.load_plant(out / "plant.json")
    assert float(plant.joint_damping[0]) == pytest.approx(est["joint_damping1"]["value"])
    assert not any("delay" in w for w in report["warnings"])  # friction is not taken for a delay
    assert "Transmission terms tested" in (out / "identification.md").read_text()


def test_a_larger_program_holds_the_other_terms_at_the_arms_values_and_gives_the_fits_own_slopes(lossy_log):
    # The term selection fits subsets of its candidates on one compiled program (the dropped terms held at the
    # arm's values): each fit must be the one a program of its own names gives.
    from fjsac_jax.logs import RunLog, load_log
    from fjsac_jax.shooting import make_shooting_problem, make_windows

    whole = load_log(lossy_log / "run.csv")
    rows = whole.t <= 8.0
    log = RunLog(whole.t[rows], {c: v[rows] for c, v in whole.columns.items()}, "")
    arm = fj.default_plant(list(K))._replace(joint_damping=np.array([0.0, 0.9]))  # a held term that is not 0
    windows = make_windows(arm, log, 1e-3)
    names = ["k1", "k2", "joint_damping1"]
    own = make_shooting_problem(arm, names, windows, 1e-3)
    shared = make_shooting_problem(arm, names, windows, 1e-3, ["k1", "payload", "joint_damping1", "k2",
                                                               "joint_damping2"])
    u = named.to_internal(names, [420.0, 550.0, 0.5])
    delta = np.random.default_rng(3).standard_normal(windows.start.shape)
    for got, want in zip(shared.jacobian(u, delta), own.jacobian(u, delta), strict=True):  # the fit's inputs
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="not all among"):
        make_shooting_problem(arm, names, windows, 1e-3, ["k1", "k2"])


@pytest.mark.parametrize("friction", [0.0, 0.9])
def test_the_motors_friction_is_not_a_disturbance_taken_for_it(friction, tmp_path):
    # A loop with a disturbance at the motors (0.5 N·m held 50 ms): the feedback puts it into the motor rate, so
    # least squares on the motor equation finds friction where there is none. The desired path as the
    # instrument does not: no friction on a lossless arm, the arm's own where it has some.
    from fjsac_jax.identify import motor_friction_iv
    from fjsac_jax.logs import load_log

    rng = np.random.default_rng(17)
    steps = 30_001
    dist = np.repeat(rng.standard_normal((steps // 50 + 1, 2)), 50, axis=0)[:steps]
    terms = {"motor_coulomb": [friction, friction]}
    ref = reference_simulate(K, gains=fj.gains_to_dict(LOW_KV, "DSAC"), duration=30.0, control_every=2, delay=1,
                             torque_limit=(30.0, 30.0), payload_mass=0.5, transmission=terms, disturbance=dist,
                             disturbance_sigma=0.5)
    rows = np.arange(0, len(ref["t"]), 10)
    signals = {"x": ref["y"][:, 0], "y": ref["y"][:, 1], "qm1": ref["q_m"][:, 0], "qm2": ref["q_m"][:, 1],
               "tau1": ref["tau"][:, 0], "tau2": ref["tau"][:, 1]}
    save_log(tmp_path / "run.csv", ref["t"][rows],
             {c: v[rows] + LOG_NOISE[c] * rng.standard_normal(len(rows)) for c, v in signals.items()})
    arm = fj.default_plant(K, payload_mass=0.5)
    estimate = motor_friction_iv(arm, load_log(tmp_path / "run.csv"), fj.square_trajectory())
    for j in range(2):
        value, se = estimate.values[j], estimate.std_errors[j]
        assert 0.0 < se < 0.05, estimate
        if friction:
            assert abs(value - friction) <= max(0.1 * friction, 2 * se), estimate
        else:
            assert value / se < 3.0, estimate  # the selection keeps a term from z = 4


def test_the_vectorizable_tanh_is_numpys_to_3_ulp_and_differentiates_as_tanh():
    from fjsac_jax.fastmath import tanh

    x = np.concatenate([np.linspace(-50.0, 50.0, 20001), np.geomspace(1e-300, 1.0, 400),
                        -np.geomspace(1e-12, 30.0, 400), [0.0]])
    got, want = np.asarray(jax.jit(tanh)(x)), np.tanh(x)
    assert np.max(np.abs(got - want) / np.spacing(np.maximum(np.abs(want), 1e-300))) <= 3.0
    assert float(jax.grad(tanh)(0.3)) == pytest.approx(1.0 - np.tanh(0.3) ** 2, rel=1e-15)


def test_motor_inertias_in_the_fit_keep_the_replay_on_an_ideal_loop_log(tmp_path):
    # The whole arm's shooting fit interpolates the logged torque, which on the ideal 1 kHz loop changes
    # between the 100 Hz samples: it is biased, so it cannot be the reference that rejects the replay.
    inertias = (0.11, 0.095)
    ref = reference_simulate(K, duration=12.0, payload_mass=0.5, motor_inertias=inertias)
    rng = np.random.default_rng(3)
    rows = np.arange(0, len(ref["t"]), 10)
    signals = {"x": ref["y"][:, 0], "y": ref["y"][:, 1], "qm1": ref["q_m"][:, 0], "qm2": ref["q_m"][:, 1],
               "tau1": ref["tau"][:, 0], "tau2": ref["tau"][:, 1]}
    save_log(tmp_path / "run.csv", ref["t"][rows],
             {c: v[rows] + LOG_NOISE[c] * rng.standard_normal(len(rows)) for c, v in signals.items()})
    out = tmp_path / "id"
    assert identify.main(["--log", str(tmp_path / "run.csv"), "--fit", "k1", "k2", "payload", "motor_inertia1",
                          "motor_inertia2", "--out", str(out)]) == 0
    report = json.loads((out / "identification.json").read_text())
    assert report["method_used"] == "replay", report["replay_rejected"]
    est = report["estimates"]
    for name, value in (("k1", K[0]), ("k2", K[1])):
        assert abs(est[name]["value"] / value - 1.0) < 5e-4, name
    for j, value in enumerate(inertias):
        assert abs(est[f"motor_inertia{j + 1}"]["value"] * 0.1 / value - 1.0) < 0.03


def test_sweeps_put_a_transmission_term_on_a_grid_axis_or_draw_it(tmp_path):
    from fjsac_jax.commands import sweep as sweep_cli

    out = tmp_path / "grid"
    assert sweep_cli.main(["--grid", "k-motor_coulomb", "--loss-range", "0", "1.5", "--grid-num", "2", "--k-min",
                           "300", "--k-max", "600", "--duration", "16", "--out", str(out)]) == 0
    data = json.loads((out / "sweep.json").read_text())
    assert data["axes"]["y_name"] == "motor_coulomb" and data["axes"]["y"] == [0.0, 1.5]
    np.testing.assert_array_equal(np.asarray(data["plants"]["motor_coulomb"])[:, 0], [0.0, 1.5, 0.0, 1.5])
    errors = np.asarray(data["gain_sets"]["paper DSAC"]["metrics"]["model_error_rms"])
    assert errors[1] != errors[0] and errors[3] != errors[2]  # the friction changes the run
    mc = tmp_path / "mc"
    assert sweep_cli.main(["--samples", "3", "--sample-losses", "joint_damping=0.2:1", "--duration", "16", "--out",
                           str(mc)]) == 0
    damping = np.asarray(json.loads((mc / "sweep.json").read_text())["plants"]["joint_damping"])
    assert damping.shape == (3, 2) and np.all((damping >= 0.2) & (damping <= 1.0))
    assert sweep_cli.main(["--grid", "k-motor_coulomb", "--out", str(out)]) == 2
    assert sweep_cli.main(["--samples", "2", "--sample-losses", "friction=0:1", "--out", str(out)]) == 2


def test_an_uncertain_box_moves_the_losses_together_in_its_guard_corners():
    from tuning.uncertainty import box_corners, parse_uncertain, samples

    corners = box_corners(4, (2, 3))
    assert corners.shape == (8, 4) and np.all(corners[:, 2] == corners[:, 3])
    box = parse_uncertain(["k1=400:440", "joint_damping1=0.7:1.1", "payload=0.4:0.6", "motor_coulomb=0.8:1"])
    guard = np.asarray(samples(box, train=6, evaluate=4, seed=0)["guard"])
    assert guard.shape == (8, 4)
    assert set(map(tuple, guard[:, [1, 3]])) == {(0.7, 0.8), (1.1, 1.0)}
    with pytest.raises(ValueError, match=">= 0"):
        parse_uncertain(["joint_damping=-0.1:1"])
