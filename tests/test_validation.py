import numpy as np
import pytest

import fjsac_jax as fj

G = fj.paper_gains()
P = fj.default_plant()
CFG = fj.SimConfig(duration=1.0)


@pytest.mark.parametrize(
    "field,value",
    [
        ("link_lengths", [6.3, 0.0]),
        ("link_masses", [-1.0, 1.0]),
        ("motor_inertias", [0.1, 0.0]),
        ("stiffness", [500.0, -5.0]),
        ("stiffness", [500.0, np.nan]),
        ("stiffness", [1.0, 2.0, 3.0]),
        ("payload_mass", -1.0),
    ],
)
def test_bad_plant_raises_naming_field(field, value):
    with pytest.raises(ValueError, match=field):
        fj.simulate(P._replace(**{field: value}), G, CFG)


@pytest.mark.parametrize(
    "field,value",
    [
        ("gamma_pe", [80, 80, 50, np.nan]),
        ("gamma_ie", [120, -1, 150, 150]),
        ("sigma_x", [0.9, 0.9]),
        ("k_v", [-120.0, 120.0]),
        ("k_v", np.ones((2, 2))),
    ],
)
def test_bad_gains_raise_naming_field(field, value):
    with pytest.raises(ValueError, match=field):
        fj.simulate(P, G._replace(**{field: value}), CFG)


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"dt": 0.0}, "dt"),
        ({"dt": -1e-3}, "dt"),
        ({"duration": -1.0}, "duration"),
        ({"controller": "PID"}, "controller"),
        ({"save_every": 7}, "save_every"),
        ({"dtype": "float16"}, "dtype"),
        ({"beta": float("nan")}, "beta"),
    ],
)
def test_bad_config_raises(kwargs, field):
    with pytest.raises(ValueError, match=field):
        fj.SimConfig(**kwargs)


def test_dt_too_large_for_fast_modes():
    with pytest.raises(ValueError, match="dt=0.005 is too large"):
        fj.simulate(P, G, fj.SimConfig(dt=5e-3, duration=1.0))
    # Stiff joints: the joint oscillation, not K_v, is the limit.
    with pytest.raises(ValueError, match="too large"):
        fj.simulate(fj.default_plant(5e6), G, CFG)
    # The same k is fine with a small enough step.
    fj.simulate(fj.default_plant(5e6), G, fj.SimConfig(dt=2e-4, duration=0.01))


def test_unknown_controller_in_paper_gains_and_file(tmp_path):
    with pytest.raises(ValueError, match="controller"):
        fj.paper_gains("LQR")
    path = tmp_path / "g.json"
    path.write_text('{"controller": "LQR"}')
    with pytest.raises(ValueError, match="controller"):
        fj.load_gains(path)


def test_wrong_types_and_batch_shape():
    with pytest.raises(ValueError, match="plant"):
        fj.simulate("plant", G, CFG)
    with pytest.raises(ValueError, match="batch axis"):
        fj.simulate_batch(P, G, CFG)
    with pytest.raises(ValueError, match="same number"):
        fj.plant_batch(stiffness=[1.0, 2.0], payload_mass=[0.0])


def test_gains_roundtrip(tmp_path):
    for controller in fj.CONTROLLERS:
        path = tmp_path / f"{controller}.json"
        fj.save_gains(path, fj.paper_gains(controller), controller)
        gains, ctrl = fj.load_gains(path)
        assert ctrl == controller
        for a, b in zip(gains, fj.paper_gains(controller), strict=True):
            np.testing.assert_array_equal(a, b)
    import json

    data = json.loads((tmp_path / "DMSAC.json").read_text())
    assert "gamma_px" not in data and data["k_v"] == [35.0, 35.0]
    data.pop("gamma_pe")
    with pytest.raises(ValueError, match="gamma_pe"):
        fj.gains_from_dict(data)
