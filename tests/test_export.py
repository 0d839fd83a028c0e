"""``fjsac-export``: the C and Python controllers in closed loop with the simulator's plant equal ``simulate``.

The C is compiled here with the system's compiler (``cc -std=c99 -O2 -Wall -Wextra -Werror -pedantic``)
and loaded with ctypes; the Python module is imported from the exported folder. Each runs the loop a
real arm would (:func:`fjsac_jax.exportcheck.closed_loop_torques`): at every control instant it gets
the desired state and the (delayed) link angles, link rates and motor rates of the plant, its torque
is held over the period while the plant is integrated by the simulator's own RK4 step. Its torques
are compared with the torques of ``fjsac_jax.simulate`` on the sampled loop with the command held.
"""

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.commands import export as export_cli
from fjsac_jax.export import controller_spec, export_controller
from fjsac_jax.exportcheck import check_export, find_compiler

#: Agreement asked of the exported controllers' torques with the simulated ones [N·m].
TORQUE_TOL = 1e-9
LIMIT = 25.0  # [N·m]: below the peaks the unlimited loops ask for


@pytest.fixture(scope="module")
def compiler():
    cc = find_compiler()
    if cc is None:
        pytest.fail("no C compiler (cc or gcc) on PATH: the exported C controller cannot be checked")
    return cc


CASES = {  # name: controller, control rate [Hz], delay, torque limit, horizon [s], K_v, y measured
    "DSAC-500Hz": ("DSAC", 500.0, 1, LIMIT, 20.0, 20.0, False),
    "DSAC-100Hz": ("DSAC", 100.0, 0, LIMIT, 60.0, 10.0, True),
    "DSAC-ideal": ("DSAC", 1000.0, 0, math.inf, 8.0, None, False),
    "DMSAC-500Hz": ("DMSAC", 500.0, 1, 18.0, 10.0, 20.0, False),
}


@pytest.mark.parametrize("name", list(CASES))
def test_exported_controllers_equal_the_simulated_loop(name, compiler, tmp_path):
    controller, rate, delay, limit, duration, k_v, with_y = CASES[name]
    plant = fj.default_plant(300.0)
    gains = fj.paper_gains(controller)
    if k_v is not None:  # the paper's K_v = 120 is beyond the sampled limit at these rates
        gains = gains._replace(k_v=jnp.array([k_v, k_v]))
    spec = controller_spec(gains, controller, plant, 1.0 / rate, torque_limit=limit, delay=delay)
    export_controller(spec, tmp_path)
    result = check_export(spec, tmp_path, plant, duration=duration, delay=delay, cc=compiler, measure_y=with_y)
    assert result["instants"] == round(duration * rate)
    if math.isfinite(limit):  # the clip is exercised
        assert result["peak_torque"] == pytest.approx(limit)
    for kind in ("C", "Python"):
        assert result[kind] <= TORQUE_TOL, f"{kind}: max torque difference {result[kind]:.3g} N·m"


def test_a_controller_that_differs_from_the_simulated_one_is_caught(compiler, tmp_path):
    # The check is not blind: code exported for other gains than the simulated ones fails it.
    plant = fj.default_plant(300.0)
    spec = controller_spec(fj.paper_gains(), "DSAC", plant, 1e-3)
    other = controller_spec(fj.paper_gains()._replace(k_v=np.array([121.0, 121.0])), "DSAC", plant, 1e-3)
    export_controller(other, tmp_path)
    result = check_export(spec, tmp_path, plant, duration=2.0, cc=compiler)
    assert result["C"] > 1e-6 and result["Python"] > 1e-6


def _gains_file(tmp_path, controller="DSAC", **changes):
    data = fj.gains_to_dict(fj.paper_gains(controller)._replace(**changes), controller)
    path = tmp_path / "gains.json"
    path.write_text(json.dumps(data))
    return path


def test_export_refuses_the_other_controllers_gains(tmp_path, capsys):
    out = tmp_path / "out"
    assert export_cli.main(["--gains", str(_gains_file(tmp_path)), "--controller", "DMSAC", "--out", str(out)]) == 2
    assert "holds DSAC gains" in capsys.readouterr().err
    assert not out.exists()


def test_export_refuses_a_rate_the_gains_cannot_run(tmp_path, capsys):
    # The paper's K_v = 120 with J_m = 0.1 at 500 Hz: K_v h / J_m = 2.4 > 2.
    out = tmp_path / "out"
    assert export_cli.main(["--gains", str(_gains_file(tmp_path)), "--control-rate", "500", "--out", str(out)]) == 2
    assert "cannot run at 500 Hz" in capsys.readouterr().err
    assert not out.exists()


def test_export_refuses_a_non_finite_gain(tmp_path, capsys):
    path = _gains_file(tmp_path)
    data = json.loads(path.read_text())
    data["gamma_pe"][0] = float("nan")
    path.write_text(json.dumps(data))
    out = tmp_path / "out"
    assert export_cli.main(["--gains", str(path), "--out", str(out)]) == 2
    assert "gamma_pe" in capsys.readouterr().err
    assert not out.exists()


def test_export_takes_the_tuning_runs_loop(tmp_path, capsys):
    gains = _gains_file(tmp_path, k_v=np.array([30.0, 30.0]))
    loop = {"settings": {"torque_limit": [12.0, 12.0]}, "control_period": 0.004, "delay": 1}
    (tmp_path / "run.json").write_text(json.dumps({"settings": {"beta": 1.0, "loop": loop, "paths": ["square"]}}))
    out = tmp_path / "out"
    # K_v = 30 at 250 Hz with one period of delay: 30 · 0.004 / 0.1 = 1.2 > 1, refused.
    assert export_cli.main(["--gains", str(gains), "--out", str(out)]) == 2
    gains = _gains_file(tmp_path, k_v=np.array([20.0, 20.0]))
    assert export_cli.main(["--gains", str(gains), "--out", str(out), "--check", "2"]) == 0
    assert "checked in closed loop with the simulated arm, 500 instants" in capsys.readouterr().out
    source = (out / "fjsac_controller.c").read_text()
    assert "{12.0, 12.0}" in source and "0.004," in source
    readme = (out / "README.md").read_text()
    assert "control every 4 ms (250 Hz), delay 1 period(s)" in readme


def test_the_runs_loop_is_read_from_what_a_tune_writes_and_from_an_older_flat_run_json():
    from fjsac_jax.export import spec_defaults_from_run
    from tuning import tune_spec

    nested = {"settings": tune_spec(control_rate=250.0, delay=1, torque_limit="12", beta=1.0).to_json()}
    loop = {"settings": {"torque_limit": 12.0}, "control_period": 0.004, "delay": 1}
    flat = {"settings": {"beta": 1.0, "loop": loop, "paths": ["square"]}}
    expected = {"beta": 1.0, "control_period": 0.004, "delay": 1, "torque_limit": (12.0, 12.0)}
    assert spec_defaults_from_run(nested) == expected
    assert spec_defaults_from_run(flat) == expected
