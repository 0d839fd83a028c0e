"""The default fit of ``fjsac-identify`` on arms with a harmonic drive's transmission (SPEC §1b).

``python docs/transmission_identification.py [--seeds N] [--out DIR]`` makes, for each arm of
:data:`ARMS` (k = 420 / 560 N·m/rad, a 0.5 kg payload, and the §1b terms named there), a 60 s log
of the square with ``fjsac-simulate`` on the loop of the README's section 3 without its in-loop
noise (500 Hz, one period of delay, 30 N·m limits, ``docs/log_gains.json``; 100 Hz samples, the
README's log noise, ``--log-rate`` and ``--log-noise`` for others; ``--in-loop-noise`` adds the README's in-loop
noise and disturbance at the motors), runs ``fjsac-identify`` with the loop flags and its defaults
(the terms the log supports are selected), and records the estimates, the terms kept with every
tested term's z, the warnings and the time. Log seeds 11, 12, ... (one per arm and seed;
``--first-seed`` and ``--append`` add seeds to a saved study). Writes
``docs/transmission_identification.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
GAINS = HERE / "log_gains.json"
LOOP = ["--control-rate", "500", "--delay", "1", "--torque-limit", "30"]
LOG_NOISE = "pos=1e-3,angle=1e-4,torque=0.05"
#: ``--in-loop-noise``: the README's noise in the loop and disturbance at the motors.
IN_LOOP = ["--noise", "pos=1e-3,vel=1e-2,motor_vel=1e-2", "--disturbance", "0.5:0.05"]
BASE = {"stiffness": [420.0, 560.0], "payload_mass": 0.5}
#: The arms: SPEC §1's, each effect alone as the measurements had them, and a drive with all three
#: (a spring 25 % / 20 % stiffer at 0.05 rad, damping 6-8 % of critical, Coulomb 3 % of the limit).
ARMS = {
    "none": {},
    "motor friction (B_m 0.5, F_c 1)": {"motor_viscous": 0.5, "motor_coulomb": 1.0},
    "joint damping (D 1)": {"joint_damping": 1.0},
    "stiffening (k3 16 800)": {"stiffness_cubic": 16800.0},
    "harmonic drive (k3, D, F_c)": {"stiffness_cubic": [14000.0, 13440.0], "joint_damping": [0.8, 0.9],
                                    "motor_coulomb": 0.9},
}


def run(command: list[str]) -> subprocess.CompletedProcess:
    """A command, failing the study with its last line of stderr."""
    try:
        done = subprocess.run(command, capture_output=True, text=True)
    except FileNotFoundError:
        print(f"transmission_identification: {command[0]} not found: install the package (pip install -e .)",
              file=sys.stderr)
        sys.exit(2)
    if done.returncode != 0:
        why = (done.stderr.strip().splitlines() or [f"exit {done.returncode}"])[-1]
        print(f"transmission_identification: {command[0]} failed: {why}", file=sys.stderr)
        sys.exit(2)
    return done


def identify(arm: dict, seed: int, folder: Path, extra: list[str], in_loop: list[str] = (),
             log_rate: int = 100, log_noise: str = LOG_NOISE) -> dict:
    """The log of ``arm`` with ``seed`` (``log_rate`` samples a second, ``log_noise``) and the default fit's report.

    The report's estimates, kept terms, warnings and time.
    """
    plant = folder / "arm.json"
    plant.write_text(json.dumps({**BASE, **arm}))
    noise = ["--log-noise", log_noise] if log_noise != "none" else []
    run(["fjsac-simulate", "--plant", str(plant), "--gains", str(GAINS), *LOOP, *in_loop, "--seed", str(seed), "--log",
         str(folder / "run.csv"), "--log-rate", str(log_rate), *noise, "--out", str(folder / "sim")])
    t0 = time.perf_counter()
    run(["fjsac-identify", "--log", str(folder / "run.csv"), "--gains", str(GAINS), *LOOP, *extra, "--out",
         str(folder / "id")])
    seconds = time.perf_counter() - t0
    report = json.loads((folder / "id" / "identification.json").read_text())
    tested = (report["selection"] or {}).get("terms", [])
    kept = [t["name"] for t in tested if t["kept"]]
    return {"seed": seed, "seconds": seconds, "kept": kept, "z": {t["name"]: t["z"] for t in tested},
            "warnings": report["warnings"],
            "method": report["method_used"],
            "estimates": {n: [e["value"], e["std_error"]] for n, e in report["estimates"].items()}}


def truth(arm: dict) -> dict[str, float]:
    """The true value of every name the fit can report for ``arm`` (the terms per joint)."""
    out = {"k1": BASE["stiffness"][0], "k2": BASE["stiffness"][1], "payload": BASE["payload_mass"]}
    for field, value in arm.items():
        pair = value if isinstance(value, list) else [value, value]
        out[f"{field}1"], out[f"{field}2"] = pair
    return out


def row(name: str, arm: dict, result: dict) -> str:
    """One Markdown row: the stiffness and payload errors, the terms kept and what the report warns."""
    true, est = truth(arm), result["estimates"]

    def pct(n):
        return f"{100.0 * (est[n][0] / true[n] - 1.0):+.2f} %"

    terms = ", ".join(f"{n} {est[n][0]:.4g} ± {est[n][1]:.2g}" for n in result["kept"]) or "none"
    warned = "; ".join(w.split(":")[0] for w in result["warnings"]) or "no warnings"
    return (f"| {name} | {pct('k1')} | {pct('k2')} | {est['payload'][0] - true['payload']:+.4f} kg | {terms} | "
            f"{warned} | {result['seconds']:.0f} s |")


def main(argv: list[str] | None = None) -> int:
    """Run the study; 0 on success."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=1, help="log seeds per arm (default 1)")
    p.add_argument("--first-seed", type=int, default=11, help="the first log seed (default 11)")
    p.add_argument("--append", action="store_true",
                   help="add the runs to those already in --out (same select; the coverage over all of them)")
    p.add_argument("--select", default="auto", choices=("auto", "link", "all"), help="fjsac-identify --select")
    p.add_argument("--in-loop-noise", action="store_true",
                   help="run the arm's loop with the README's in-loop noise and 0.5 N·m disturbance at the motors")
    p.add_argument("--log-rate", type=int, default=100,
                   help="the log's samples per second (default 100; --append needs the saved study's)")
    p.add_argument("--log-noise", default=LOG_NOISE,
                   help=f"fjsac-simulate --log-noise, or none (default {LOG_NOISE}; --append needs the saved study's)")
    p.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS), metavar="ARM",
                   help="which arms (default all): " + "; ".join(ARMS))
    p.add_argument("--out", default=str(HERE / "transmission_identification.json"))
    args = p.parse_args(argv)
    results = {}
    if args.append and Path(args.out).exists():
        before = json.loads(Path(args.out).read_text())
        if before["select"] != args.select or before.get("in_loop", []) != (IN_LOOP if args.in_loop_noise else []) \
                or before.get("log_rate", 100) != args.log_rate or before["log_noise"] != args.log_noise:
            p.error(f"--append: {args.out} was made with other --select / --in-loop-noise / --log-rate / --log-noise "
                    "settings")
        results = before["results"]
    lines = ["| the arm's transmission | k1 | k2 | payload | terms kept (estimate ± SE) | the report | time |",
             "|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, arm) in enumerate(ARMS.items()):
            if name not in args.arms:
                continue
            results.setdefault(name, [])
            done = {r["seed"] for r in results[name]}
            for s in range(args.first_seed - 11, args.first_seed - 11 + args.seeds):
                if 11 + s in done:
                    continue
                folder = Path(tmp) / f"{i}_{s}"
                folder.mkdir()
                result = identify(arm, 11 + s, folder, ["--select", args.select], IN_LOOP if args.in_loop_noise else [],
                                  args.log_rate, args.log_noise)
                results[name].append(result)
                lines.append(row(name, arm, result))
                print(lines[-1], flush=True)
    coverage = {name: coverage_table(ARMS[name], runs) for name, runs in results.items() if len(runs) > 2}
    Path(args.out).write_text(json.dumps({"arms": ARMS, "base": BASE, "loop": LOOP, "log_noise": args.log_noise,
                                          "log_rate": args.log_rate, "in_loop": IN_LOOP if args.in_loop_noise else [],
                                          "select": args.select, "results": results, "coverage": coverage},
                                         indent=1) + "\n")
    print("\n".join(lines))
    for name, table in coverage.items():
        print(f"\n{name}: {len(results[name])} seeds\n\n| parameter | detected | within 2 SE | median SE / spread |"
              "\n|---|---|---|---|")
        for n, c in table.items():
            print(f"| {n} | {c['detected']} | {c['within_2se']} | {c['se_over_spread']:.2f} |")
    return 0


def coverage_table(arm: dict, runs: list[dict]) -> dict[str, dict]:
    """Per true parameter: how often it was fitted, how often within 2 SE of the truth, median SE / spread."""
    import numpy as np

    out = {}
    for name, value in truth(arm).items():
        fitted = [r["estimates"][name] for r in runs if name in r["estimates"]]
        if not fitted:
            out[name] = {"detected": f"0 of {len(runs)}", "within_2se": "-", "se_over_spread": float("nan")}
            continue
        values, errors = np.array([f[0] for f in fitted]), np.array([f[1] for f in fitted])
        inside = int(np.sum(np.abs(values - value) <= 2 * errors))
        spread = float(np.std(values, ddof=1)) if len(values) > 1 else float("nan")
        out[name] = {"detected": f"{len(fitted)} of {len(runs)}", "within_2se": f"{inside} of {len(fitted)}",
                     "se_over_spread": float(np.median(errors) / spread) if spread > 0 else float("nan")}
    return out


if __name__ == "__main__":
    raise SystemExit(main())
