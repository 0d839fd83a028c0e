"""Gain sets against a harmonic drive's Coulomb friction and stiffening spring (SPEC §1b).

``python docs/friction_study.py [GAINS.json ...]`` runs the paper's DSAC gains and each gains file
on SPEC §1's arm (k = 500 N·m/rad) on the ideal loop with 30 N·m torque limits, over 60 s of the
square, with the motors' Coulomb friction F_c at 0, 2.5, 5 and 10 % of the limit (v_s = 0.02 rad/s)
and, separately, a spring 0, 15 and 30 % stiffer at 0.05 rad of deflection (k3 = s k / (3 · 0.05²)).
For each it reports the worst corner overshoot, the RMS model-following error, the stick-slip at the
corners (the time the motors spend stuck, |q̇_m| < v_s, and how often their rate changes sign,
within 5 s after each corner) and the stable stiffness edge (the lowest k of a log grid from 20 to
500 N·m/rad from which every stiffer grid point holds).
Writes ``docs/friction_study.json`` and prints Markdown tables.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import fjsac_jax as fj  # noqa: E402

HERE = Path(__file__).resolve().parent
LIMIT = 30.0
V_S = 0.02
COULOMB = (0.0, 0.025, 0.05, 0.10)  # fractions of the limit
STIFFENING = (0.0, 0.15, 0.30)  # tangent stiffness increase at 0.05 rad
EDGE_GRID = np.geomspace(20.0, 500.0, 24)
CONFIG = fj.SimConfig(duration=60.0)
LOOP = fj.loop_settings(torque_limit=LIMIT)


def arms(k: np.ndarray, coulomb: float = 0.0, stiffening: float = 0.0) -> fj.PlantParams:
    """Plants at the stiffnesses ``k`` with the given friction and stiffening (both joints)."""
    k = np.asarray(k, float)
    n = k.size
    return fj.plant_batch(stiffness=k, motor_coulomb=np.full(n, coulomb * LIMIT),
                          coulomb_velocity=np.full(n, V_S),
                          stiffness_cubic=stiffening * k / (3.0 * 0.05**2))


def stick_slip(rollout, index: int) -> tuple[float, int]:
    """Stuck time [s] and rate sign changes of the motors within 5 s after the square's corners."""
    t = np.asarray(rollout.t[index])
    rate = np.gradient(np.asarray(rollout.q_m[index]), t, axis=0)
    near = np.zeros_like(t, bool)
    for corner in (15.0, 30.0, 45.0):
        near |= (t >= corner) & (t < corner + 5.0)
    stuck = float(np.sum(np.abs(rate[near]) < V_S) * (t[1] - t[0]))
    flips = int(np.sum(np.diff(np.sign(rate[near]), axis=0) != 0))
    return stuck, flips


def stable_edge(gains, coulomb: float, stiffening: float) -> float:
    """The lowest grid stiffness from which every stiffer one holds (inf if the stiffest diverges)."""
    r = fj.simulate_batch(arms(EDGE_GRID, coulomb, stiffening), gains, CONFIG, loop=LOOP)
    diverged = np.asarray(r.diverged)
    if diverged[-1]:
        return float("inf")
    bad = np.flatnonzero(diverged)
    return float(EDGE_GRID[bad[-1] + 1]) if bad.size else float(EDGE_GRID[0])


def evaluate(gains) -> dict:
    """Every case of one gain set."""
    out = {"coulomb": [], "stiffening": []}
    for kind, values in (("coulomb", COULOMB), ("stiffening", STIFFENING)):
        batch = [arms([500.0], c, 0.0) if kind == "coulomb" else arms([500.0], 0.0, c) for c in values]
        plants = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *batch)
        r = fj.simulate_batch(plants, gains, CONFIG, loop=LOOP)
        m = jax.vmap(fj.compute_metrics)(r)
        for i, value in enumerate(values):
            stuck, flips = stick_slip(r, i)
            c, s = (value, 0.0) if kind == "coulomb" else (0.0, value)
            out[kind].append({"value": value, "overshoot_worst": float(np.max(np.asarray(m.corner_overshoots)[i])),
                              "model_error_rms": float(np.asarray(m.model_error_rms)[i]),
                              "torque_peak": float(np.asarray(m.torque_peak)[i]),
                              "diverged": bool(np.asarray(r.diverged)[i]), "stuck_s": stuck, "rate_flips": flips,
                              "stable_from": stable_edge(gains, c, s)})
    return out


def table(name: str, result: dict, kind: str) -> list[str]:
    """Markdown rows of one gain set for one kind of case."""
    what = "F_c [% of limit]" if kind == "coulomb" else "stiffer at 0.05 rad [%]"
    lines = [f"| {name}: {what} | worst overshoot [mm] | RMS model error [mm] | peak torque [N·m] | stuck near "
             "corners [s] | rate sign changes | stable from k [N·m/rad] |", "|---|---|---|---|---|---|---|"]
    for e in result[kind]:
        lines.append(f"| {100 * e['value']:g} | {1e3 * e['overshoot_worst']:.2f} | {1e3 * e['model_error_rms']:.2f} | "
                     f"{e['torque_peak']:.1f} | {e['stuck_s']:.2f} | {e['rate_flips']} | {e['stable_from']:.0f} |")
    return lines


def main(files: list[str]) -> int:
    """The study for the paper's gains and ``files``; 2 on a missing file."""
    sets = {"paper DSAC": fj.paper_gains("DSAC")}
    for name in files:
        if not Path(name).is_file():
            print(f"friction_study: no such gains file: {name}", file=sys.stderr)
            return 2
        gains, controller = fj.load_gains(name)
        if controller != "DSAC":
            print(f"friction_study: {name} holds {controller} gains; the study runs DSAC", file=sys.stderr)
            return 2
        sets[name] = gains
    results = {name: evaluate(g) for name, g in sets.items()}
    lines = []
    for kind in ("coulomb", "stiffening"):
        for name, result in results.items():
            lines += table(name, result, kind) + [""]
    print("\n".join(lines))
    (HERE / "friction_study.json").write_text(json.dumps(
        {"limit": LIMIT, "coulomb_velocity": V_S, "edge_grid": EDGE_GRID.tolist(), "results": results,
         "versions": {"jax": jax.__version__}}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
