"""Held-out evaluation of gain sets with the exact SPEC §7 metrics, and the goal check."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fjsac_jax.config import SimConfig
from fjsac_jax.gains import Gains
from fjsac_jax.metrics import metrics_to_dict
from fjsac_jax.params import PlantParams, default_plant, plant_batch
from fjsac_jax.sweep import sweep
from fjsac_jax.trajectory import Trajectory

#: The goal for tuned vs paper gains on the held-out stiffness values (stiffness-only tuning).
GOAL = {
    "worst_overshoot": 0.10,  # at most 0.10× the paper's worst corner overshoot
    "model_error_rms": 0.12,  # at most 0.12× the paper's (worst-over-k) RMS model-following error
    "torque_peak": 1.0,  # peak torque no higher than the paper's
    "residual_oscillation": 1.0,  # residual oscillation no worse
}
#: The goal with several uncertain parameters (``--uncertain``): a wider box, a looser target.
GOAL_UNCERTAIN = {
    "worst_overshoot": 0.3,
    "model_error_rms": 0.5,
    "torque_peak": 1.0,
    "residual_oscillation": 1.0,
}


def evaluate_gains(
    gains: Gains,
    stiffness: np.ndarray | None,
    config: SimConfig,
    *,
    base: PlantParams | None = None,
    plants: PlantParams | None = None,
    trajectory: Trajectory | None = None,
    chunk: int = 64,
) -> dict[str, Any]:
    """Exact metrics of ``gains`` at each stiffness (every step, reduced inside the scan).

    ``plants`` (a batch) replaces ``base`` with one stiffness per member, for
    several uncertain parameters at once; ``trajectory`` is the path (the square
    by default).

    Returns:
        ``{"stiffness": [...], "metrics": {name: per-member values}, "summary": {...}}``.
    """
    if plants is None:
        stiffness = np.asarray(stiffness, dtype=np.float64)
        base = base if base is not None else default_plant()
        plants = plant_batch(base, stiffness=stiffness)
    result = sweep(plants, gains, config, trajectory=trajectory, chunk_size=chunk)
    per = metrics_to_dict(result.metrics)
    k = np.asarray(plants.stiffness)
    shown = k[:, 0] if np.all(k[:, 0] == k[:, 1]) else k
    return {"stiffness": shown.tolist(), "metrics": per, "summary": summarize(per)}


def _nan_reduce(fn, values: np.ndarray) -> float:
    """``fn`` over the measured (non-NaN) entries; NaN when nothing was measured."""
    values = np.asarray(values, dtype=float)
    values = values[~np.isnan(values)]
    return float(fn(values)) if values.size else float("nan")


def summarize(per: dict[str, list]) -> dict[str, Any]:
    """Worst case over the members of each metric (inf if any diverged).

    On a path without corners the overshoot entries are NaN (not applicable), and
    so is the residual oscillation where no segment lasts 2 s (the circle).
    """
    overs = np.asarray(per["corner_overshoots"], dtype=float)
    osc = np.asarray(per["residual_oscillation"], dtype=float)
    if overs.ndim < 2 or overs.shape[1] == 0:
        worst = float("nan")
    else:
        worst = float(np.nanmax(overs)) if np.isfinite(overs).any() else float("inf")
    per_member_osc = [_nan_reduce(np.mean, row) for row in osc.reshape(osc.shape[0], -1)]
    return {
        "worst_overshoot": worst,
        "mean_overshoot": _nan_reduce(np.mean, overs),
        "model_error_rms": float(np.max(per["model_error_rms"])),
        "path_error_rms": float(np.max(per["path_error_rms"])),
        "torque_peak": float(np.max(per["torque_peak"])),
        "torque_rms": float(np.max(per["torque_rms"])),
        "residual_oscillation": _nan_reduce(np.max, per_member_osc),
        "deflection_peak": float(np.max(per["deflection_peak"])),
        "diverged_count": int(np.sum(per["diverged"])),
    }


def _ratio(tuned: float, paper: float) -> float:
    if np.isnan(tuned) or np.isnan(paper):
        return float("nan")
    return tuned / paper if paper != 0 else (float("inf") if tuned > 0 else 1.0)


def compare_to_goal(paper: dict[str, Any], tuned: dict[str, Any], goal: dict[str, float] = GOAL) -> dict[str, Any]:
    """Ratios tuned / paper of the summary numbers and whether each goal (:data:`GOAL` by default) holds."""
    ratios = {
        name: _ratio(tuned["summary"][name], paper["summary"][name])
        for name in ("worst_overshoot", "mean_overshoot", "model_error_rms", "path_error_rms",
                     "torque_peak", "torque_rms", "residual_oscillation", "deflection_peak")
    }
    # A metric that does not apply to the path (NaN for both gain sets) is not checked.
    checks = {name: bool(ratios[name] <= limit) for name, limit in goal.items()
              if not (np.isnan(paper["summary"][name]) and np.isnan(tuned["summary"][name]))}
    checks["no_divergence"] = tuned["summary"]["diverged_count"] == 0
    return {"ratios": ratios, "goal": dict(goal), "checks": checks, "goal_met": all(checks.values())}


#: Rows of ``evaluation.md``: summary key, label, unit scale, unit.
_MD_ROWS = (
    ("worst_overshoot", "worst corner overshoot", 1e3, "mm"),
    ("mean_overshoot", "mean corner overshoot", 1e3, "mm"),
    ("model_error_rms", "RMS model-following error (worst member)", 1e3, "mm"),
    ("path_error_rms", "RMS path error (worst member)", 1e3, "mm"),
    ("residual_oscillation", "residual oscillation (worst member)", 1e3, "mm"),
    ("torque_peak", "peak joint torque", 1.0, "N·m"),
    ("deflection_peak", "peak joint deflection", 1e3, "mrad"),
)


def _cell(value: float, factor: float) -> str:
    if np.isnan(value):
        return "n/a"
    return "∞ (diverged)" if np.isinf(value) else f"{value * factor:.3f}"


def write_evaluation_markdown(path, evaluation: dict[str, Any], paper_gains: Gains, tuned_gains: Gains) -> None:
    """``evaluation.md``: the held-out table (paper vs tuned) and the two gain sets side by side."""
    from fjsac_jax.gains import gains_to_dict

    controller = evaluation["controller"]
    paper, tuned = evaluation["paper"]["summary"], evaluation["tuned"]["summary"]
    comp = evaluation["comparison"]
    members = len(evaluation["stiffness"])
    if evaluation.get("uncertain"):
        box = ", ".join(f"{k} ∈ [{lo:g}, {hi:g}]" for k, (lo, hi) in evaluation["uncertain"].items())
        held_out = (f"{members} held-out members: a fresh seeded uniform sample of {box} plus the box corners "
                    f"(seed {evaluation.get('seed')})")
    else:
        ks = evaluation["stiffness"]
        held_out = f"{members} held-out stiffness values in [{min(ks):g}, {max(ks):g}] N·m/rad"
    lines = [f"# Held-out evaluation: {controller}, paper gains vs tuned", "",
             f"Path: {evaluation.get('path', 'square')}; {held_out}. Exact SPEC §7 metrics over the full "
             "horizon; the worst over the members (any divergence makes it ∞).", "",
             "| metric | paper | tuned | tuned / paper | goal |", "|---|---|---|---|---|"]
    for key, label, factor, unit in _MD_ROWS:
        goal = comp["goal"].get(key)
        check = comp["checks"].get(key)
        mark = "" if goal is None or check is None else f"≤ {goal:g}× — {'met' if check else 'missed'}"
        ratio = comp["ratios"].get(key, float("nan"))
        lines.append(f"| {label} [{unit}] | {_cell(paper[key], factor)} | {_cell(tuned[key], factor)} "
                     f"| {_cell(ratio, 1.0)} | {mark} |")
    lines.append(f"| diverged members | {paper['diverged_count']} | {tuned['diverged_count']} | | "
                 f"none — {'met' if comp['checks']['no_divergence'] else 'missed'} |")
    lines += ["", f"Goal met: **{'yes' if comp['goal_met'] else 'no'}**; tuning took "
              f"{evaluation['tune_seconds']:.0f} s ({evaluation['iterations_done']} iterations).", "",
              "## Gains", "", "| gain | paper | tuned | tuned / paper |", "|---|---|---|---|"]
    start, end = gains_to_dict(paper_gains, controller), gains_to_dict(tuned_gains, controller)
    for name, values in start.items():
        if name == "controller" or not isinstance(values, list):
            continue
        for i, (a, b) in enumerate(zip(values, end[name], strict=True)):
            ratio = f"{b / a:.3g}" if a else "—"
            lines.append(f"| {name}[{i}] | {a:.4g} | {b:.4g} | {ratio} |")
    Path(path).write_text("\n".join(lines) + "\n")
