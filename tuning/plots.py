"""Figures of a tuning run (matplotlib, no display needed)."""

from __future__ import annotations

from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fjsac_jax.files import save_figure  # noqa: E402


def _worst_overshoot(m: dict[str, Any]) -> np.ndarray:
    overs = np.asarray(m["corner_overshoots"], dtype=float)
    if overs.ndim < 2 or overs.shape[1] == 0:
        return np.full(len(m["diverged"]), np.nan)
    out = np.max(np.where(np.isnan(overs), -np.inf, overs), axis=1)
    return np.where(np.isneginf(out), np.nan, out)


def _finite(values) -> np.ndarray:
    """Diverged members (inf) are drawn as gaps."""
    v = np.asarray(values, dtype=float)
    return np.where(np.isfinite(v), v, np.nan)


def plot_tuning(path, history: list[dict[str, Any]], evaluation: dict[str, Any], rollout, paper_rollout=None) -> None:
    """The run at a glance: loss, held-out metrics per path, stable edges, the worst corner.

    Paper gains dashed, tuned solid; the tuned path beside the paper gains' at the corner
    the paper gains overshoot most. One quantity per axis. The held-out panels run over stiffness for stiffness-only
    tuning and over the held-out members (sorted by the paper gains' value on the
    first path) for ``--uncertain``.
    """
    fig, axes = plt.subplots(2, 3, figsize=(17, 9.5))
    _loss_panel(axes[0, 0], history)
    paths = evaluation["held_out"]["paths"]
    ks = np.asarray(paths[0]["stiffness"], dtype=float)
    by_member = ks.ndim > 1 or bool(evaluation.get("uncertain"))
    order = (np.argsort(np.asarray(paths[0]["paper"]["metrics"]["model_error_rms"])) if by_member
             else np.arange(ks.shape[0]))
    xs = np.arange(order.size) if by_member else ks
    xlabel = ("held-out plant (sorted by the paper gains' RMS error)" if by_member
              else "joint stiffness k [N·m/rad]")
    panels = ((axes[0, 1], lambda m: _worst_overshoot(m) * 1e3, "worst corner overshoot [mm]"),
              (axes[0, 2], lambda m: np.asarray(m["model_error_rms"], float) * 1e3,
               "RMS model-following error [mm]"),
              (axes[1, 0], lambda m: np.asarray(m["torque_peak"], float), "peak joint torque [N·m]"))
    for ax, value, label in panels:
        for i, entry in enumerate(paths):
            for key, style in (("paper", "--"), ("tuned", "-")):
                y = _finite(value(entry[key]["metrics"]))[order]
                if np.all(np.isnan(y)) and not np.any(entry[key]["metrics"]["diverged"]):
                    continue  # the metric does not apply to this path (no corners)
                tag = "tuned" if entry["tuned_on"] else "held out"
                ax.plot(xs, y, style, color=f"C{i}", marker="o" if key == "tuned" else None, ms=3,
                        label=f"{entry['path']} ({tag}), {key}")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label)
        if not by_member:
            ax.set_xscale("log")
        ax.set_title(label.split(" [")[0])
    # One legend for the three panels, below them (every path has a model-following error).
    handles, labels = axes[0, 2].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4, max(1, len(labels))), fontsize=8, frameon=False)
    _edge_panel(axes[1, 1], paths, evaluation.get("k_range"))
    _zoom_panel(axes[1, 2], rollout, paper_rollout, evaluation.get("trajectory_title", "tuned path"))
    fig.suptitle("Paper gains (dashed) vs tuned (solid) on every path, worst over the held-out plants", fontsize=11)
    rows = -(-len(labels) // 4)
    fig.tight_layout(rect=(0, 0.025 * rows + 0.01, 1, 1))
    save_figure(fig, path)


def _loss_panel(ax, history: list[dict[str, Any]]) -> None:
    good = [h for h in history if not h.get("rejected")]
    ax.semilogy([h["iteration"] for h in good], [h["loss"] for h in good], "k-")
    best = np.minimum.accumulate([h["loss"] for h in good]) if good else []
    ax.semilogy([h["iteration"] for h in good], best, "C3-", lw=1, label="best so far")
    ax.set_xlabel("iteration (CMA-ES: generation)")
    ax.set_ylabel("training loss (1 per term = the starting gains)")
    ax.set_title("training loss")
    ax.legend(fontsize=8)


def _edge_panel(ax, paths: list[dict[str, Any]], k_range) -> None:
    """Per path, the stiffness from which each gain set is stable (log sweep), the user's range shaded."""
    names = [p["path"] for p in paths]
    for j, key in enumerate(("paper", "tuned")):
        for i, entry in enumerate(paths):
            edge = entry[key]["edge"]
            lo, hi, _ = edge["swept"]
            start = edge["stable_from"]
            y = i + (-0.18 if key == "paper" else 0.18)  # the axis is inverted: paper on top
            if start is None:
                ax.plot([lo, hi], [y, y], color="C3", lw=6, solid_capstyle="butt")
                continue
            ax.plot([start, hi], [y, y], color="0.55" if key == "paper" else "C2", lw=6, solid_capstyle="butt",
                    label=f"{key} gains stable" if i == 0 else None)
            if edge["diverged_below"] is not None:
                ax.plot([lo, edge["diverged_below"]], [y, y], color="C3", lw=6, alpha=0.35, solid_capstyle="butt",
                        label="diverged" if i == 0 and j == 0 else None)
    if k_range:
        ax.axvspan(k_range[0], k_range[1], color="C0", alpha=0.12, label="your stiffness range")
    ax.set_xscale("log")
    ax.set_yticks(range(len(names)), names)
    ax.set_ylim(-0.6, len(names) - 0.4)
    ax.invert_yaxis()
    ax.set_xlabel("joint stiffness k [N·m/rad] (log sweep)")
    ax.set_title("where each gain set stays stable (upper bar paper, lower tuned)")
    ax.legend(fontsize=7, loc="lower right")


def _zoom_panel(ax, rollout, paper_rollout, title: str) -> None:
    """The end-effector path at the corner the paper gains overshoot most, zoomed to a few overshoots.

    On a path without corners: where they run farthest from the reference model.
    """
    from fjsac_jax.metrics import compute_metrics

    wp = np.asarray(rollout.trajectory.waypoints)
    ref = paper_rollout if paper_rollout is not None else rollout
    overs = [np.asarray(compute_metrics(r).corner_overshoots, float) for r in (ref, rollout)]
    corners = np.asarray(rollout.trajectory.corners) if rollout.trajectory.corners is not None else np.zeros(0)
    if corners.size and np.isfinite(overs[0]).any():
        k = int(np.nanargmax(overs[0]))
        centre = wp[corners[k]]
        span = max(0.03, 2.5 * float(np.nanmax([o[k] for o in overs if np.isfinite(o[k])])))
    else:
        err = np.linalg.norm(np.asarray(ref.y[:, :2]) - np.asarray(ref.y_m[:, :2]), axis=1)
        i = int(np.argmax(err))
        centre, span = np.asarray(ref.y[i, :2]), max(0.03, 2.5 * float(err[i]))
    x_rd = np.asarray(rollout.x_rd)
    ax.plot(x_rd[:, 0], x_rd[:, 1], "k--", lw=1, label="desired")
    if paper_rollout is not None:
        ax.plot(np.asarray(paper_rollout.y[:, 0]), np.asarray(paper_rollout.y[:, 1]), "C0-", lw=1.2,
                label="paper gains")
    ax.plot(np.asarray(rollout.y[:, 0]), np.asarray(rollout.y[:, 1]), "C1-", lw=1.6, label="tuned")
    ax.set_xlim(centre[0] - span, centre[0] + span)
    ax.set_ylim(centre[1] - span, centre[1] + span)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{title.replace(' (', chr(10) + '(', 1)}\nzoomed to ±{span * 1e3:.0f} mm around the paper gains' "
                 "worst corner", fontsize=8)
    ax.legend(fontsize=8)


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
