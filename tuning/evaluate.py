"""Held-out evaluation of gain sets with the exact SPEC §7 metrics, on the tuned and on other paths.

The held-out members are one :class:`~fjsac_jax.Scenario`: for every path (the
ones tuned on and the held-out ones), the held-out plants, and a log sweep of
the joint stiffness that finds where each gain set stops being stable (its
*stable stiffness edge*). Both gain sets run the same members in one sweep
each (one compiled program for all paths).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from fjsac_jax.config import SimConfig
from fjsac_jax.gains import Gains
from fjsac_jax.metrics import metrics_to_dict
from fjsac_jax.params import PlantParams, plant_batch
from fjsac_jax.scenario import Scenario, concat_scenarios, scenario_grid, scenario_size
from fjsac_jax.sweep import sweep
from fjsac_jax.trajectory import Trajectory

from .spec import EDGE_SWEEP

#: Summary metrics a requirement (``--require NAME=...``) can name: key, label, display unit and scale.
REQUIREMENTS = {
    "overshoot": ("worst_overshoot", "worst corner overshoot", "mm", 1e3),
    "model_error": ("model_error_rms", "RMS model-following error", "mm", 1e3),
    "path_error": ("path_error_rms", "RMS path error", "mm", 1e3),
    "oscillation": ("residual_oscillation", "residual oscillation", "mm", 1e3),
    "torque": ("torque_peak", "peak joint torque", "N·m", 1.0),
    "deflection": ("deflection_peak", "peak joint deflection", "mrad", 1e3),
}


def _shown_stiffness(plants: PlantParams) -> list:
    k = np.asarray(plants.stiffness)
    return (k[:, 0] if np.all(k[:, 0] == k[:, 1]) else k).tolist()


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
    if overs.ndim < 2 or overs.shape[1] == 0 or np.all(np.isnan(overs)):
        worst = float("nan")
    else:
        worst = float(np.nanmax(overs)) if np.isfinite(overs).any() else float("inf")
    if np.any(per["diverged"]):
        worst = float("inf") if not math.isnan(worst) else worst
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
    if np.isinf(tuned):
        return float("inf")
    return tuned / paper if paper != 0 else (float("inf") if tuned > 0 else 1.0)


#: Summary metrics whose tuned / paper ratio is reported.
RATIO_KEYS = ("worst_overshoot", "mean_overshoot", "model_error_rms", "path_error_rms", "torque_peak", "torque_rms",
              "residual_oscillation", "deflection_peak")


def summary_ratios(paper: dict[str, Any], tuned: dict[str, Any]) -> dict[str, float]:
    """Tuned / paper of each summary metric (NaN where the metric does not apply to the path)."""
    return {name: _ratio(tuned[name], paper[name]) for name in RATIO_KEYS}


def parse_requirements(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["overshoot=0.1x", "torque=30"]`` → ``{"overshoot": {"ratio": 0.1}, "torque": {"limit": 30.0}}``.

    ``NAME=Rx`` bounds the tuned / paper ratio; ``NAME=V`` the value itself, in the
    metric's display unit (mm, N·m or mrad; see :data:`REQUIREMENTS`).

    Raises:
        ValueError: for an unknown name, a malformed or non-positive value.
    """
    out: dict[str, dict[str, Any]] = {}
    for item in items or []:
        for part in item.split(","):
            if not part.strip():
                continue
            name, sep, text = part.strip().partition("=")
            if not sep or name not in REQUIREMENTS:
                raise ValueError(f"--require takes NAME=VALUE or NAME=RATIOx with NAME one of "
                                 f"{', '.join(REQUIREMENTS)}; got {part!r}")
            text = text.strip().lower()
            ratio = text.endswith("x")
            unit = REQUIREMENTS[name][2].lower()
            number = text[:-1] if ratio else text.removesuffix(unit.replace("·", "")).removesuffix(unit)
            try:
                value = float(number)
            except ValueError:
                value = math.nan
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"--require {name}: need a number > 0 ({REQUIREMENTS[name][2]}) or a ratio to "
                                 f"the paper gains like 0.5x, got {text!r}")
            out[name] = {"ratio": value} if ratio else {"limit": value}
    return out


def check_requirements(paper: dict[str, Any], tuned: dict[str, Any],
                       requirements: dict[str, dict[str, Any]]) -> dict[str, bool]:
    """Which requirements the tuned summary meets (a metric that does not apply is left out)."""
    checks = {}
    for name, req in requirements.items():
        key, _, _, scale = REQUIREMENTS[name]
        value = tuned[key]
        if np.isnan(value):
            continue
        if "ratio" in req:
            checks[name] = bool(_ratio(value, paper[key]) <= req["ratio"])
        else:
            checks[name] = bool(value * scale <= req["limit"])
    if requirements:
        checks["no_divergence"] = tuned["diverged_count"] == 0
    return checks


def stable_edge(stiffness: np.ndarray, diverged: np.ndarray) -> dict[str, Any]:
    """Where a log sweep of the stiffness stays stable.

    Returns:
        ``stable_from``: the lowest swept k from which every higher swept value is
        stable (None if the highest diverged); ``diverged_below``: the swept value just
        under it (None if nothing below diverged); ``diverged_above``: swept values above
        ``stable_from``... never, by construction, so instead ``unstable_within``: any
        diverged swept values above the lowest stable one (islands of divergence).
    """
    k = np.asarray(stiffness, float)
    bad = np.asarray(diverged, bool)
    order = np.argsort(k)
    k, bad = k[order], bad[order]
    if bad[-1]:
        start = None
    else:
        last_bad = np.flatnonzero(bad)
        start = 0 if last_bad.size == 0 else int(last_bad[-1]) + 1
    stable_from = None if start is None else float(k[start])
    below = None if start in (None, 0) else float(k[start - 1])
    first_good = np.flatnonzero(~bad)
    islands = [] if first_good.size == 0 else k[first_good[0]:][bad[first_good[0]:]].tolist()
    return {"stable_from": stable_from, "diverged_below": below, "swept": [float(k[0]), float(k[-1]), int(k.size)],
            "unstable_within": islands}


@dataclasses.dataclass
class HeldOutSet:
    """The held-out members of a tuning run: for every path, held-out plants and an edge sweep.

    Attributes:
        members: all members, one :class:`Scenario` (path-major: path 0's plants, its edge
            sweep, then path 1's, ...).
        paths: the path labels (``--path`` values), the tuned ones first.
        tuned: for each path, whether it was tuned on.
        slices: for each path, ``(held-out plants, edge sweep)`` as slices into the members.
        edge_k: the stiffness values of the edge sweep.
    """

    members: Scenario
    paths: list[str]
    tuned: list[bool]
    slices: list[tuple[slice, slice]]
    edge_k: np.ndarray


def held_out_set(paths: dict[str, Trajectory], tuned: list[str], plants: PlantParams, base: PlantParams,
                 edge_sweep: tuple[float, float, int] = EDGE_SWEEP) -> HeldOutSet:
    """The held-out members for ``paths`` (label → path; ``tuned`` names the ones tuned on)."""
    edge_k = np.geomspace(*edge_sweep[:2], edge_sweep[2])
    edges = plant_batch(base, stiffness=edge_k)
    n_held, n_edge = scenario_size(Scenario(plants, None)), edge_k.size
    parts, slices, start = [], [], 0
    for path in paths.values():
        parts += [scenario_grid(plants, [path]), scenario_grid(edges, [path])]
        slices.append((slice(start, start + n_held), slice(start + n_held, start + n_held + n_edge)))
        start += n_held + n_edge
    return HeldOutSet(concat_scenarios(parts), list(paths), [p in tuned for p in paths], slices, edge_k)


def _subset(per: dict[str, list], part: slice) -> dict[str, list]:
    out = {}
    for name, values in per.items():
        values = values[part]
        if name in ("corner_overshoots", "residual_oscillation") and values:
            # Padding (shorter paths in the same batch) shows as trailing NaN columns: drop them.
            arr = np.asarray(values, float)
            keep = ~np.all(np.isnan(arr), axis=0) if arr.ndim == 2 else slice(None)
            values = arr[:, keep].tolist() if arr.ndim == 2 else values
        out[name] = values
    return out


def held_out_metrics(gains: Gains, held: HeldOutSet, config: SimConfig) -> dict[str, list]:
    """Exact metrics of ``gains`` on every held-out member (one sweep)."""
    return metrics_to_dict(sweep(held.members, gains, config, chunk_size=256).metrics)


def compare_held_out(paper: dict[str, list], tuned: dict[str, list], held: HeldOutSet,
                     requirements: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """Per path: both gain sets' metrics and summaries, the ratios, requirement checks and stable edges."""
    requirements = requirements or {}
    stiffness = _shown_stiffness(held.members.plant)
    paths = []
    for name, tuned_on, (part, edge) in zip(held.paths, held.tuned, held.slices, strict=True):
        entry: dict[str, Any] = {"path": name, "tuned_on": tuned_on, "stiffness": stiffness[part]}
        for label, per in (("paper", paper), ("tuned", tuned)):
            sub = _subset(per, part)
            entry[label] = {"metrics": sub, "summary": summarize(sub),
                            "edge": stable_edge(held.edge_k, per["diverged"][edge])}
        entry["ratios"] = summary_ratios(entry["paper"]["summary"], entry["tuned"]["summary"])
        entry["checks"] = check_requirements(entry["paper"]["summary"], entry["tuned"]["summary"], requirements)
        paths.append(entry)
    met = [all(p["checks"].values()) for p in paths if p["checks"]]
    return {"paths": paths, "requirements": requirements, "requirements_met": all(met) if met else None}


def evaluate_held_out(paper_gains: Gains, tuned_gains: Gains, held: HeldOutSet, config: SimConfig,
                      requirements: dict[str, dict[str, Any]] | None = None,
                      reference_config: SimConfig | None = None) -> dict[str, Any]:
    """Paper vs tuned gains on every path of ``held``: metrics, ratios, requirement checks, stable edges.

    With ``reference_config`` (a realistic loop's tune) the paper's gains run the same members on the
    ideal loop of that config instead: the ratios then say what tuning gives back on the real loop
    against what the paper promised on a perfect one.
    """
    if reference_config is None:
        return compare_held_out(held_out_metrics(paper_gains, held, config),
                                held_out_metrics(tuned_gains, held, config), held, requirements)
    ideal = dataclasses.replace(held, members=held.members._replace(loop=None, key=None))
    return compare_held_out(held_out_metrics(paper_gains, ideal, reference_config),
                            held_out_metrics(tuned_gains, held, config), held, requirements)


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


def _edge_text(edge: dict[str, Any]) -> str:
    if edge["stable_from"] is None:
        return "diverges at the top of the sweep"
    lo, hi, _ = edge["swept"]
    if edge["diverged_below"] is None:
        text = f"stable over the whole sweep ({lo:g}–{hi:g})"
    else:
        text = f"stable from {edge['stable_from']:.3g} (diverges at {edge['diverged_below']:.3g})"
    if edge["unstable_within"]:
        text += f"; also diverges at {', '.join(f'{k:.3g}' for k in edge['unstable_within'])}"
    return text


def requirement_text(requirements: dict[str, dict[str, Any]]) -> str:
    """``overshoot ≤ 0.1× the paper gains', torque ≤ 30 N·m`` (empty without requirements)."""
    parts = []
    for name, req in requirements.items():
        _, label, unit, _ = REQUIREMENTS[name]
        parts.append(f"{label} ≤ {req['ratio']:g}× the paper gains'" if "ratio" in req else
                     f"{label} ≤ {req['limit']:g} {unit}")
    return ", ".join(parts)


def write_evaluation_markdown(path, evaluation: dict[str, Any], paper_gains: Gains, tuned_gains: Gains) -> None:
    """``evaluation.md``: one held-out table per path (paper vs tuned), stable edges, the two gain sets."""
    controller = evaluation["controller"]
    held = evaluation["held_out"]
    first = held["paths"][0]
    members = len(first["stiffness"])
    if evaluation.get("uncertain"):
        box = ", ".join(f"{k} ∈ [{lo:g}, {hi:g}]" for k, (lo, hi) in evaluation["uncertain"].items())
        plants = (f"{members} held-out plants: a fresh seeded uniform sample of {box} plus the box corners "
                  f"(seed {evaluation.get('seed')})")
    else:
        ks = first["stiffness"]
        plants = (f"{members} held-out stiffness values in [{min(ks):.4g}, {max(ks):.4g}] N·m/rad, none of them a "
                  "train value")
    tuned_paths = [p["path"] for p in held["paths"] if p["tuned_on"]]
    other = [p["path"] for p in held["paths"] if not p["tuned_on"]]
    lines = [f"# Held-out evaluation: {controller}, paper gains vs tuned", "",
             f"Tuned on {', '.join(tuned_paths)}; held-out paths: {', '.join(other) if other else 'none'}. "
             f"On every path: {plants}. Exact SPEC §7 metrics over the full horizon, the worst over the "
             "plants (any divergence makes it ∞).", ""]
    start = evaluation.get("start_gains", "paper")
    if start != "paper":
        lines += [f"**The start:** the gains of `{start}` (`--init-gains`). The columns named paper below hold "
                  "those gains, not the paper's: every ratio is tuned / start.", ""]
    if evaluation.get("loop"):
        lines += [f"**The loop:** {evaluation['loop']['description']}. The paper column is the "
                  f"{evaluation['loop']['reference']}: what tuning gives back on this loop against what the paper "
                  "promised on a perfect one.", ""]
    if evaluation.get("ideal_first"):
        lines += [f"**A curriculum:** {evaluation['ideal_first']} steps on the ideal loop first, from the paper's "
                  "gains; their result started the tune on this loop (`--ideal-first`; the first stage's files are "
                  "in `ideal_stage/`).", ""]
    lines += _tasks_section(evaluation)
    reqs = held.get("requirements") or {}
    if reqs:
        verdict = "met on every path" if held["requirements_met"] else "**not met** on every path"
        lines += [f"Your requirements: {requirement_text(reqs)}, no divergence: {verdict}.", ""]
    lines += _worst_case_table(held, reqs)
    lo, hi, count = first["paper"]["edge"]["swept"]
    lines += ["", "## Stable stiffness edge", "",
              f"A log sweep of both joints' stiffness over [{lo:g}, {hi:g}] N·m/rad ({count} values) on each "
              "path, the rest of the arm as tuned:", "",
              "| path | paper gains | tuned gains |", "|---|---|---|"]
    for entry in held["paths"]:
        lines.append(f"| {entry['path']} | {_edge_text(entry['paper']['edge'])} | "
                     f"{_edge_text(entry['tuned']['edge'])} |")
    lines += ["", f"Tuning took {evaluation['tune_seconds']:.0f} s ({evaluation['iterations_done']} "
              f"{'generations' if evaluation.get('method') == 'cmaes' else 'iterations'}, "
              f"method {evaluation.get('method', 'population')}).", "",
              "## Gains", "", "| gain | paper | tuned | tuned / paper |", "|---|---|---|---|"]
    lines += _gain_rows(paper_gains, tuned_gains, controller)
    Path(path).write_text("\n".join(lines) + "\n")


def _tasks_section(evaluation: dict[str, Any]) -> list[str]:
    """Where the gains come from (train, validation) and where the test set's worst case sits."""
    tasks = evaluation.get("tasks") or {}
    held = evaluation["held_out"]["paths"]
    lines = ["## Trained, selected and tested on", ""]
    box = bool(evaluation.get("uncertain"))
    train = "the tuned paths at the box's train plants" if box else "the tuned paths at the train stiffness values"
    n = tasks.get("random_paths") or 0
    pool = tasks.get("task_pool") or 0
    if n:
        drawn = f" a step, drawn afresh from a pool of {pool}" if pool else ""
        train += (f", and {n} random task{'s' if n > 1 else ''}{drawn}: random polylines of the square's family, "
                  f"each at a plant drawn from the {'box' if box else 'range'} (`run.json` lists them)")
    lines.append(f"* **Train:** {train}.")
    checks = tasks.get("validation") or []
    if tasks.get("validation_tasks") and checks:
        start = checks[0]["validation_loss"]
        chosen = next((c for c in checks if c["iteration"] == tasks.get("selected_iteration")), None)
        how = (f"the gains after step {chosen['iteration']} (validation loss {chosen['validation_loss']:.4g}, the "
               f"start's {start:.4g})" if chosen else "none better than the start: the start is returned")
        stop = "; the run stopped early (no improvement)" if tasks.get("stopped_early") else ""
        v = tasks["validation_tasks"]
        lines.append(f"* **Validation:** {v} random task{'s' if v > 1 else ''} drawn from streams of their own, "
                     f"checked every {tasks['validate_every']} steps; returned: {how}{stop}.")
    else:
        returned = ("the last step's best point is returned (the steps' losses score different draws)" if pool
                    else "the point of the lowest train loss is returned")
        lines.append(f"* **Validation:** none (`--validation N`): {returned}.")
    lines.append("* **Test:** every path below at every held-out plant, none of them a train or validation task.")
    worst = _test_worst(held)
    if worst:
        lines.append(f"* **The test set's worst case (tuned / paper):** {worst}.")
    return lines + [""]


def _test_worst(paths: list[dict[str, Any]]) -> str:
    """The path and plant of the highest tuned/paper ratio of worst overshoot and of RMS model error."""
    parts = []
    for key, metric, name in (("worst_overshoot", "corner_overshoots", "worst corner overshoot"),
                              ("model_error_rms", "model_error_rms", "RMS model-following error")):
        ratios = [(entry["ratios"].get(key, float("nan")), entry) for entry in paths]
        ratios = [(r, e) for r, e in ratios if np.isfinite(r) or r == np.inf]
        if not ratios:
            continue
        ratio, entry = max(ratios, key=lambda item: item[0])
        values = np.asarray(entry["tuned"]["metrics"][metric], float)
        values = np.nanmax(values.reshape(len(entry["stiffness"]), -1), axis=1) if values.size else values
        k = np.asarray(entry["stiffness"], float)[int(np.nanargmax(np.nan_to_num(values, nan=-np.inf, posinf=1e300)))]
        k = np.ravel(k)
        k_text = f"k = {k[0]:.0f}" if np.allclose(k, k[0]) else f"k1 = {k[0]:.0f}, k2 = {k[1]:.0f}"
        parts.append(f"{name} {ratio:.3g}× on {entry['path']} (its worst plant {k_text} N·m/rad)")
    return "; ".join(parts)


def _worst_case_table(held: dict[str, Any], reqs: dict[str, Any]) -> list[str]:
    """The worst case of each metric on each path, paper vs tuned (with the requirements' verdicts)."""
    lines: list[str] = []
    lines += ["## Worst case on each path", "", "| path | metric | paper | tuned | tuned / paper |"
              + (" requirement |" if reqs else ""), "|---|---|---|---|---|" + ("---|" if reqs else "")]
    for entry in held["paths"]:
        paper, tuned = entry["paper"]["summary"], entry["tuned"]["summary"]
        label = entry["path"] + (" (tuned)" if entry["tuned_on"] else " (held out)")
        for key, name, factor, unit in _MD_ROWS:
            if np.isnan(paper[key]) and np.isnan(tuned[key]):
                continue
            mark = ""
            if reqs:
                req = next((n for n, (k, *_rest) in REQUIREMENTS.items() if k == key and n in reqs), None)
                mark = "" if req is None or req not in entry["checks"] else (
                    " met |" if entry["checks"][req] else " **missed** |")
                mark = mark or " |"
            lines.append(f"| {label} | {name} [{unit}] | {_cell(paper[key], factor)} | {_cell(tuned[key], factor)} "
                         f"| {_cell(entry['ratios'].get(key, float('nan')), 1.0)} |{mark}")
            label = ""
        lines.append(f"| | diverged plants | {paper['diverged_count']} | {tuned['diverged_count']} | |"
                     + (" |" if reqs else ""))
    return lines


def _gain_rows(paper_gains: Gains, tuned_gains: Gains, controller: str) -> list[str]:
    """One table row per gain entry: paper, tuned and their ratio."""
    from fjsac_jax.gains import gains_to_dict

    lines: list[str] = []
    start, end = gains_to_dict(paper_gains, controller), gains_to_dict(tuned_gains, controller)
    for name, values in start.items():
        if name == "controller" or not isinstance(values, list):
            continue
        for i, (a, b) in enumerate(zip(values, end[name], strict=True)):
            ratio = f"{b / a:.3g}" if a else "—"
            lines.append(f"| {name}[{i}] | {a:.4g} | {b:.4g} | {ratio} |")
    return lines
