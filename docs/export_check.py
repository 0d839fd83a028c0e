"""The exported controllers against the simulated loop over the whole 60 s square: the table of docs/export.md.

Run from the repository root: ``python docs/export_check.py`` (about a minute and a half on 2 cores). For
each controller and rate it exports the gains, compiles the C (``cc -std=c99 -O2 -Wall -Wextra -Werror``),
runs the C and the Python controller in closed loop with the simulator's plant (the measurement delayed by
the loop's delay, the torque held over the period) and compares their torques with ``fjsac_jax.simulate``
on the sampled loop with the command held. It also measures, for the same gains, how much holding the
command at the control instants changes the tracking against the default sampled loop (the path at every
step). Writes ``docs/export_check.json``.
"""

from __future__ import annotations

import ctypes
import importlib.util
import json
import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fjsac_jax as fj  # noqa: E402
from fjsac_jax.export import controller_spec, export_controller  # noqa: E402
from fjsac_jax.trajectory import desired_state  # noqa: E402

DP = ctypes.POINTER(ctypes.c_double)
CASES = [  # controller, rate [Hz], delay, torque limit [N·m], K_v
    ("DSAC", 1000.0, 0, math.inf, None), ("DSAC", 500.0, 1, 25.0, 20.0), ("DSAC", 100.0, 0, 25.0, 10.0),
    ("DMSAC", 1000.0, 0, math.inf, None), ("DMSAC", 500.0, 1, 18.0, 20.0), ("DMSAC", 100.0, 0, 18.0, 10.0),
]


def build(spec, folder: Path, cc: str):
    """Export ``spec`` into ``folder``, compile the C as a shared library; return it and the Python module."""
    export_controller(spec, folder)
    subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC",
                    str(folder / "fjsac_controller.c"), "-o", str(folder / "lib.so"), "-lm"], check=True)
    lib = ctypes.CDLL(str(folder / "lib.so"))
    lib.fjsac_step.argtypes = [ctypes.c_void_p, ctypes.c_void_p] + [DP] * 6
    lib.fjsac_init.argtypes = [ctypes.c_void_p, DP]
    spec_py = importlib.util.spec_from_file_location(f"ctl_{folder.name}", folder / "controller.py")
    module = importlib.util.module_from_spec(spec_py)
    spec_py.loader.exec_module(module)
    return lib, module


def closed_loop(kind, lib, module, plant, cfg, desired, start, q0, delay):
    """The torques of the exported controller ``kind`` ("C" or "Python") in closed loop with the plant."""
    m, dt = cfg.control_every, cfg.dt

    @jax.jit
    def advance(x, tau):
        return jax.lax.scan(lambda xx, _: (fj.rk4_step(lambda s: fj.plant_derivative(plant, s, tau), xx, dt), None),
                            x, None, length=m)[0]

    x = jnp.concatenate([q0, jnp.zeros(2), q0, jnp.zeros(2)])
    if kind == "C":
        state = (ctypes.c_double * 28)()
        lib.fjsac_init(state, np.ascontiguousarray(start).ctypes.data_as(DP))
        params = ctypes.addressof(ctypes.c_char.in_dll(lib, "FJSAC_GAINS"))
    else:
        ctl = module.Controller(start)
    history = [np.concatenate([np.asarray(q0), np.zeros(4)])] * (delay + 1)
    taus = np.zeros((desired.shape[0], 2))
    for c in range(desired.shape[0]):
        xn = np.asarray(x)
        history = history[1:] + [np.concatenate([xn[0:2], xn[2:4], xn[6:8]])]
        seen = np.ascontiguousarray(history[0])
        if kind == "C":
            tau = np.zeros(2)
            lib.fjsac_step(state, params, np.ascontiguousarray(desired[c]).ctypes.data_as(DP),
                           seen[0:2].copy().ctypes.data_as(DP), seen[2:4].copy().ctypes.data_as(DP),
                           seen[4:6].copy().ctypes.data_as(DP), None, tau.ctypes.data_as(DP))
        else:
            tau = ctl.step(desired[c], seen[0:2], seen[2:4], seen[4:6])
        taus[c] = tau
        x = advance(x, jnp.asarray(tau))
    return taus


def main() -> int:
    """Run every case and write the JSON."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        sys.exit("no C compiler (cc or gcc) on PATH")
    plant, trajectory = fj.default_plant(300.0), fj.square_trajectory()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for controller, rate, delay, limit, k_v in CASES:
            gains = fj.paper_gains(controller)
            if k_v is not None:
                gains = gains._replace(k_v=jnp.array([k_v, k_v]))
            ideal = rate == 1000.0
            cfg = fj.SimConfig(controller=controller, control_period=None if ideal else 1.0 / rate, delay=delay,
                               hold_command=True)
            loop = fj.loop_settings(torque_limit=limit)
            held = fj.simulate(plant, gains, cfg, loop=loop)
            every = fj.simulate(plant, gains, cfg.replace(hold_command=False), loop=loop)
            spec = controller_spec(gains, controller, plant, cfg.control_every * cfg.dt, torque_limit=limit,
                                   delay=delay)
            lib, module = build(spec, Path(tmp) / f"{controller}_{rate:g}", cc)
            m = cfg.control_every
            t = (jnp.arange(cfg.num_steps) * cfg.dt)[::m]
            x_rd, xd_rd = jax.vmap(desired_state, in_axes=(None, 0))(jax.tree_util.tree_map(jnp.asarray, trajectory), t)
            desired = np.asarray(jnp.concatenate([x_rd, xd_rd], axis=1))
            start = np.asarray(trajectory.waypoints[0], float)
            q0 = fj.inverse_kinematics(plant, jnp.asarray(start))
            simulated = np.asarray(held.tau)[::m]
            row = {"controller": controller, "rate_hz": rate, "delay": delay,
                   "torque_limit": None if math.isinf(limit) else limit,
                   "k_v": float(np.asarray(gains.k_v).reshape(-1)[0]), "instants": int(desired.shape[0]),
                   "peak_torque": float(np.max(np.abs(simulated)))}
            for kind in ("C", "Python"):
                t0 = time.perf_counter()
                taus = closed_loop(kind, lib, module, plant, cfg, desired, start, q0, delay)
                row[f"{kind}_max_torque_difference"] = float(np.max(np.abs(taus - simulated)))
                row[f"{kind}_loop_seconds"] = time.perf_counter() - t0
            mh, me = fj.compute_metrics(held), fj.compute_metrics(every)
            row["held_vs_every_step"] = {
                "max_overshoot_ratio": float(np.nanmax(mh.corner_overshoots) / np.nanmax(me.corner_overshoots)),
                "rms_model_following_ratio": float(mh.model_error_rms / me.model_error_rms),
            }
            print(json.dumps(row), flush=True)
            rows.append(row)
    out = Path(__file__).with_name("export_check.json")
    out.write_text(json.dumps({"plant_stiffness": 300.0, "path": "square, 60 s", "rows": rows,
                               "versions": {"fjsac_jax": fj.__version__, "jax": jax.__version__}}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
