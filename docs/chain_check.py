"""Step 4 of docs/chain.md: gain sets on the true arm of the example, on its loop, against the paper's.

``python docs/chain_check.py results/tune_arm/gains.json [more gains files]`` runs each gain set with
``fjsac-simulate`` on ``docs/example_arm.json`` (k = 340 and 655 N·m/rad, 0.85 kg payload) on the loop
of the chain (500 Hz, one period of delay, noise, disturbance, 30 N·m limits) with six noise seeds
(101–106) a path, on the square and the square clockwise, and the paper's DSAC gains on the ideal loop
on the same arm as the reference. It prints, for each set and path, the worst over the seeds of the
worst corner overshoot, the RMS model-following error and the peak joint torque with their ratios to
the paper's, and the seeds that diverged, and writes ``docs/chain_check.json``.

``--arm FILE`` checks on another true arm (a plant file, e.g. one with SPEC §1b's transmission terms)
and ``--out FILE`` writes the report elsewhere.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ARM = HERE / "example_arm.json"
LOOP = ["--control-rate", "500", "--delay", "1", "--torque-limit", "30",
        "--noise", "pos=1e-3,vel=1e-2,motor_vel=1e-2", "--disturbance", "0.5:0.05"]
SEEDS = range(101, 107)
PATHS = ("square", "square:reversed")


def simulate(args: list[str], arm: Path = ARM) -> dict:
    """The metrics ``fjsac-simulate --json`` prints for the true arm and ``args``."""
    try:
        run = subprocess.run(["fjsac-simulate", "--plant", str(arm), "--json", *args], capture_output=True, text=True)
    except FileNotFoundError:
        print("chain_check: fjsac-simulate not found: install the package (pip install -e .)", file=sys.stderr)
        sys.exit(2)
    if run.returncode != 0:
        why = (run.stderr.strip().splitlines() or [f"exit {run.returncode}"])[-1]
        print(f"chain_check: fjsac-simulate {' '.join(args)} failed: {why}", file=sys.stderr)
        sys.exit(2)
    return json.loads(run.stdout)


def summary(runs: list[dict]) -> dict:
    """Worst over runs: corner overshoot, RMS model error [m], peak torque [N·m]; divergences."""
    diverged = sum(bool(m["diverged"]) for m in runs)

    def worst(values) -> float:
        return float("inf") if diverged else max(values)

    return {"worst_overshoot": worst(max(m["corner_overshoots"]) for m in runs),
            "model_error_rms": worst(m["model_error_rms"] for m in runs),
            "torque_peak": worst(m["torque_peak"] for m in runs), "diverged": diverged, "runs": len(runs)}


def main(argv: list[str]) -> int:
    """Check every gains file named in ``argv``; 2 without one or for a missing file."""
    parser = argparse.ArgumentParser(prog="python docs/chain_check.py", description=__doc__.splitlines()[0])
    parser.add_argument("gains", nargs="+", metavar="GAINS.json")
    parser.add_argument("--arm", type=Path, default=ARM, help="the true arm's plant file (default %(default)s)")
    parser.add_argument("--out", type=Path, default=HERE / "chain_check.json", help="the report (JSON)")
    args = parser.parse_args(argv)
    files, arm = args.gains, args.arm
    missing = [name for name in [*files, str(arm)] if not Path(name).is_file()]
    if missing:
        print(f"chain_check: no such file: {', '.join(missing)}", file=sys.stderr)
        return 2
    report = {"arm": arm.name, "loop": LOOP, "seeds": list(SEEDS), "paths": {}}
    for path in PATHS:
        paper = summary([simulate(["--path", path], arm)])
        rows = {"paper, ideal loop": paper}
        print(f"{path}: paper, ideal loop: overshoot {paper['worst_overshoot'] * 1e3:.2f} mm, RMS "
              f"{paper['model_error_rms'] * 1e3:.2f} mm, peak torque {paper['torque_peak']:.1f} N·m")
        for name in files:
            s = summary([simulate(["--path", path, "--gains", name, "--seed", str(seed), *LOOP], arm)
                         for seed in SEEDS])
            s["ratios"] = {key: s[key] / paper[key] for key in ("worst_overshoot", "model_error_rms", "torque_peak")}
            rows[name] = s
            r = s["ratios"]
            print(f"{path}: {name}: overshoot {s['worst_overshoot'] * 1e3:.2f} mm ({r['worst_overshoot']:.3f}×), "
                  f"RMS {s['model_error_rms'] * 1e3:.2f} mm ({r['model_error_rms']:.3f}×), peak torque "
                  f"{s['torque_peak']:.1f} N·m ({r['torque_peak']:.3f}×), diverged {s['diverged']} of {s['runs']}")
        report["paths"][path] = rows
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
