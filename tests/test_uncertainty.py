"""Several uncertain parameters: sampling, plants, CLI."""

import json

import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.commands import tune
from tuning.uncertainty import box_corners, latin_hypercube, parse_uncertain, plants_at, samples


def test_latin_hypercube_puts_one_point_in_every_stratum_of_every_axis():
    pts = latin_hypercube(16, 3, seed=4)
    assert pts.shape == (16, 3) and np.all((pts >= 0) & (pts < 1))
    for axis in range(3):
        assert sorted(np.floor(pts[:, axis] * 16).astype(int)) == list(range(16))
    np.testing.assert_array_equal(pts, latin_hypercube(16, 3, seed=4))  # seeded
    assert not np.array_equal(pts, latin_hypercube(16, 3, seed=5))


def test_box_corners_and_samples_cover_the_box():
    assert box_corners(3).shape == (8, 3)
    assert {tuple(c) for c in box_corners(2)} == {(0, 0), (0, 1), (1, 0), (1, 1)}
    box = parse_uncertain(["k1=150:900", "k2=150:900", "payload=0:2"])
    s = samples(box, train=8, evaluate=64, seed=0)
    train, ev = np.asarray(s["train"]), np.asarray(s["eval"])
    assert train.shape == (8, 3) and ev.shape == (64 + 8, 3) and len(s["guard"]) == 8
    lo, hi = np.array([150, 150, 0]), np.array([900, 900, 2])
    assert np.all((train >= lo) & (train <= hi)) and np.all((ev >= lo) & (ev <= hi))
    assert not np.isin(ev[:64], train).any()  # a fresh sample, not the train points


def test_plants_at_sets_each_named_parameter():
    base = fj.default_plant()
    box = parse_uncertain(["k2=100:200", "payload=0:2", "motor_inertia=0.5:1.5"])
    plants = plants_at(base, box, [[150.0, 1.0, 1.2]])
    np.testing.assert_allclose(plants.stiffness[0], [500.0, 150.0])
    np.testing.assert_allclose(plants.payload_mass[0], 1.0)
    np.testing.assert_allclose(plants.motor_inertias[0], 1.2 * np.asarray(base.motor_inertias))
    np.testing.assert_allclose(plants.link_lengths[0], base.link_lengths)
    fj.validate_plant(plants, batch=True)


@pytest.mark.parametrize("items, words", [
    (["mass=0:1"], "NAME one of"),
    (["k1=900:150"], "LO must be below HI"),
    (["k1=150"], "LO:HI"),
    (["payload=-1:2"], ">= 0 kg"),
    (["motor_inertia=0:2"], "> 0"),
    (["k=100:200", "k1=100:300"], "same plant entry"),
    (["k1=1:2", "k1=3:4"], "twice"),
])
def test_bad_uncertain_ranges_are_refused(items, words):
    with pytest.raises(ValueError, match=words):
        parse_uncertain(items)


def test_cli_refuses_uncertain_with_train_k(capsys, tmp_path):
    assert tune.main(["--uncertain", "k1=150:900", "--train-k", "200,500", "--out", str(tmp_path / "unused")]) == 2
    assert "--uncertain sets the train" in capsys.readouterr().err


def test_uncertain_tuning_weighs_the_overshoot_twice_unless_the_user_sets_it():
    parse = tune.build_parser().parse_args
    assert tune.spec_from_args(parse(["--uncertain", "payload=0:2"])).loss.weights["overshoot"] == 2.0
    mine = tune.spec_from_args(parse(["--uncertain", "payload=0:2", "--loss", "overshoot=0.5"])).loss.weights
    assert mine["overshoot"] == 0.5 and mine["tracking"] == 1.0
    assert tune.spec_from_args(parse([])).loss.weights["overshoot"] == 1.0  # stiffness-only tuning is unchanged


def test_quick_uncertain_run_on_the_circle_records_samples_and_writes_markdown(tmp_path):
    out = tmp_path / "tune"
    args = ["--quick", "--uncertain", "k1=200:500", "payload=0:1", "--train-samples", "2", "--eval-samples", "3",
            "--path", "circle", "--seed", "3", "--duration", "8", "--require", "model_error=0.5x,torque=1x",
            "--out", str(out)]  # no corners to wait for
    assert tune.main(args) == 0
    saved = json.loads((out / "run.json").read_text())
    run, loss = saved["settings"], saved["loss"]
    members = run["members"]
    ev = json.loads((out / "evaluation.json").read_text())
    assert run["seed"] == 3 and members["paths"] == ["circle"]
    assert len(members["samples"]["train"]) == 2 and len(members["samples"]["guard"]) == 4
    # The two train plants sit on opposite faces of the box (a Latin hypercube touching every face).
    train = np.asarray(members["samples"]["train"])
    assert sorted(train[:, 0]) == [200.0, 500.0] and sorted(train[:, 1]) == [0.0, 1.0]
    assert [m["role"] for m in loss["members"]] == ["train"] * 2 + ["guard"] * 4
    assert ev["samples"] == members["samples"]
    assert len(ev["tuned"]["metrics"]["model_error_rms"]) == 3 + 4  # fresh sample + box corners
    assert ev["tuned"]["metrics"]["corner_overshoots"][0] == []  # the circle has no corners
    circle = ev["held_out"]["paths"][0]
    assert circle["path"] == "circle" and circle["tuned_on"]
    assert set(circle["checks"]) == {"model_error", "torque", "no_divergence"}  # no corners: no overshoot check
    assert ev["held_out"]["paths"][1]["path"] == "circle:reversed"
    md = (out / "evaluation.md").read_text()
    assert "the tuned paths at the box's train plants." in md and "**Validation:** none" in md
    assert "worst corner overshoot" not in md  # neither path has a corner
    assert "| gamma_pe[0] |" in md and "fresh seeded uniform sample" in md
    assert "Your requirements: RMS model-following error ≤ 0.5× the paper gains'" in md
