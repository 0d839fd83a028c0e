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

import json
import math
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
from fjsac_jax.exportcheck import check_export, find_compiler  # noqa: E402

CASES = [  # controller, rate [Hz], delay, torque limit [N·m], K_v
    ("DSAC", 1000.0, 0, math.inf, None), ("DSAC", 500.0, 1, 25.0, 20.0), ("DSAC", 100.0, 0, 25.0, 10.0),
    ("DMSAC", 1000.0, 0, math.inf, None), ("DMSAC", 500.0, 1, 18.0, 20.0), ("DMSAC", 100.0, 0, 18.0, 10.0),
]


def held_vs_every_step(plant, gains, controller, rate, delay, limit) -> dict[str, float]:
    """Worst overshoot and RMS model error with the command held over the period, over the default loop's."""
    ideal = rate == 1000.0
    cfg = fj.SimConfig(controller=controller, control_period=None if ideal else 1.0 / rate, delay=delay)
    loop = fj.loop_settings(torque_limit=limit)
    held = fj.compute_metrics(fj.simulate(plant, gains, cfg.replace(hold_command=True), loop=loop))
    every = fj.compute_metrics(fj.simulate(plant, gains, cfg, loop=loop))
    return {"max_overshoot_ratio": float(np.nanmax(held.corner_overshoots) / np.nanmax(every.corner_overshoots)),
            "rms_model_following_ratio": float(held.model_error_rms / every.model_error_rms)}


def main() -> int:
    """Run every case and write the JSON."""
    if find_compiler() is None:
        sys.exit("no C compiler (cc or gcc) on PATH")
    plant = fj.default_plant(300.0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for controller, rate, delay, limit, k_v in CASES:
            gains = fj.paper_gains(controller)
            if k_v is not None:
                gains = gains._replace(k_v=jnp.array([k_v, k_v]))
            spec = controller_spec(gains, controller, plant, 1.0 / rate, torque_limit=limit, delay=delay)
            folder = Path(tmp) / f"{controller}_{rate:g}"
            export_controller(spec, folder)
            t0 = time.perf_counter()
            check = check_export(spec, folder, plant, duration=60.0, delay=delay)
            row = {"controller": controller, "rate_hz": rate, "delay": delay,
                   "torque_limit": None if math.isinf(limit) else limit,
                   "k_v": float(np.asarray(gains.k_v).reshape(-1)[0]), "instants": check["instants"],
                   "peak_torque": check["peak_torque"], "C_max_torque_difference": check["C"],
                   "Python_max_torque_difference": check["Python"], "check_seconds": time.perf_counter() - t0,
                   "held_vs_every_step": held_vs_every_step(plant, gains, controller, rate, delay, limit)}
            print(json.dumps(row), flush=True)
            rows.append(row)
    out = Path(__file__).with_name("export_check.json")
    out.write_text(json.dumps({"plant_stiffness": 300.0, "path": "square, 60 s", "rows": rows,
                               "versions": {"fjsac_jax": fj.__version__, "jax": jax.__version__}}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
