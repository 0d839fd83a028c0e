"""The closed loop against rollouts recorded from an earlier commit of this code (to 1e-12).

The values in ``tests/data/engine_regression.npz`` were recorded at the commit its ``commit``
entry names, before the closed loop was rebuilt around one controller step and one plant step:
DSAC and DMSAC, the ideal loop and the sampled loop (noise, disturbance, torque limit, delay,
a control period unrolled and one scanned), batches, and gradients through both loops. Any
change to the discretisation shows up here. Re-record only for a deliberate change of the
numbers: ``python tests/test_engine_regression.py --record``.
"""

import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fjsac_jax as fj

DATA = pathlib.Path(__file__).parent / "data" / "engine_regression.npz"
#: Agreement asked of the rebuilt loop with the recorded one (absolute, float64).
TOL = 1e-12


def cases():
    plant = fj.default_plant(200.0)
    loop = fj.loop_settings(noise_pos=1e-4, noise_vel=1e-3, noise_motor_vel=2e-3, disturbance=0.05,
                            disturbance_time=0.01, torque_limit=15.0)
    out = {}
    def put(name, r):
        for f in ("y", "y_m", "tau", "q", "q_m"):
            out[f"{name}/{f}"] = np.asarray(getattr(r, f))[..., ::10, :]
        if r.adaptive_gains is not None:
            out[f"{name}/K"] = np.asarray(r.adaptive_gains)[::10]
        out[f"{name}/diverged"] = np.asarray(r.diverged)
    batch = fj.plant_batch(stiffness=[150.0, 400.0, 900.0])
    keys = jax.random.split(jax.random.PRNGKey(11), 3)
    put("DSAC/ideal", fj.simulate(plant, fj.paper_gains("DSAC"), fj.SimConfig(duration=1.0, record_gains=True)))
    put("DSAC/sampled2", fj.simulate(plant, fj.paper_gains("DSAC"), fj.SimConfig(duration=1.0, control_period=2e-3,
        delay=1, record_gains=True), loop=loop, key=jax.random.PRNGKey(7)))
    put("DMSAC/sampled10", fj.simulate(plant, fj.paper_gains("DMSAC"), fj.SimConfig(controller="DMSAC", duration=1.0,
        control_period=1e-2, delay=2), loop=loop, key=jax.random.PRNGKey(3)))
    put("DMSAC/batch_ideal", fj.simulate_batch(batch, fj.paper_gains("DMSAC"), fj.SimConfig(controller="DMSAC",
        duration=1.0, save_every=5)))
    put("DSAC/batch_sampled", fj.simulate_batch(batch, fj.paper_gains("DSAC"), fj.SimConfig(duration=1.0,
        control_period=2e-3, delay=1), loop=loop, key=keys))
    for ctrl, name, cfg, lp in (("DSAC", "ideal", fj.SimConfig(duration=0.5), None),
                                ("DMSAC", "sampled2", fj.SimConfig(controller="DMSAC", duration=0.5,
                                                                    control_period=2e-3, delay=1), loop)):
        g = fj.paper_gains(ctrl)
        def loss(gg, cfg=cfg, lp=lp):
            r = fj.simulate(plant, gg, cfg, loop=lp, key=None if lp is None else jax.random.PRNGKey(5))
            return jnp.sum((r.y - r.y_m) ** 2) + 1e-6 * jnp.sum(r.tau ** 2)
        grad = jax.grad(loss)(g)
        for f, v in grad._asdict().items():
            out[f"{ctrl}/grad_{name}/{f}"] = np.asarray(v)
    return out


@pytest.fixture(scope="module")
def recorded():
    with np.load(DATA) as data:
        return {name: data[name] for name in data.files}


@pytest.fixture(scope="module")
def current():
    return cases()


def test_recording_names_its_commit(recorded):
    assert len(str(recorded["commit"])) >= 7


def test_every_recorded_array_is_reproduced(recorded, current):
    names = set(recorded) - {"commit"}
    assert names == set(current)
    worst = {name: float(np.max(np.abs(current[name].astype(float) - recorded[name].astype(float)), initial=0.0))
             for name in names}
    for name in names:
        assert current[name].shape == recorded[name].shape, name
        assert np.all(np.isfinite(current[name])), name
    bad = {name: err for name, err in worst.items() if not err <= TOL}
    assert not bad, f"differs from the recording of {recorded['commit']}: {bad}"


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: python tests/test_engine_regression.py --record")
    jax.config.update("jax_enable_x64", True)
    values = cases()
    values["commit"] = np.array(subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], text=True).strip())
    np.savez_compressed(DATA, **values)
    print(f"{len(values)} arrays -> {DATA}")
