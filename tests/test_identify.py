"""Identification from a logged run: logs built with the NumPy reference (seeded noise), recovery, refusals."""

import json

import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.commands import identify
from fjsac_jax.logs import load_log, save_log
from fjsac_jax.numpy_reference import reference_simulate
from tuning.uncertainty import box_from_identification

#: The true arm of the synthetic log: both stiffnesses and the payload off the SPEC values.
TRUE = {"k1": 380.0, "k2": 610.0, "payload": 0.4}
#: Measurement noise of the log: 1 mm, 1e-4 rad, 0.05 N·m.
NOISE = {"x": 1e-3, "y": 1e-3, "qm1": 1e-4, "qm2": 1e-4, "tau1": 0.05, "tau2": 0.05}
#: Log length [s] and rate [Hz]: past the first corner of the square.
DURATION, RATE = 18.0, 100


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    """A 100 Hz log of the true arm under the paper's DSAC gains, from the NumPy reference, with noise."""
    ref = reference_simulate((TRUE["k1"], TRUE["k2"]), duration=DURATION + 0.01, payload_mass=TRUE["payload"])
    every = round(1000 / RATE)
    rows = slice(0, None, every)
    clean = {"x": ref["y"][rows, 0], "y": ref["y"][rows, 1], "qm1": ref["q_m"][rows, 0],
             "qm2": ref["q_m"][rows, 1], "tau1": ref["tau"][rows, 0], "tau2": ref["tau"][rows, 1]}
    rng = np.random.default_rng(20261215)
    noisy = {c: v + NOISE[c] * rng.standard_normal(v.shape) for c, v in clean.items()}
    path = tmp_path_factory.mktemp("log") / "run.csv"
    save_log(path, ref["t"][rows], noisy)
    return path


@pytest.mark.xdist_group("identify")
def test_three_parameters_are_recovered_within_their_standard_errors(logged_run, tmp_path):
    out = tmp_path / "id"
    assert identify.main(["--log", str(logged_run), "--out", str(out)]) == 0
    report = json.loads((out / "identification.json").read_text())
    est = report["estimates"]
    # An ideal loop's log: the noise-free replay explains it, so the fit is refined by it.
    assert report["method_used"] == "replay" and set(report["shooting_estimate"]) == set(TRUE), report["method_used"]
    for name in ("k1", "k2"):
        assert abs(est[name]["value"] / TRUE[name] - 1) < 0.01, (name, est[name])
    assert abs(est["payload"]["value"] - TRUE["payload"]) < 0.03, est["payload"]
    for name, truth in TRUE.items():
        assert abs(est[name]["value"] - truth) <= 3 * est[name]["std_error"], (name, est[name])
        assert est[name]["std_error"] > 0 and est[name]["determined"]
    # The fit estimated each column's noise close to the noise that was added.
    for column, sigma in NOISE.items():
        assert 0.7 * sigma < report["noise"][column] < 1.5 * sigma, (column, report["noise"][column])
    fitted = fj.load_plant(out / "plant.json")
    np.testing.assert_allclose(fitted.stiffness, [est["k1"]["value"], est["k2"]["value"]])
    md = (out / "identification.md").read_text()
    assert "| k1 (joint-1 stiffness) | 500 |" in md and (out / "fit.png").exists()
    # What the fit left uncertain becomes the box of a robust tune on the fitted arm.
    box = box_from_identification(out / "identification.json", fitted, sigmas=3.0)
    for name, (lo, hi) in box.items():
        assert lo < TRUE[name] < hi, (name, lo, hi)
        assert hi - lo == pytest.approx(6 * est[name]["std_error"], rel=1e-9)


@pytest.mark.parametrize("text, row, words", [
    ("x,y\n0,1\n", 1, "no column 't'"),
    ("t,speed\n0,1\n", 1, "unknown column 'speed'"),
    ("t\n0\n0.01\n", 1, "no measured column"),
    ("t,x\n0,1\n0.01,2\n0.01,3\n", 4, "not after"),
    ("t,x\n-0.5,1\n0.01,2\n", 2, "first time must be 0"),
    ("t,x\n0,1\n0.01,nan\n", 3, "finite"),
    ("t,x\n0,1\n0.01,2,3\n", 3, "expected 2 values"),
    ("t,x\n0,1\n0.01,abc\n", 3, "numbers"),
    ("t,qm1\n0,1\n0.01,180\n", 3, "degrees instead of radians"),
    ("t,x\n0,1\n0.0005,2\n", 3, "at most 1/dt"),
])
def test_bad_logs_are_refused_by_file_and_row(tmp_path, text, row, words):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=f"row {row}.*{words}|{words}") as info:
        load_log(path)
    assert str(path) in str(info.value)


def test_a_refused_run_overwrites_nothing_in_out(tmp_path, capsys):
    out = tmp_path / "id"
    out.mkdir()
    (out / "plant.json").write_text('{"stiffness": 123}')
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x\n0,1\n0.01,2\n0.005,3\n")
    assert identify.main(["--log", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "row 4" in err and "Traceback" not in err
    assert (out / "plant.json").read_text() == '{"stiffness": 123}' and sorted(p.name for p in out.iterdir()) == [
        "plant.json"]
    assert identify.main(["--log", str(bad), "--fit", "k1", "mass", "--out", str(out)]) == 2
    assert "unknown parameter 'mass'" in capsys.readouterr().err


def test_equation_error_start_lands_near_the_true_arm(logged_run):
    """The linear least-squares start (no simulation) is close enough for one whole-log fit to converge."""
    from fjsac_jax.identify import equation_error_start, start_values

    names = ["k1", "k2", "payload"]
    base = fj.default_plant()
    first = equation_error_start(base, names, load_log(logged_run), start_values(base, names))
    assert first.used, first.reason
    k1, k2, payload = first.values
    assert abs(k1 / TRUE["k1"] - 1) < 0.02 and abs(k2 / TRUE["k2"] - 1) < 0.02, first.values
    assert abs(payload - TRUE["payload"]) < 0.3, first.values
    # Without torques the equations of motion cannot be formed: the start is the plant's, and it says why.
    log = load_log(logged_run)
    no_tau = log._replace(columns={c: v for c, v in log.columns.items() if not c.startswith("tau")})
    fallback = equation_error_start(base, names, no_tau, start_values(base, names))
    assert not fallback.used and "tau1" in fallback.reason
    np.testing.assert_array_equal(fallback.values, start_values(base, names))
