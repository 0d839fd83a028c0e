"""``fjsac-simulate``: one closed-loop run, saved as .npz, metrics printed."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from . import metrics as _metrics
from .compilation import use_compilation_cache
from .config import SimConfig
from .gains import CONTROLLERS, load_gains, paper_gains
from .params import add_plant_option, plant_from_option, validate_plant
from .paths import add_path_option, path_from_option
from .simulate import simulate


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-simulate``."""
    p = argparse.ArgumentParser(
        prog="fjsac-simulate",
        description="Simulate the flexible-joint arm tracking a path (the paper's square by default) "
        "under DSAC or DMSAC and print the SPEC §7 metrics.",
    )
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
    p.add_argument("--duration", type=float, default=60.0, help="horizon in s")
    p.add_argument("--float32", action="store_true", help="simulate in float32 (default float64)")
    p.add_argument("--out", help="save the rollout arrays to this .npz file")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    return p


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


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    use_compilation_cache()
    try:
        if args.stiffness is not None and len(args.stiffness) not in (1, 2):
            raise ValueError("--stiffness takes one or two values")
        if args.gains:
            gains, controller = load_gains(args.gains)
            if controller != args.controller:
                print(f"note: {args.gains} holds {controller} gains; using --controller {controller}")
        else:
            controller = args.controller
            gains = paper_gains(controller)
        config = SimConfig(dt=args.dt, duration=args.duration, beta=args.beta, controller=controller)
        plant = plant_from_option(args.plant)
        if args.stiffness is not None:
            plant = validate_plant(plant._replace(stiffness=np.broadcast_to(np.asarray(args.stiffness, float), (2,))))
        trajectory = path_from_option(args.path, config.duration, plant)
        rollout = simulate(plant, gains, config, trajectory=trajectory)
    except (ValueError, OSError) as exc:
        print(f"fjsac-simulate: error: {exc}", file=sys.stderr)
        return 2
    result = _metrics.metrics_to_dict(_metrics.compute_metrics(rollout))
    if args.out:
        arrays = {
            name: np.asarray(getattr(rollout, name))
            for name in ("t", "y", "y_m", "x_rd", "tau", "q", "q_m", "diverged", "diverged_time")
        }
        np.savez(args.out, **arrays)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        arm = f", plant {args.plant}" if args.plant else ""
        print(f"{controller}, k = {plant.stiffness.tolist()} N·m/rad, beta = {args.beta}, path = {args.path}{arm}")
        for name, value in result.items():
            print(f"  {name:22s} {_shown(name, value)}")
        if args.out:
            print(f"saved {args.out}")
    return 1 if result["diverged"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
