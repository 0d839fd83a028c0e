"""``fjsac-simulate``: one closed-loop run, saved as .npz, metrics printed.

Simulate the flexible-joint arm tracking a path (the paper's square by default) under DSAC or DMSAC
and print the SPEC §7 metrics.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from .. import metrics as _metrics
from ..compilation import use_compilation_cache
from ..config import SimConfig
from ..gains import CONTROLLERS, load_gains, paper_gains
from ..logs import LOG_COLUMNS, save_log
from ..loop import loop_draws
from ..params import validate_plant
from ..paths import lap_path, path_from_option
from ..simulate import simulate
from ..trajectory import repeat_trajectory
from .common import command_parser, help_text
from .flags import add_loop_options, add_path_option, add_plant_option, loop_from_args, parse_sigmas, plant_from_option


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-simulate``."""
    p = command_parser("fjsac-simulate", help_text(__doc__))
    p.add_argument("--controller", choices=CONTROLLERS, default="DSAC", help="control law")
    p.add_argument(
        "--stiffness", type=float, nargs="+", default=None, metavar="K",
        help="joint stiffness in N·m/rad: one value (both joints) or two (default: the --plant file's, else 500)",
    )
    add_path_option(p)
    add_plant_option(p)
    p.add_argument("--beta", type=float, default=0.0, help="reference-model velocity feed-in")
    p.add_argument("--gains", help="gains JSON file (default: the paper's gains)")
    p.add_argument("--dt", type=float, default=1e-3, help="integration step in s")
    p.add_argument("--duration", type=float, default=None,
                   help="horizon in s (default 60, or --laps times the path's duration)")
    p.add_argument("--laps", type=int, default=1, metavar="N",
                   help="run the (closed) path N times in a row and print the adaptive gains' norm per lap")
    p.add_argument("--float32", action="store_true", help="simulate in float32 (default float64)")
    p.add_argument("--out", help="save the rollout arrays to this .npz file")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    g = p.add_argument_group("a log for fjsac-identify (a simulated run of an arm, as its sensors would record it)")
    g.add_argument("--log", metavar="FILE.csv", help="write the run as a log CSV (t and --log-columns)")
    g.add_argument("--log-rate", type=float, default=100.0, metavar="HZ",
                   help="samples per second in the log; 1/HZ must be a whole number of steps (default 100)")
    g.add_argument("--log-columns", default="x,y,qm1,qm2,tau1,tau2", metavar="C,C,...",
                   help=f"measured columns, any of {','.join(LOG_COLUMNS)} (default x,y,qm1,qm2,tau1,tau2)")
    g.add_argument("--log-noise", default="pos=0,angle=0,torque=0", metavar="pos=S,angle=S,torque=S",
                   help="standard deviation of white Gaussian sensor noise added to the log: pos on x, y [m], "
                   "angle on q1, q2, qm1, qm2 [rad], torque on tau1, tau2 [N·m] (default none); with the loop's "
                   "--noise pos, x and y are logged as the controller measured them instead")
    g.add_argument("--log-start", type=float, default=0.0, metavar="T",
                   help="start the log T seconds into the run (a log cut from a moving arm; its times restart at 0)")
    add_loop_options(p, hold=True)
    return p


_NOISE_KINDS = {"pos": ("x", "y"), "angle": ("q1", "q2", "qm1", "qm2"), "torque": ("tau1", "tau2")}


def _log_settings(args, dt: float) -> tuple[int, list[str], dict[str, float]]:
    """``--log-rate`` / ``--log-columns`` / ``--log-noise`` checked: (steps per sample, columns, σ per column)."""
    if not (np.isfinite(args.log_rate) and args.log_rate > 0):
        raise ValueError(f"--log-rate must be a positive number of samples per second, got {args.log_rate}")
    every = 1.0 / (args.log_rate * dt)
    if abs(every - round(every)) > 1e-9 * every or round(every) < 1:
        raise ValueError(f"--log-rate {args.log_rate:g} Hz is not a whole number of steps of dt = {dt:g} s "
                         f"(allowed: {1 / dt:g} Hz divided by a whole number)")
    columns = [c.strip() for c in args.log_columns.split(",") if c.strip()]
    unknown = [c for c in columns if c not in LOG_COLUMNS]
    if unknown or not columns or len(set(columns)) != len(columns):
        raise ValueError(f"--log-columns {args.log_columns!r}: give distinct names from {', '.join(LOG_COLUMNS)}")
    sigma = {c: 0.0 for c in columns}
    for kind, s in parse_sigmas(args.log_noise, "--log-noise", tuple(_NOISE_KINDS)).items():
        for c in _NOISE_KINDS[kind]:
            if c in sigma:
                sigma[c] = s
    return round(every), columns, sigma


def _write_log(path: str, rollout, every: int, columns: list[str], sigma: dict[str, float], seed: int,
               start: int = 0, measured_xy: np.ndarray | None = None) -> int:
    """The rollout's rows every ``every`` steps from step ``start``, as a log CSV; returns the sample count.

    Seeded Gaussian noise of ``sigma`` is added to each column, except x, y when ``measured_xy``
    (the controller's own noisy position samples, (steps, 2)) is given: those are logged as it had them.
    """
    rows = slice(start, None, every)
    y, q, q_m, tau = (np.asarray(getattr(rollout, n))[rows] for n in ("y", "q", "q_m", "tau"))
    clean = {"x": y[:, 0], "y": y[:, 1], "q1": q[:, 0], "q2": q[:, 1], "qm1": q_m[:, 0], "qm2": q_m[:, 1],
             "tau1": tau[:, 0], "tau2": tau[:, 1]}
    rng = np.random.default_rng(seed)
    noisy = {c: clean[c] + sigma[c] * rng.standard_normal(clean[c].shape) for c in columns}
    if measured_xy is not None:
        for i, c in enumerate(("x", "y")):
            if c in noisy:
                noisy[c] = measured_xy[rows, i]
    t = np.asarray(rollout.t)[rows]
    tmp = f"{path}.tmp"
    save_log(tmp, t - t[0], noisy)
    os.replace(tmp, path)
    return len(t)


def controller_positions(rollout, loop, config: SimConfig, key) -> np.ndarray:
    """(steps, 2): the end-effector position the controller last measured at each step (its noisy sample).

    The measurement of control instant c is taken at step c·N (N steps a period) with
    the draws of :func:`fjsac_jax.loop_draws`; between instants a logger holds the last one.
    """
    y = np.asarray(rollout.y)
    steps, every = y.shape[0], config.control_every
    noise, _ = loop_draws(key, steps, every, config.dt, float(loop.disturbance_time))
    instant = np.arange(steps) // every
    return y[instant * every, :2] + float(loop.noise_pos) * noise[instant, :2]


def _log_start(args, config: SimConfig) -> int:
    """``--log-start`` checked, in steps."""
    start = args.log_start / config.dt
    if not (np.isfinite(args.log_start) and 0 <= args.log_start < config.duration) or abs(start - round(start)) > 1e-6:
        raise ValueError(f"--log-start must be a whole number of steps dt = {config.dt:g} s in [0, "
                         f"{config.duration:g}) s, got {args.log_start}")
    return round(start)


def _shown(name: str, value):
    """A metric as printed: rounded, with skipped entries (NaN) and empty lists spelled out."""
    if isinstance(value, float):
        return round(value, 5)
    if not isinstance(value, list):
        return value
    if not value:
        return "none (the path has no corners)" if name == "corner_overshoots" else "none"
    measured = [round(v, 5) for v in value if not np.isnan(v)]
    if not measured:
        return f"not applicable (no segment of the {len(value)} is at least 2 s long)"
    if len(measured) < len(value):
        return f"{measured} ({len(value) - len(measured)} segments shorter than 2 s skipped)"
    return measured


def _run_inputs(args: argparse.Namespace):
    """The controller, gains, loop, key, arm, path and config the flags describe (``ValueError`` naming a flag)."""
    if args.stiffness is not None and len(args.stiffness) not in (1, 2):
        raise ValueError("--stiffness takes one or two values")
    if args.gains:
        gains, controller = load_gains(args.gains)
        if controller != args.controller:
            print(f"note: {args.gains} holds {controller} gains; using --controller {controller}")
    else:
        controller = args.controller
        gains = paper_gains(controller)
    if isinstance(args.laps, bool) or args.laps < 1:
        raise ValueError(f"--laps must be a whole number >= 1, got {args.laps}")
    loop, key = loop_from_args(args, args.dt)
    plant = plant_from_option(args.plant)
    if args.stiffness is not None:
        plant = validate_plant(plant._replace(stiffness=np.broadcast_to(np.asarray(args.stiffness, float), (2,))))
    if args.laps > 1:
        lap = lap_path(args.path, plant, args.dt)
    else:
        lap = path_from_option(args.path, 60.0 if args.duration is None else args.duration, plant)
    trajectory = repeat_trajectory(lap, args.laps)
    duration = args.duration if args.duration is not None else (
        60.0 if args.laps == 1 else float(np.asarray(trajectory.times)[-1]))
    config = loop.config(SimConfig(dt=args.dt, duration=duration, beta=args.beta, controller=controller,
                                   record_gains=args.laps > 1))
    return controller, gains, loop, key, plant, trajectory, config


def _print_run(args, controller: str, plant, loop, config, result: dict, samples: int, measured_xy) -> None:
    """The run's settings and metrics, and what was saved."""
    arm = f", plant {args.plant}" if args.plant else ""
    print(f"{controller}, k = {plant.stiffness.tolist()} N·m/rad, beta = {args.beta}, path = {args.path}{arm}")
    print(f"  loop: {loop.describe(config.dt)}, seed {args.seed}")
    for name, value in result.items():
        print(f"  {name:22s} {_shown(name, value)}")
    if args.out:
        print(f"saved {args.out}")
    if args.log:
        xy = "x, y as the controller measured them, " if measured_xy is not None else ""
        start = f", from t = {args.log_start:g} s of the run" if args.log_start else ""
        print(f"saved {args.log} ({samples} samples at {args.log_rate:g} Hz of {args.log_columns}{start}, "
              f"{xy}noise {args.log_noise}, seed {args.seed})")


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    use_compilation_cache()
    try:
        controller, gains, loop, key, plant, trajectory, config = _run_inputs(args)
        log_settings = _log_settings(args, config.dt) if args.log else None
        log_start = _log_start(args, config) if args.log else 0
        rollout = simulate(plant, gains, config, trajectory=trajectory, loop=loop.settings, key=key)
        if bool(np.asarray(rollout.diverged)) and args.log:
            raise ValueError(f"the run diverged at t = {float(np.asarray(rollout.diverged_time)):g} s; "
                             f"no log written to {args.log}")
        measured_xy = None
        if args.log and loop.settings is not None and float(loop.settings.noise_pos) > 0:
            measured_xy = controller_positions(rollout, loop.settings, config, key)
        samples = _write_log(args.log, rollout, *log_settings, args.seed, log_start, measured_xy) if args.log else 0
    except (ValueError, OSError) as exc:
        print(f"fjsac-simulate: error: {exc}", file=sys.stderr)
        return 2
    result = _metrics.metrics_to_dict(_metrics.compute_metrics(rollout))
    if args.laps > 1:
        norms = np.asarray(_metrics.adaptive_gain_norm_per_lap(rollout, args.laps))
        result["adaptive_gain_norm_per_lap"] = norms.tolist()
        result["last_over_first_lap"] = float(norms[-1] / norms[0])
    if args.out:
        arrays = {
            name: np.asarray(getattr(rollout, name))
            for name in ("t", "y", "y_m", "x_rd", "tau", "q", "q_m", "diverged", "diverged_time")
        }
        np.savez(args.out, **arrays)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_run(args, controller, plant, loop, config, result, samples, measured_xy)
    return 1 if result["diverged"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
