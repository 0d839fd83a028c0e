"""``fjsac-export``: a gain set as C99 and plain-Python controller code for the arm.

Write the controller a gains file describes as code for the arm: fjsac_controller.h/.c (C99, no
dynamic memory, only <math.h>), controller.py (NumPy only) and a README with the gains' provenance
and call sequence. The code is the simulator's discrete-time controller at the given rate: in closed
loop with the simulated arm its torques equal fjsac_jax.simulate's to 1e-9 N·m. Defaults come from
the run.json next to the gains file (the loop they were tuned on), else the ideal loop.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from ..export import FILES, controller_spec, export_controller, provenance, spec_defaults_from_run
from ..gains import CONTROLLERS, load_gains
from ..params import plant_from_dict
from .common import command_parser, help_text
from .flags import add_plant_option, plant_from_option


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-export``."""
    p = command_parser("fjsac-export", help_text(__doc__))
    p.add_argument("--gains", required=True, metavar="FILE.json", help="gains file (fjsac-tune's gains.json)")
    p.add_argument("--controller", choices=CONTROLLERS, default=None,
                   help="the controller the code is for; refused if the gains file holds the other one")
    p.add_argument("--control-rate", type=float, default=None, metavar="HZ",
                   help="the rate the code will be called at (default: the tuning run's, else 1000 Hz, the "
                   "ideal loop's step)")
    p.add_argument("--delay", type=int, default=None, metavar="N",
                   help="the arm loop's measurement delay in periods, for the K_v stability check (default: the "
                   "tuning run's, else 0)")
    p.add_argument("--torque-limit", type=float, default=None, metavar="L",
                   help="clip each joint torque at ±L N·m (default: the tuning run's, else none)")
    p.add_argument("--beta", type=float, default=None, help="reference-model velocity feed-in (default: the run's, 0)")
    add_plant_option(p)
    p.add_argument("--check", type=float, nargs="?", const=10.0, default=None, metavar="SECONDS",
                   help="after writing, compile the C with the system's cc and run it and controller.py in closed "
                   "loop with the simulated arm on the square for SECONDS (default 10), against fjsac_jax.simulate; "
                   "exit 1 if a torque differs by more than 1e-9 N·m")
    p.add_argument("--out", required=True, metavar="DIR", help=f"folder to write {', '.join(FILES)} into")
    return p


def _run_file(gains_path: Path) -> dict | None:
    path = gains_path.with_name("run.json")
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} (the tuning run next to the gains) cannot be read: {exc}") from None


def _plant(args, run):
    if args.plant:
        return plant_from_option(args.plant)
    values = (run or {}).get("plant", {}).get("values") if isinstance((run or {}).get("plant"), dict) else None
    return plant_from_dict(values, "run.json's plant") if values else plant_from_option(None)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code (2: refused, nothing written)."""
    args = build_parser().parse_args(argv)
    try:
        gains_path = Path(args.gains)
        gains, controller = load_gains(gains_path)
        if args.controller and args.controller != controller:
            raise ValueError(f"{gains_path} holds {controller} gains, not {args.controller}: export them as "
                             f"{controller}, or give a {args.controller} gains file")
        run = _run_file(gains_path)
        defaults = spec_defaults_from_run(run)
        if args.control_rate is not None:
            if not math.isfinite(args.control_rate) or args.control_rate <= 0:
                raise ValueError(f"--control-rate must be a rate > 0 Hz, got {args.control_rate}")
            period = 1.0 / args.control_rate
        else:
            period = defaults.get("control_period", 1e-3)
        delay = args.delay if args.delay is not None else defaults.get("delay", 0)
        limit = args.torque_limit if args.torque_limit is not None else defaults.get("torque_limit", math.inf)
        beta = args.beta if args.beta is not None else defaults.get("beta", 0.0)
        plant = _plant(args, run)
        spec = controller_spec(gains, controller, plant, period, torque_limit=limit, delay=delay, beta=beta,
                               provenance=provenance(gains_path, run))
        if args.check is not None and not (math.isfinite(args.check) and args.check > 0):
            raise ValueError(f"--check takes a horizon > 0 s, got {args.check}")
        paths = export_controller(spec, args.out)
        check = _check(spec, args, plant, delay) if args.check is not None else None
    except (ValueError, OSError) as exc:
        print(f"fjsac-export: error: {exc}", file=sys.stderr)
        return 2
    print(f"{controller} at {1.0 / spec.control_period:.6g} Hz (period {spec.control_period:.6g} s), torque limit "
          f"{'none' if math.isinf(spec.torque_limit[0]) else spec.torque_limit}, from {gains_path}")
    for path in paths:
        print(f"  wrote {path}")
    if check is not None:
        print(f"checked in closed loop with the simulated arm, {check['instants']} instants on the square: max torque "
              f"difference C {check['C']:.2g} N·m, Python {check['Python']:.2g} N·m")
        if max(check["C"], check["Python"]) > CHECK_TOL:
            print(f"fjsac-export: the exported code differs from the simulated controller by more than {CHECK_TOL} "
                  "N·m", file=sys.stderr)
            return 1
    return 0


#: ``--check`` fails above this torque difference [N·m].
CHECK_TOL = 1e-9


def _check(spec, args, plant, delay: int) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    from ..compilation import use_compilation_cache
    from ..exportcheck import check_export

    use_compilation_cache()
    return check_export(spec, args.out, plant, duration=args.check, delay=delay)


if __name__ == "__main__":
    raise SystemExit(main())
