"""``fjsac-bench``: how fast is the simulator? Prints a table and writes bench.json.

Every timing is the median of several runs after compilation. Peak memory of
the gradient is measured in fresh subprocesses (RSS only grows), with and
without ``jax.checkpoint`` on the scan blocks.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from fjsac_jax.commands.common import log, versions
from fjsac_jax.commands.flags import add_cpu_devices_option


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-bench``."""
    p = argparse.ArgumentParser(prog="fjsac-bench", description="Benchmark fjsac_jax and write bench.json.")
    p.add_argument("--out", default="results/bench", help="output folder")
    p.add_argument("--quick", action="store_true", help="tiny sizes (for tests): 3 s horizon, small batches")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per item (median)")
    p.add_argument("--batches", type=int, nargs="*", default=None, help="batch sizes (default 16 256 1024)")
    p.add_argument("--grad-batches", type=int, nargs="*", default=None,
                   help="batch sizes of the value_and_grad items (default 1 16)")
    p.add_argument("--no-numpy", action="store_true", help="skip the NumPy-reference baseline")
    p.add_argument("--float64-only", action="store_true", help="skip the float32 column (and its accuracy row)")
    p.add_argument("--sweep-scaling", type=int, nargs="+", metavar="N",
                   help="only measure fj.sweep throughput and peak RSS for these point counts "
                   "(each in a fresh subprocess), e.g. 1 64 256 4096")
    add_cpu_devices_option(p)
    p.add_argument("--memory-probe", nargs=4, metavar=("B", "REMAT", "DURATION", "DTYPE"), help=argparse.SUPPRESS)
    p.add_argument("--sweep-probe", type=int, help=argparse.SUPPRESS)
    return p


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _block(tree):
    import jax

    return jax.block_until_ready(tree)


def _grad_setup(batch: int, duration: float, dtype: str, remat: bool):
    import fjsac_jax as fj
    from tuning.losses import LossWeights
    from tuning.objective import make_objective
    from tuning.parametrization import make_parametrization

    param = make_parametrization(fj.paper_gains(), "DSAC")
    ks = np.linspace(200.0, 800.0, batch)
    cfg = fj.SimConfig(duration=duration, save_every=10, dtype=dtype)
    obj = make_objective(param, fj.plant_batch(stiffness=ks), cfg, remat=remat)
    return obj, param.init(), LossWeights()


def peak_rss_mb() -> float:
    """This process's peak resident memory [MB], from its own start.

    Linux's ``ru_maxrss`` is inherited through ``fork`` and kept across ``exec``: a probe started by
    a parent holding 5 GB would report 5 GB whatever it used itself. The kernel's ``VmHWM`` belongs to
    the process's own address space, new at ``exec``; ``ru_maxrss`` where it is not available.
    """
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def memory_probe(batch: int, remat: bool, duration: float, dtype: str) -> dict[str, float]:
    """Run in a fresh process: one value_and_grad, report peak RSS."""
    obj, theta, w = _grad_setup(batch, duration, dtype, remat)
    _block(obj.value_and_grad(theta, w))
    return {"peak_rss_mb": peak_rss_mb()}


def sweep_probe(points: int) -> dict[str, float]:
    """Run in a fresh process: a 60 s paper-DSAC sweep over ``points`` stiffness values."""
    import fjsac_jax as fj

    plants = fj.plant_batch(stiffness=np.linspace(50.0, 1500.0, points))
    chunk = min(points, 256)
    first = fj.sweep(plants, fj.paper_gains(), chunk_size=chunk).seconds
    res = fj.sweep(plants, fj.paper_gains(), chunk_size=chunk)
    return {"points": points, "seconds": res.seconds, "runs_per_second": points / res.seconds,
            "first_call_seconds": first, "peak_rss_mb": peak_rss_mb()}


def run_sweep_scaling(points: list[int], out: Path) -> list[dict[str, float]]:
    """Throughput and peak memory of ``fj.sweep`` for each point count; writes sweep_scaling.json."""
    from fjsac_jax.files import write_json_atomic

    rows = []
    for n in points:
        log(f"sweep of {n} points (fresh subprocess)")
        cmd = [sys.executable, "-m", "experiments.benchmark", "--sweep-probe", str(n)]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=3600, env=os.environ.copy())
        if done.returncode != 0:
            raise ValueError(f"sweep probe of {n} points failed: {done.stderr[-500:]}")
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"{n:6d} points: {r['seconds']:8.2f} s, {r['runs_per_second']:6.1f} runs/s, "
              f"peak RSS {r['peak_rss_mb']:.0f} MB")
    write_json_atomic(out / "sweep_scaling.json", {"rows": rows, "machine": versions()})
    return rows


def _probe_subprocess(batch: int, remat: bool, duration: float, dtype: str) -> float | None:
    import jax

    # On this process's CPU devices: the probe then runs (and loads from the compilation cache) the
    # very program whose time the gradient rows report, not one split over another device count.
    cmd = [sys.executable, "-m", "experiments.benchmark", "--memory-probe", str(batch), str(int(remat)),
           str(duration), dtype, "--cpu-devices", str(len(jax.devices("cpu")))]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, env=os.environ.copy())
    if out.returncode != 0:
        log(f"memory probe failed: {out.stderr[-500:]}")
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])["peak_rss_mb"]


def accuracy_table(duration: float, quick: bool = False, float32: bool = True) -> dict[str, Any]:
    """Overshoot and path error of cheaper settings against float64 at dt = 0.1 ms.

    ``quick`` (tests) checks only the dt = 1 ms settings, whose programs the
    single-rollout timings already compiled.
    """
    import fjsac_jax as fj

    plant, gains = fj.default_plant(200.0), fj.paper_gains()

    def run_at(dt: float, dtype: str):
        r = fj.simulate(plant, gains, fj.SimConfig(dt=dt, duration=duration, dtype=dtype))
        return np.asarray(fj.corner_overshoots(r), float), np.asarray(r.y[:, :2], float), np.asarray(r.t)

    log("accuracy of dt / float32 against float64, dt = 0.1 ms")
    ref_o, ref_y, ref_t = run_at(1e-4, "float64")
    table = {}
    settings = ((1e-3, "float64"), (1e-3, "float32")) if float32 else ((1e-3, "float64"),)
    for dt, dtype in settings if quick else (*settings, (5e-4, "float64"), (1.5e-3, "float64")):
        o, y, t = run_at(dt, dtype)
        stride = round(dt / 1e-4)
        n = min(y.shape[0], ref_y[::stride].shape[0])
        pos_err = float(np.max(np.linalg.norm(y[:n] - ref_y[::stride][:n], axis=1)))
        with np.errstate(invalid="ignore"):
            over_err = float(np.nanmax(np.abs(o - ref_o))) if np.isfinite(o).any() else float("nan")
        table[f"dt={dt:g},{dtype}"] = {"max_position_error_m": pos_err, "max_overshoot_error_m": over_err}
    return {"reference": "float64, dt = 1e-4 s, DSAC paper gains, k = 200", "settings": table}


def realistic_loop_timing(duration: float, repeats: int, batch: int | None) -> dict[str, Any]:
    """The realistic loop's rollout beside the ideal one, same gains, one run and a batch (float64).

    ``batch=None`` (``--quick``) times the single rollouts only.

    The realistic loop: 500 Hz control, one period of delay, noise 1 mm / 1 cm/s / 0.01 rad/s,
    disturbance 0.5 N·m over 50 ms, 30 N·m limits; the gains are the paper's with K_v = 40
    (the paper's K_v = 120 is unstable at 500 Hz, see docs/loop.md).
    """
    import jax

    import fjsac_jax as fj

    gains = fj.paper_gains()._replace(k_v=40.0)
    loop = fj.loop_settings(noise_pos=1e-3, noise_vel=1e-2, noise_motor_vel=1e-2, disturbance=0.5,
                            disturbance_time=0.05, torque_limit=30.0)
    ideal_cfg = fj.SimConfig(duration=duration)
    real_cfg = fj.SimConfig(duration=duration, control_period=2e-3, delay=1)
    plant = fj.default_plant(350.0)
    keys = jax.random.split(jax.random.PRNGKey(0), batch or 1)
    runs = {
        "ideal_single": lambda: fj.simulate(plant, gains, ideal_cfg).y,
        "realistic_single": lambda: fj.simulate(plant, gains, real_cfg, loop=loop, key=keys[0]).y,
    }
    if batch:
        plants = fj.plant_batch(stiffness=np.linspace(150.0, 900.0, batch))
        runs["ideal_batch"] = lambda: fj.simulate_batch(plants, gains, ideal_cfg).y
        runs["realistic_batch"] = lambda: fj.simulate_batch(plants, gains, real_cfg, loop=loop, key=keys).y
    out: dict[str, Any] = {"batch": batch}
    for name, fn in runs.items():
        log(f"realistic loop: {name.replace('_', ' ')}")
        _block(fn())
        out[f"{name}_s"] = _median_time(lambda fn=fn: _block(fn()), repeats)
    out["ratio_single"] = out["realistic_single_s"] / out["ideal_single_s"]
    out["ratio_batch"] = out["realistic_batch_s"] / out["ideal_batch_s"] if batch else None
    return out


_C_TIMER = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "fjsac_controller.h"

static double now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char **argv)
{
    int blocks = 200, calls = 2000, b, i;
    double start[2] = {3.0, 3.0}, q[2] = {0.1, -1.2}, qd[2] = {0.01, 0.02}, qd_m[2] = {0.0, 0.0};
    double desired[4] = {3.0, 3.0, 0.05, 0.0}, tau[2], sink = 0.0;
    fjsac_state s;
    (void)argv;
    if (argc > 1) blocks = 20;
    fjsac_init(&s, start);
    for (b = 0; b < blocks; ++b) {
        double t0 = now();
        for (i = 0; i < calls; ++i) {
            q[0] += 1e-6; desired[0] += 1e-7;
            fjsac_step(&s, &FJSAC_GAINS, desired, q, qd, qd_m, NULL, tau);
            sink += tau[0];
        }
        printf("%.6e\n", (now() - t0) / calls);
    }
    fprintf(stderr, "%g\n", sink);
    return 0;
}
"""


def exported_step_timing(quick: bool) -> dict[str, Any]:
    """One ``fjsac_step`` of the exported C controller (DSAC, 500 Hz): median over blocks of calls [µs].

    Compiled with the system's ``cc -std=c99 -O2``; ``{"skipped": why}`` without a compiler.
    """
    import shutil
    import tempfile

    import fjsac_jax as fj
    from fjsac_jax.export import controller_spec, export_controller

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return {"skipped": "no C compiler (cc or gcc) on PATH"}
    gains = fj.paper_gains()._replace(k_v=np.array([40.0, 40.0]))
    spec = controller_spec(gains, "DSAC", fj.default_plant(), 2e-3, torque_limit=30.0, delay=1)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        export_controller(spec, folder)
        (folder / "timer.c").write_text(_C_TIMER)
        subprocess.run([cc, "-std=c99", "-O2", "-I", str(folder), str(folder / "timer.c"),
                        str(folder / "fjsac_controller.c"), "-o", str(folder / "timer"), "-lm"], check=True)
        run = subprocess.run([str(folder / "timer")] + (["quick"] if quick else []), capture_output=True,
                             text=True, check=True)
    per_call = [float(v) for v in run.stdout.split()]
    return {"controller": "DSAC", "control_rate_hz": 500.0, "substeps": spec.substeps, "compiler": cc,
            "median_us": statistics.median(per_call) * 1e6, "blocks": len(per_call), "calls_per_block": 2000}


def _dtype_entry(dtype: str, plant, gains, duration: float, repeats: int, batches: list[int],
                 grad_batches: list[int]) -> dict[str, Any]:
    """The single rollout, the batches and the gradients in one float type."""
    import fjsac_jax as fj

    steps = round(duration / 1e-3)
    log(f"{dtype}: single rollout")
    cfg = fj.SimConfig(duration=duration, dtype=dtype)
    t0 = time.perf_counter()
    _block(fj.simulate(plant, gains, cfg).y)
    compile_fwd = time.perf_counter() - t0
    t = _median_time(lambda cfg=cfg: _block(fj.simulate(plant, gains, cfg).y), repeats)
    entry: dict[str, Any] = {"single": {"seconds": t, "us_per_step": t / steps * 1e6,
                                        "compile_plus_first_run_s": compile_fwd}}
    entry["batched"] = {}
    for b in batches:
        log(f"{dtype}: batch {b} (sweep, metrics in the scan)")
        plants = fj.plant_batch(stiffness=np.linspace(150.0, 900.0, b))
        _block(fj.sweep(plants, gains, cfg, chunk_size=b).metrics)
        tb = _median_time(lambda plants=plants, cfg=cfg, b=b: fj.sweep(plants, gains, cfg, chunk_size=b),
                          max(1, repeats // 2) if b >= 1024 else repeats)
        entry["batched"][str(b)] = {"seconds": tb, "us_per_member_step": tb / (b * steps) * 1e6,
                                    "rollouts_per_second": b / tb}
    entry["grad"] = {}
    for b in grad_batches:
        log(f"{dtype}: value_and_grad of the tuning loss, batch {b}")
        obj, theta, w = _grad_setup(b, duration, dtype, remat=True)
        t0 = time.perf_counter()
        _block(obj.value_and_grad(theta, w))
        compile_grad = time.perf_counter() - t0
        t0 = time.perf_counter()
        _block(obj.loss_jit(theta, w))
        compile_loss = time.perf_counter() - t0
        tg = _median_time(lambda obj=obj, theta=theta, w=w: _block(obj.value_and_grad(theta, w)), repeats)
        tf = _median_time(lambda obj=obj, theta=theta, w=w: _block(obj.loss_jit(theta, w)), repeats)
        entry["grad"][str(b)] = {"grad_seconds": tg, "forward_seconds": tf, "ratio": tg / tf,
                                 "compile_grad_plus_first_s": compile_grad,
                                 "compile_forward_plus_first_s": compile_loss}
    return entry


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure everything; returns the bench.json content."""
    import fjsac_jax as fj
    from fjsac_jax.files import write_json_atomic
    from fjsac_jax.numpy_reference import reference_simulate

    quick = args.quick
    duration = 3.0 if quick else 60.0  # 3 s: a whole number of steps for every dt in the accuracy table
    repeats = 1 if quick else args.repeats
    batches = args.batches or ([2, 4] if quick else [16, 256, 1024])
    grad_batches = args.grad_batches or ([1, 2] if quick else [1, 16])
    steps = round(duration / 1e-3)
    result: dict[str, Any] = {"duration_s": duration, "steps": steps, "repeats": repeats, "quick": quick,
                              "machine": {"cpu": platform.processor() or platform.machine(),
                                          "cores": os.cpu_count(), **versions()}}
    plant, gains = fj.default_plant(350.0), fj.paper_gains()
    for dtype in ("float64",) if args.float64_only else ("float64", "float32"):
        result[dtype] = _dtype_entry(dtype, plant, gains, duration, repeats, batches, grad_batches)
    result["realistic_loop"] = realistic_loop_timing(duration, repeats, None if quick else 256)
    result["accuracy"] = accuracy_table(duration, quick, float32=not args.float64_only)
    log("exported C controller: one step")
    result["exported_c_step"] = exported_step_timing(quick)
    mem_b = grad_batches[0] if quick else 16  # memory is reported for B = 16
    log(f"peak memory of value_and_grad, batch {mem_b}, with and without jax.checkpoint (subprocesses)")
    result["grad_memory"] = {
        "batch": mem_b,
        "remat_peak_rss_mb": _probe_subprocess(mem_b, True, duration, "float64"),
        # --quick (tests) probes the checkpointed gradient only: each probe is a fresh process
        # that compiles a gradient, and the two run the same code path.
        "no_remat_peak_rss_mb": None if quick else _probe_subprocess(mem_b, False, duration, "float64"),
    }
    if not args.no_numpy:
        log("NumPy reference, one rollout")
        t0 = time.perf_counter()
        reference_simulate((350.0, 350.0), duration=duration)
        t_np = time.perf_counter() - t0
        t64 = result["float64"]["single"]["seconds"]
        best_batch = min(v["seconds"] / int(k) for k, v in result["float64"]["batched"].items())
        result["numpy"] = {"seconds": t_np, "us_per_step": t_np / steps * 1e6,
                           "speedup_single_float64": t_np / t64,
                           "speedup_batched_per_rollout_float64": t_np / best_batch}
    out = Path(args.out)
    write_json_atomic(out / "bench.json", result)
    _print_table(result)
    return result


def _print_table(r: dict[str, Any]) -> None:
    print(f"\nfjsac_jax benchmark: {r['steps']} steps ({r['duration_s']:g} s), median of {r['repeats']}, "
          f"{r['machine']['cores']} cores, jax {r['machine']['jax']}")
    dtypes = [d for d in ("float64", "float32") if d in r]
    print(f"{'item':44s}" + "".join(f" {d:>14s}" for d in dtypes))
    row = lambda label, f: print(f"{label:44s}" + "".join(f" {f(d):>14s}" for d in dtypes))  # noqa: E731
    row("one rollout [s]", lambda d: f"{r[d]['single']['seconds']:.4f}")
    row("one rollout [µs/step]", lambda d: f"{r[d]['single']['us_per_step']:.3f}")
    row("compile + first rollout [s]", lambda d: f"{r[d]['single']['compile_plus_first_run_s']:.2f}")
    for b in r["float64"]["batched"]:
        row(f"batch {b} [µs/member-step]", lambda d, b=b: f"{r[d]['batched'][b]['us_per_member_step']:.4f}")
        row(f"batch {b} [rollouts/s]", lambda d, b=b: f"{r[d]['batched'][b]['rollouts_per_second']:.1f}")
    for b in r["float64"]["grad"]:
        row(f"value_and_grad B={b} [s]", lambda d, b=b: f"{r[d]['grad'][b]['grad_seconds']:.3f}")
        row(f"value_and_grad / forward B={b}", lambda d, b=b: f"{r[d]['grad'][b]['ratio']:.2f}")
        row(f"compile + first grad B={b} [s]", lambda d, b=b: f"{r[d]['grad'][b]['compile_grad_plus_first_s']:.2f}")
    m = r["grad_memory"]
    without = "not measured (--quick)" if m["no_remat_peak_rss_mb"] is None else f"{m['no_remat_peak_rss_mb']} MB"
    print(f"peak RSS of value_and_grad B={m['batch']}: with checkpoint {m['remat_peak_rss_mb']} MB, "
          f"without {without}")
    rl = r["realistic_loop"]
    batch = f", {rl['ratio_batch']:.2f}x batch of {rl['batch']}" if rl["batch"] else ""
    print(f"realistic loop (500 Hz, delay 1, noise, disturbance, limits) / ideal loop, same gains: "
          f"{rl['ratio_single']:.2f}x one rollout ({rl['realistic_single_s']:.4f} vs {rl['ideal_single_s']:.4f} s)"
          f"{batch}")
    c = r.get("exported_c_step", {})
    if "median_us" in c:
        print(f"exported C controller (fjsac-export, DSAC, 500 Hz): {c['median_us']:.3f} µs per step "
              f"(median of {c['blocks']} blocks of {c['calls_per_block']} calls, {c['compiler']} -O2)")
    elif c:
        print(f"exported C controller: {c['skipped']}")
    print("accuracy vs float64 at dt = 0.1 ms (DSAC, k = 200):")
    for name, v in r["accuracy"]["settings"].items():
        print(f"  {name:22s} max position error {v['max_position_error_m']:.2e} m, "
              f"max overshoot error {v['max_overshoot_error_m']:.2e} m")
    if "numpy" in r:
        n = r["numpy"]
        print(f"NumPy reference: {n['seconds']:.2f} s per rollout ({n['us_per_step']:.1f} µs/step); JAX is "
              f"{n['speedup_single_float64']:.0f}x faster single, {n['speedup_batched_per_rollout_float64']:.0f}x "
              "per rollout batched (float64)")


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from fjsac_jax.devices import use_cpu_cores

    if args.cpu_devices < 0:
        print("fjsac-bench: error: --cpu-devices must be >= 0", file=sys.stderr)
        return 2
    use_cpu_cores(args.cpu_devices or None)
    if args.memory_probe:
        b, remat, duration, dtype = args.memory_probe
        print(json.dumps(memory_probe(int(b), bool(int(remat)), float(duration), dtype)))
        return 0
    if args.sweep_probe:
        print(json.dumps(sweep_probe(args.sweep_probe)))
        return 0
    if args.sweep_scaling:
        if min(args.sweep_scaling) < 1:
            print("fjsac-bench: error: --sweep-scaling needs point counts >= 1", file=sys.stderr)
            return 2
        run_sweep_scaling(args.sweep_scaling, Path(args.out))
        return 0
    for name in ("batches", "grad_batches"):
        sizes = getattr(args, name) or []
        if any(b < 1 for b in sizes):
            print(f"fjsac-bench: error: --{name.replace('_', '-')} needs batch sizes >= 1, got {sizes}",
                  file=sys.stderr)
            return 2
    if args.repeats < 1:
        print("fjsac-bench: error: --repeats must be >= 1", file=sys.stderr)
        return 2
    run(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
