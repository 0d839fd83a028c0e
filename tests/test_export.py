"""``fjsac-export``: the C and Python controllers in closed loop with the simulator's plant equal ``simulate``.

The C is compiled here with the system's compiler (``cc -std=c99 -O2 -Wall -Wextra -Werror``) and
loaded with ctypes; the Python module is imported from the exported folder. Each runs the loop a
real arm would: at every control instant it gets the desired state and the (delayed) link angles,
link rates and motor rates of the plant, its torque is held over the period while the plant is
integrated by the simulator's own RK4 step. Its torques are compared with the torques of
``fjsac_jax.simulate`` on the sampled loop with the command held (``hold_command=True``).
"""

import ctypes
import importlib.util
import json
import math
import shutil
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.commands import export as export_cli
from fjsac_jax.export import controller_spec, export_controller
from fjsac_jax.trajectory import desired_state

#: Agreement asked of the exported controllers' torques with the simulated ones [N·m].
TORQUE_TOL = 1e-9
LIMIT = 25.0  # [N·m]: below the peaks the unlimited loops ask for
_DP = ctypes.POINTER(ctypes.c_double)


@pytest.fixture(scope="module")
def compiler():
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.fail("no C compiler (cc or gcc) on PATH: the exported C controller cannot be checked")
    return cc


def _build(spec, folder, cc):
    export_controller(spec, folder)
    lib_path = folder / "libfjsac.so"
    subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-shared", "-fPIC",
                    str(folder / "fjsac_controller.c"), "-o", str(lib_path), "-lm"], check=True)
    lib = ctypes.CDLL(str(lib_path))
    lib.fjsac_step.argtypes = [ctypes.c_void_p, ctypes.c_void_p] + [_DP] * 6
    lib.fjsac_init.argtypes = [ctypes.c_void_p, _DP]
    module_spec = importlib.util.spec_from_file_location(f"exported_{folder.name}", folder / "controller.py")
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return lib, module


def _ptr(a):
    return a.ctypes.data_as(_DP)


def _closed_loop(kind, lib, module, plant, cfg, desired, start, q0, delay, with_y):
    """Torques (n, 2) of the exported controller ``kind`` in closed loop with the simulator's plant."""
    m, dt = cfg.control_every, cfg.dt

    @jax.jit
    def advance(x, tau):
        def body(xx, _):
            return fj.rk4_step(lambda s: fj.plant_derivative(plant, s, tau), xx, dt), None

        return jax.lax.scan(body, x, None, length=m)[0]

    x = jnp.concatenate([q0, jnp.zeros(2), q0, jnp.zeros(2)])
    if kind == "c":
        state = (ctypes.c_double * 28)()
        lib.fjsac_init(state, _ptr(np.ascontiguousarray(start)))
        params = ctypes.addressof(ctypes.c_char.in_dll(lib, "FJSAC_GAINS"))
    else:
        ctl = module.Controller(start)
    rest = np.concatenate([np.asarray(q0), np.zeros(4)])
    history = [rest] * (delay + 1)
    l1, l2 = np.asarray(plant.link_lengths, float)
    taus = np.zeros((desired.shape[0], 2))
    for c in range(desired.shape[0]):
        xn = np.asarray(x)
        history = history[1:] + [np.concatenate([xn[0:2], xn[2:4], xn[6:8]])]
        seen = np.ascontiguousarray(history[0])
        q, qd = seen[0:2], seen[2:4]
        y = None
        if with_y:  # the end effector as a separate sensor would report it
            j = np.array([[-l1 * np.sin(q[0]) - l2 * np.sin(q.sum()), -l2 * np.sin(q.sum())],
                          [l1 * np.cos(q[0]) + l2 * np.cos(q.sum()), l2 * np.cos(q.sum())]])
            y = np.concatenate([[l1 * np.cos(q[0]) + l2 * np.cos(q.sum()), l1 * np.sin(q[0]) + l2 * np.sin(q.sum())],
                                j @ qd])
        if kind == "c":
            tau = np.zeros(2)
            lib.fjsac_step(state, params, _ptr(np.ascontiguousarray(desired[c])), _ptr(seen[0:2].copy()),
                           _ptr(seen[2:4].copy()), _ptr(seen[4:6].copy()), None if y is None else _ptr(y), _ptr(tau))
        else:
            tau = ctl.step(desired[c], seen[0:2], seen[2:4], seen[4:6], y)
        taus[c] = tau
        x = advance(x, jnp.asarray(tau))
    return taus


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
    ideal = rate == 1000.0
    cfg = fj.SimConfig(controller=controller, duration=duration, control_period=None if ideal else 1.0 / rate,
                       delay=delay, hold_command=True)
    trajectory = fj.square_trajectory()
    rollout = fj.simulate(plant, gains, cfg, trajectory=trajectory, loop=fj.loop_settings(torque_limit=limit))
    assert not bool(rollout.diverged)
    spec = controller_spec(gains, controller, plant, cfg.control_every * cfg.dt, torque_limit=limit, delay=delay)
    lib, module = _build(spec, tmp_path / name, compiler)
    m = cfg.control_every
    t = (jnp.arange(cfg.num_steps) * cfg.dt)[::m]
    path = jax.tree_util.tree_map(jnp.asarray, trajectory)
    x_rd, xd_rd = jax.vmap(desired_state, in_axes=(None, 0))(path, t)
    desired = np.asarray(jnp.concatenate([x_rd, xd_rd], axis=1))
    start = np.asarray(trajectory.waypoints[0], float)
    q0 = fj.inverse_kinematics(plant, jnp.asarray(start))
    simulated = np.asarray(rollout.tau)[::m]
    if math.isfinite(limit):  # the clip is exercised
        assert np.max(np.abs(simulated)) == pytest.approx(limit)
    for kind in ("c", "python"):
        taus = _closed_loop(kind, lib, module, plant, cfg, desired, start, q0, delay, with_y)
        worst = float(np.max(np.abs(taus - simulated)))
        assert worst <= TORQUE_TOL, f"{kind}: max torque difference {worst:.3g} N·m"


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


def test_export_takes_the_tuning_runs_loop(tmp_path):
    gains = _gains_file(tmp_path, k_v=np.array([30.0, 30.0]))
    loop = {"settings": {"torque_limit": [12.0, 12.0]}, "control_period": 0.004, "delay": 1}
    (tmp_path / "run.json").write_text(json.dumps({"settings": {"beta": 1.0, "loop": loop, "paths": ["square"]}}))
    out = tmp_path / "out"
    # K_v = 30 at 250 Hz with one period of delay: 30 · 0.004 / 0.1 = 1.2 > 1, refused.
    assert export_cli.main(["--gains", str(gains), "--out", str(out)]) == 2
    gains = _gains_file(tmp_path, k_v=np.array([20.0, 20.0]))
    assert export_cli.main(["--gains", str(gains), "--out", str(out)]) == 0
    source = (out / "fjsac_controller.c").read_text()
    assert "{12.0, 12.0}" in source and "0.004," in source
    readme = (out / "README.md").read_text()
    assert "250 Hz" in readme and "1 period(s) of delay" in readme
