"""Plant files (the user's own arm): JSON in and out, refusals by file and field, JAX vs NumPy on one."""

import json

import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.numpy_reference import reference_simulate

from .conftest import REFERENCE_TOL

#: An arm unlike SPEC §1 in every field: shorter heavier links, other motors, a payload.
ARM = {"link_lengths": [6.0, 5.5], "link_masses": [1.4, 0.8], "motor_inertias": [0.12, 0.09],
       "stiffness": [420.0, 310.0], "payload_mass": 0.6}


def test_a_plant_file_round_trips_and_fills_missing_fields_from_the_spec(tmp_path):
    path = tmp_path / "arm.json"
    fj.save_plant(path, fj.plant_from_dict(ARM))
    back = fj.load_plant(path)
    for name, value in ARM.items():
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), value)
    (tmp_path / "k.json").write_text('{"stiffness": 250}')
    only_k = fj.load_plant(tmp_path / "k.json")
    np.testing.assert_array_equal(only_k.stiffness, [250.0, 250.0])
    np.testing.assert_array_equal(only_k.link_masses, fj.PLANT_DEFAULTS["link_masses"])
    assert float(only_k.payload_mass) == 0.0


@pytest.mark.parametrize("text, words", [
    ('{"stifness": 300}', "unknown field 'stifness'"),
    ('{"stiffness": [1, 2, 3]}', "'stiffness' must be a number or a list of 2"),
    ('{"motor_inertias": [0.1, 0]}', "'motor_inertias' must be > 0"),
    ('{"payload_mass": -0.5}', "'payload_mass' must be >= 0"),
    ('{"link_masses": "heavy"}', "'link_masses' must be numeric"),
    ('{"stiffness": NaN}', "'stiffness' must be finite"),
    ('[1, 2]', "a JSON object"),
    ('{"stiffness": 3', "not valid JSON"),
])
def test_bad_plant_files_are_refused_by_file_and_field(tmp_path, text, words):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=words) as info:
        fj.load_plant(path)
    assert str(path) in str(info.value)


def test_the_simulator_matches_the_numpy_reference_on_a_non_default_arm():
    plant = fj.plant_from_dict(ARM)
    cfg = fj.SimConfig(duration=17.0)  # past the first corner of the square
    r = fj.simulate(plant, fj.paper_gains(), cfg)
    ref = reference_simulate(tuple(ARM["stiffness"]), duration=17.0, link_lengths=tuple(ARM["link_lengths"]),
                             link_masses=tuple(ARM["link_masses"]), motor_inertias=tuple(ARM["motor_inertias"]),
                             payload_mass=ARM["payload_mass"],
                             path=(np.asarray(fj.square_trajectory().waypoints), fj.square_trajectory().times))
    assert not bool(r.diverged)
    for name in ("y", "y_m", "q", "q_m"):
        np.testing.assert_allclose(np.asarray(getattr(r, name)), ref[name], atol=REFERENCE_TOL, err_msg=name)
    # The arm differs from SPEC §1 enough to matter: the payload and masses move the path by centimetres.
    spec = fj.simulate(fj.default_plant(stiffness=ARM["stiffness"]), fj.paper_gains(), cfg)
    assert np.max(np.abs(np.asarray(spec.y[:, :2]) - ref["y"][:, :2])) > 0.01


def test_simulate_cli_takes_a_plant_file_and_refuses_a_bad_one_in_one_line(tmp_path, capsys):
    from fjsac_jax.commands import simulate as cli

    path = tmp_path / "arm.json"
    path.write_text(json.dumps(ARM))
    assert cli.main(["--plant", str(path), "--duration", "2", "--json"]) == 0
    out = capsys.readouterr().out
    assert json.loads(out)["diverged"] is False
    path.write_text('{"payload_mass": -1}')
    assert cli.main(["--plant", str(path), "--duration", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(path) in err and "payload_mass" in err
