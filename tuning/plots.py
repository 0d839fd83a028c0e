"""Figures of a tuning run (matplotlib, no display needed)."""

from __future__ import annotations

from typing import Any

import matplotlib

matplotlib.use("Agg")
import os  # noqa: E402
from pathlib import Path  # noqa: E402

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save_figure(fig, path) -> None:
    """Save atomically: a temporary file in the same folder, then a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    plt.close(fig)


def plot_tuning(path, history: list[dict[str, Any]], evaluation: dict[str, Any], rollout, paper_rollout=None) -> None:
    """Loss curve, held-out metrics (paper vs tuned), the tuned (and paper) path over the desired one.

    The held-out panels run over stiffness for stiffness-only tuning and over the
    held-out members (sorted by the paper gains' value) for ``--uncertain``; on a
    path without corners the top panel shows the RMS path error instead.
    """
    fig, axes = plt.subplots(2, 2, figsize=(12, 9))
    ax = axes[0, 0]
    good = [h for h in history if not h.get("rejected")]
    its = [h["iteration"] for h in good]
    ax.semilogy(its, [h["loss"] for h in good], "k-", label="loss (accepted iterates)")
    for name in ("overshoot", "tracking", "oscillation"):
        ax.semilogy(its, [np.mean(h[name]) for h in good], label=f"mean {name} [m]", alpha=0.7)
    rejected = [h["iteration"] for h in history if h.get("rejected")]
    if rejected and good:
        # Mark each rejected (diverged) iterate at the last accepted loss before it.
        level = [next((g["loss"] for g in reversed(good) if g["iteration"] < r), good[0]["loss"]) for r in rejected]
        ax.plot(rejected, level, "rx", label=f"rejected: a member diverged ({len(rejected)})")
    ax.set_xlabel("iteration")
    ax.set_title("training loss and smooth terms (train batch)")
    ax.legend(fontsize=8)
    ks = np.asarray(evaluation["stiffness"], dtype=float)
    by_member = ks.ndim > 1 or bool(evaluation.get("uncertain"))
    corners = np.asarray(evaluation["paper"]["metrics"]["corner_overshoots"], dtype=float).shape[-1] > 0

    def top(m):
        if corners:
            overs = np.asarray(m["corner_overshoots"], dtype=float)
            return np.max(np.where(np.isnan(overs), -np.inf, overs), axis=1)
        return np.asarray(m["path_error_rms"], dtype=float)

    order = np.argsort(top(evaluation["paper"]["metrics"])) if by_member else np.arange(ks.shape[0])
    xs = np.arange(order.size) if by_member else ks
    for key, style in (("paper", "o--"), ("tuned", "s-")):
        m = evaluation[key]["metrics"]
        axes[0, 1].plot(xs, top(m)[order], style, ms=3 if by_member else 6, label=key)
        axes[1, 0].plot(xs, np.asarray(m["torque_peak"])[order], style, ms=3, label=f"{key} peak torque")
        axes[1, 0].plot(xs, np.asarray(m["model_error_rms"])[order] * 1e3, style, ms=3, alpha=0.5,
                        label=f"{key} RMS model error [mm]")
    xlabel = "held-out member (sorted by the paper gains' value)" if by_member else "joint stiffness k [N·m/rad]"
    if not by_member:
        for k in evaluation.get("train_k", []):
            axes[0, 1].axvline(k, color="0.85", zorder=0)
    axes[0, 1].set_xlabel(xlabel)
    axes[0, 1].set_ylabel("worst corner overshoot [m]" if corners else "RMS path error [m] (no corners)")
    axes[0, 1].set_title("held-out evaluation" + ("" if by_member else " (grey: train k)"))
    axes[0, 1].legend()
    axes[1, 0].set_xlabel(xlabel)
    axes[1, 0].set_title("peak torque [N·m] and RMS model-following error")
    axes[1, 0].legend(fontsize=8)
    ax = axes[1, 1]
    wp = np.asarray(rollout.trajectory.waypoints)
    ax.plot(wp[:, 0], wp[:, 1], "k--", lw=1, label="desired")
    if paper_rollout is not None:
        ax.plot(np.asarray(paper_rollout.y[:, 0]), np.asarray(paper_rollout.y[:, 1]), "C0-", lw=0.9,
                alpha=0.7, label="paper gains")
    ax.plot(np.asarray(rollout.y[:, 0]), np.asarray(rollout.y[:, 1]), "C1-", lw=1.2, label="tuned")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(evaluation.get("trajectory_title", "tuned end-effector path"))
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path)


def plot_pareto(path, points: list[dict[str, Any]], paper: dict[str, Any]) -> None:
    """Worst overshoot and RMS error against peak torque, paper gains marked."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    peak = [p["summary"]["torque_peak"] for p in points]
    for ax, key, label in ((axes[0], "worst_overshoot", "worst corner overshoot [m]"),
                           (axes[1], "model_error_rms", "worst RMS model-following error [m]")):
        ax.plot(peak, [p["summary"][key] for p in points], "o-", label="tuned (torque weight sweep)")
        for p, x in zip(points, peak, strict=True):
            ax.annotate(f"w={p['torque_weight']:.3g}", (x, p["summary"][key]), fontsize=7)
        ax.plot(paper["summary"]["torque_peak"], paper["summary"][key], "r*", ms=14, label="paper gains")
        ax.set_xlabel("peak torque over held-out k [N·m]")
        ax.set_ylabel(label)
        ax.legend(fontsize=8)
    fig.suptitle("Pareto front of the torque-penalty weight")
    fig.tight_layout()
    save_figure(fig, path)
