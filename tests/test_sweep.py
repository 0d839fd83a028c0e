import json
import os
import subprocess
import sys

import jax
import numpy as np

import fjsac_jax as fj
from fjsac_jax.commands import sweep as sweep_cli

SWEEP_TOL = 1e-9
CFG = fj.SimConfig(duration=20.0)


def _flat(metrics, i):
    return {name: np.asarray(v)[i] for name, v in metrics._asdict().items()}


def test_sweep_metrics_equal_single_simulate_runs():
    ks = [60.0, 230.0, 1400.0]
    res = fj.sweep(fj.plant_batch(stiffness=ks), fj.paper_gains(), CFG, time_chunk=700)
    for i, k in enumerate(ks):
        single = fj.compute_metrics(fj.simulate(fj.default_plant(k), fj.paper_gains(), CFG))
        for name, value in _flat(res.metrics, i).items():
            np.testing.assert_allclose(value, np.asarray(getattr(single, name)), atol=SWEEP_TOL, err_msg=name)


def test_chunked_equals_unchunked():
    plants = fj.plant_batch(stiffness=np.linspace(100, 900, 5))
    a = fj.sweep(plants, fj.paper_gains("DMSAC"), CFG.replace(controller="DMSAC"), chunk_size=5, time_chunk=1000)
    b = fj.sweep(plants, fj.paper_gains("DMSAC"), CFG.replace(controller="DMSAC"), chunk_size=2, time_chunk=400)
    for x, y in zip(jax.tree_util.tree_leaves(a.metrics), jax.tree_util.tree_leaves(b.metrics), strict=True):
        np.testing.assert_allclose(x, y, atol=SWEEP_TOL)


def test_diverging_point_is_recorded_and_the_rest_unaffected():
    g = fj.paper_gains()
    bad = g._replace(gamma_pe=g.gamma_pe * 1e4, gamma_ie=g.gamma_ie * 1e4)
    gains = fj.Gains(*(np.stack([a, b, a]) for a, b in zip(g, bad, strict=True)))
    plants = fj.plant_batch(stiffness=[500.0, 500.0, 300.0])
    res = fj.sweep(plants, gains, CFG, gains_batched=True)
    assert res.metrics.diverged.tolist() == [False, True, False]
    assert np.isinf(res.metrics.model_error_rms[1]) and np.isfinite(res.diverged_time[1])
    ref = fj.sweep(fj.plant_batch(stiffness=[500.0, 300.0]), g, CFG)
    np.testing.assert_allclose(res.metrics.corner_overshoots[[0, 2]], ref.metrics.corner_overshoots, atol=SWEEP_TOL)


_SHARDED = """
import json, jax
jax.config.update("jax_enable_x64", True)
import numpy as np, fjsac_jax as fj
assert fj.use_cpu_cores(2) == 2
assert len(jax.devices()) == 2  # starts the backend
try:
    fj.use_cpu_cores(3)  # too late: the device count is fixed once JAX has started
except ValueError:
    pass
else:
    raise AssertionError("use_cpu_cores after start did not raise")
plants = fj.plant_batch(stiffness=np.linspace(80, 1200, 6))
cfg = fj.SimConfig(duration=16.0)
assert fj.use_cpu_cores() == 2  # None after start: keeps the count
one = fj.sweep(plants, fj.paper_gains(), cfg, mesh=fj.device_mesh(jax.devices()[:1]))
two = fj.sweep(plants, fj.paper_gains(), cfg, chunk_size=3)
diff = max(float(np.nanmax(np.abs(np.asarray(a, float) - np.asarray(b, float))))
           for a, b in zip(jax.tree_util.tree_leaves(one.metrics), jax.tree_util.tree_leaves(two.metrics)))
print(json.dumps({"devices": two.devices, "diff": diff, "n": int(one.metrics.diverged.size)}))
"""


def test_sharded_over_two_devices_equals_unsharded():
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", _SHARDED], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["devices"] == 2
    assert result["n"] == 6
    assert result["diff"] < SWEEP_TOL


def test_stable_ranges():
    k = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert sweep_cli.stable_ranges(k, np.array([True, False, False, True, False])) == [[2.0, 3.0], [5.0, 5.0]]


def test_sweep_cli_1d_grid_and_monte_carlo(tmp_path):
    out = tmp_path / "s"
    args = ["--num", "4", "--k-min", "100", "--k-max", "900", "--duration", "16", "--out", str(out)]
    assert sweep_cli.main(args) == 0
    data = json.loads((out / "sweep.json").read_text())
    assert set(data["gain_sets"]) == {"paper DSAC", "paper DMSAC"}
    assert len(data["gain_sets"]["paper DSAC"]["metrics"]["diverged"]) == 4
    assert (out / "sweep.png").exists() and (out / "sweep.csv").read_text().count("\n") == 9
    assert sweep_cli.main(["--grid", "k1-k2", "--grid-num", "2", "--duration", "16", "--out", str(out)]) == 0
    assert (out / "grid_k1-k2.png").exists()
    assert sweep_cli.main(["--samples", "3", "--seed", "7", "--duration", "16", "--out", str(out)]) == 0
    mc = json.loads((out / "sweep.json").read_text())
    assert mc["axes"]["seed"] == 7 and (out / "monte_carlo.png").exists()
    # A horizon that ends before the square's first corner: no overshoot to colour by, still a figure.
    assert sweep_cli.main(["--samples", "3", "--duration", "2", "--out", str(out / "short")]) == 0
    assert (out / "short" / "monte_carlo.png").exists()
    assert sweep_cli.main(["--k-min", "-1", "--out", str(out)]) == 2


_DISTRIBUTED = """
import json, sys, jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_collectives_implementation", "gloo")
rank, port = int(sys.argv[1]), sys.argv[2]
jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=rank)
import numpy as np, fjsac_jax as fj
res = fj.sweep(fj.plant_batch(stiffness=np.linspace(80, 1200, 5)), fj.paper_gains(), fj.SimConfig(duration=16.0))
print(json.dumps({"processes": jax.process_count(), "devices": res.devices,
                  "metrics": {k: np.asarray(v, float).tolist() for k, v in res.metrics._asdict().items()}}))
"""


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sweep_over_two_processes_equals_one_process():
    # Two processes on this machine through jax.distributed (CPU, gloo collectives): each must
    # hold the whole result, equal to a single-process sweep.
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    port = str(_free_port())
    procs = [subprocess.Popen([sys.executable, "-c", _DISTRIBUTED, str(rank), port], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for rank in (0, 1)]
    outputs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outputs, strict=True):
        assert p.returncode == 0, err[-3000:]
    results = [json.loads(out.strip().splitlines()[-1]) for out, _ in outputs]
    single = fj.sweep(fj.plant_batch(stiffness=np.linspace(80, 1200, 5)), fj.paper_gains(), CFG.replace(duration=16.0))
    for r in results:
        assert r["processes"] == 2 and r["devices"] == 2
        for name, value in single.metrics._asdict().items():
            np.testing.assert_allclose(np.asarray(r["metrics"][name], float), np.asarray(value, float),
                                       atol=SWEEP_TOL, err_msg=name)
