"""Gain sets on 24 random paths none of them was tuned or checked on, at 5 stiffness values each.

``python docs/task_check.py paper results/tune/gains.json [more gains files]`` runs every gain set (DSAC)
on ``random:800000`` … ``random:800023`` at k = 150, 230, 370, 580 and 900 N·m/rad (60 s, the ideal
loop), prints the divergences and each set's worst and median ratio to the paper's gains over the paths
(the worst corner overshoot and RMS model-following error over the stiffness values of a path), and
writes ``docs/task_check.json``. ``paper`` stands for the paper's DSAC gains.

``python docs/task_check.py --box paper GAINS.json ...`` runs the same paths at 12 points of the box
k1, k2 ∈ [150, 900] N·m/rad, payload ∈ [0, 2] kg (its 8 corners and 4 uniform draws, seed 7), where
the paper's gains diverge on some runs: its ratios are tuned / paper at the same path and plant over
the runs the paper's gains survive, plus the peak torque's (``docs/box_check.json``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import fjsac_jax as fj  # noqa: E402

PATHS = [f"random:{800000 + i}" for i in range(24)]
STIFFNESS = [150.0, 230.0, 370.0, 580.0, 900.0]


def box_points() -> np.ndarray:
    """(k1, k2, payload) of the box check: the 8 corners of the box, then 4 uniform draws."""
    corners = [(k1, k2, m) for k1 in (150.0, 900.0) for k2 in (150.0, 900.0) for m in (0.0, 2.0)]
    rng = np.random.default_rng(7)
    draws = [(rng.uniform(150, 900), rng.uniform(150, 900), rng.uniform(0, 2)) for _ in range(4)]
    return np.array(corners + draws)


def per_run(gains, controller: str) -> dict[str, np.ndarray]:
    """Per path and box point: divergence, worst corner overshoot, RMS model error and peak torque (inf if diverged)."""
    pts, base = box_points(), fj.default_plant()
    plants = fj.plant_batch(stiffness=pts[:, :2], payload_mass=pts[:, 2])
    members = fj.scenario_grid(plants, [fj.path_from_option(p, 60.0, base) for p in PATHS])
    m = fj.sweep(members, gains, fj.SimConfig(duration=60.0, controller=controller)).metrics
    shape = (len(PATHS), len(pts))
    diverged = np.asarray(m.diverged).astype(bool).reshape(shape)
    over = np.nanmax(np.asarray(m.corner_overshoots), axis=1).reshape(shape)
    values = {"overshoot": over, "rms": np.asarray(m.model_error_rms).reshape(shape),
              "torque": np.asarray(m.torque_peak).reshape(shape)}
    return {"diverged": diverged, **{k: np.where(diverged, np.inf, v) for k, v in values.items()}}


def box_main(names: list[str]) -> int:
    """The box check for the paper's gains and the gains files ``names``."""
    paper = per_run(fj.paper_gains("DSAC"), "DSAC")
    kept = ~paper["diverged"]
    out = {"paths": PATHS, "box_points": box_points().tolist(), "paper_diverged": int(paper["diverged"].sum()),
           "versions": {"jax": jax.__version__}, "gains": {}}
    print(f"paper: diverged {out['paper_diverged']} of {kept.size}")

    def ratios(gains, controller):
        run = per_run(gains, controller)
        return run["diverged"], {key: run[key][kept] / np.where(paper[key][kept] > 0, paper[key][kept], np.nan)
                                 for key in ("overshoot", "rms", "torque")}

    return report(out, names, ratios, " where it did not diverge", "box_check.json")


def report(out: dict, names: list[str], ratios, where: str, filename: str) -> int:
    """Each gains file's divergences and worst and median ratios, printed and written to ``docs/filename``.

    ``ratios(gains, controller)`` returns the runs' divergence flags and a ratio array per metric.
    """
    for name in names:
        diverged, per_key = ratios(*fj.load_gains(name))
        row = {"diverged": int(diverged.sum()), "runs": int(diverged.size),
               **{f"{key}_worst": float(np.nanmax(r)) for key, r in per_key.items()},
               **{f"{key}_median": float(np.nanmedian(r)) for key, r in per_key.items()}}
        out["gains"][name] = row
        text = ", ".join(f"{key} {row[key + '_worst']:.3f}/{row[key + '_median']:.3f}" for key in per_key)
        print(f"{name}: diverged {row['diverged']} of {row['runs']}; worst/median ratio to the paper{where}: {text}")
    (Path(__file__).parent / filename).write_text(json.dumps(out, indent=1) + "\n")
    return 0


def worst_per_path(gains, controller: str) -> dict[str, np.ndarray]:
    """Per path: which runs diverged, and the worst overshoot and RMS error over the stiffness values."""
    base = fj.default_plant()
    members = fj.scenario_grid(fj.plant_batch(stiffness=STIFFNESS), [fj.path_from_option(p, 60.0, base)
                                                                      for p in PATHS])
    m = fj.sweep(members, gains, fj.SimConfig(duration=60.0, controller=controller)).metrics
    shape = (len(PATHS), len(STIFFNESS))
    diverged = np.asarray(m.diverged).astype(bool).reshape(shape)
    rms = np.where(diverged, np.inf, np.asarray(m.model_error_rms).reshape(shape))
    over = np.where(diverged, np.inf, np.nanmax(np.asarray(m.corner_overshoots), axis=1).reshape(shape))
    return {"diverged": diverged, "rms": rms.max(axis=1), "overshoot": over.max(axis=1)}


def main(argv: list[str]) -> int:
    """Run the check for ``paper`` and the gains files named in ``argv`` (``--box`` first: the box check)."""
    box = bool(argv) and argv[0] == "--box"
    argv = argv[1:] if box else argv
    if not argv or argv[0] != "paper":
        print("usage: python docs/task_check.py [--box] paper GAINS.json [GAINS.json ...]", file=sys.stderr)
        return 2
    if box:
        return box_main(argv[1:])
    paper = worst_per_path(fj.paper_gains("DSAC"), "DSAC")
    out = {"paths": PATHS, "stiffness": STIFFNESS, "versions": {"jax": jax.__version__}, "gains": {}}

    def ratios(gains, controller):
        run = worst_per_path(gains, controller)
        return run["diverged"], {key: run[key] / paper[key] for key in ("overshoot", "rms")}

    return report(out, argv[1:], ratios, "", "task_check.json")


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
