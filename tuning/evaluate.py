"""Held-out evaluation of gain sets with the exact SPEC §7 metrics, and the goal check."""

from __future__ import annotations

from typing import Any

import numpy as np

from fjsac_jax.config import SimConfig
from fjsac_jax.gains import Gains
from fjsac_jax.metrics import metrics_to_dict
from fjsac_jax.params import PlantParams, default_plant, plant_batch
from fjsac_jax.sweep import sweep

#: The issue's goal for tuned vs paper gains on the held-out stiffness values.
GOAL = {
    "worst_overshoot": 0.2,  # at most 0.2× the paper's worst corner overshoot
    "model_error_rms": 0.5,  # at most 0.5× the paper's (worst-over-k) RMS model-following error
    "torque_peak": 1.0,  # peak torque no higher than the paper's
    "residual_oscillation": 1.0,  # residual oscillation no worse
}


def evaluate_gains(
    gains: Gains,
    stiffness: np.ndarray,
    config: SimConfig,
    *,
    base: PlantParams | None = None,
    chunk: int = 64,
) -> dict[str, Any]:
    """Exact metrics of ``gains`` at each stiffness (every step, reduced inside the scan).

    Returns:
        ``{"stiffness": [...], "metrics": {name: per-k values}, "summary": {...}}``.
    """
    stiffness = np.asarray(stiffness, dtype=np.float64)
    base = base if base is not None else default_plant()
    result = sweep(plant_batch(base, stiffness=stiffness), gains, config, chunk_size=chunk)
    per = metrics_to_dict(result.metrics)
    return {"stiffness": stiffness.tolist(), "metrics": per, "summary": summarize(per)}


def summarize(per: dict[str, list]) -> dict[str, Any]:
    """Worst case over the stiffness values of each metric (inf if any diverged)."""
    overs = np.asarray(per["corner_overshoots"], dtype=float)
    osc = np.asarray(per["residual_oscillation"], dtype=float)
    return {
        "worst_overshoot": float(np.nanmax(overs)) if np.isfinite(overs).any() else float("inf"),
        "mean_overshoot": float(np.nanmean(overs)),
        "model_error_rms": float(np.max(per["model_error_rms"])),
        "path_error_rms": float(np.max(per["path_error_rms"])),
        "torque_peak": float(np.max(per["torque_peak"])),
        "torque_rms": float(np.max(per["torque_rms"])),
        "residual_oscillation": float(np.max(np.nanmean(osc, axis=1))),
        "deflection_peak": float(np.max(per["deflection_peak"])),
        "diverged_count": int(np.sum(per["diverged"])),
    }


def compare_to_goal(paper: dict[str, Any], tuned: dict[str, Any]) -> dict[str, Any]:
    """Ratios tuned / paper of the summary numbers and whether each goal holds."""
    ratios = {
        name: tuned["summary"][name] / paper["summary"][name]
        for name in ("worst_overshoot", "mean_overshoot", "model_error_rms", "path_error_rms",
                     "torque_peak", "torque_rms", "residual_oscillation", "deflection_peak")
    }
    checks = {name: bool(ratios[name] <= limit) for name, limit in GOAL.items()}
    checks["no_divergence"] = tuned["summary"]["diverged_count"] == 0
    return {"ratios": ratios, "goal": GOAL, "checks": checks, "goal_met": all(checks.values())}
