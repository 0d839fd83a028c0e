"""``fjsac-reproduce``: the paper's Figs. 1–4, the overshoot table and a plain report.

Run the paper's four cases (DSAC / DMSAC, k = 500 and 200 N·m/rad) with the paper's gains, for beta
= 0 and beta = 1, and write figures, overshoots.json and report.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from fjsac_jax.commands.common import command_parser, help_text, jsonable, log, run_cli, versions
from fjsac_jax.commands.flags import (
    add_loop_options,
    add_path_option,
    add_plant_option,
    loop_from_args,
    plant_from_option,
)
from fjsac_jax.loop import LoopSpec

from .common import PAPER_CASES, PAPER_OVERSHOOTS


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-reproduce``."""
    p = command_parser("fjsac-reproduce", help_text(__doc__), out="results/reproduce")
    p.add_argument("--beta", type=float, default=0.0, help="main reference-model beta (default 0)")
    p.add_argument("--dt", type=float, default=1e-3, help="integration step in s")
    p.add_argument("--duration", type=float, default=60.0, help="horizon in s (reduced settings for tests)")
    p.add_argument("--no-beta-one", action="store_true", help="skip the beta = 1 comparison")
    add_path_option(p)
    add_plant_option(p)
    add_loop_options(p)
    return p


def run_cases(
    beta: float, dt: float, duration: float, record_gains: bool = True, plant=None, trajectory=None,
    loop: LoopSpec = LoopSpec(), key=None,
) -> dict[str, Any]:
    """Simulate the four cases; returns ``{stem: (rollout, metrics dict)}``.

    ``plant`` (default: the SPEC §1 defaults) has its stiffness replaced per case;
    ``trajectory`` is the desired path (default: the paper's square); ``loop`` (a
    :class:`fjsac_jax.LoopSpec`) and ``key`` put the cases on a realistic loop.
    """
    import fjsac_jax as fj

    base = plant if plant is not None else fj.default_plant()
    out = {}
    for _fig, controller, k, stem in PAPER_CASES:
        cfg = loop.config(fj.SimConfig(dt=dt, duration=duration, beta=beta, controller=controller,
                                       record_gains=record_gains))
        case_plant = base._replace(stiffness=np.array([k, k]))
        r = fj.simulate(case_plant, fj.paper_gains(controller), cfg, trajectory=trajectory, loop=loop.settings,
                        key=key)
        out[stem] = (r, fj.metrics_to_dict(fj.compute_metrics(r)))
    return out


def _table(cases: dict[str, Any]) -> dict[str, Any]:
    table: dict[str, Any] = {"DSAC": {}, "DMSAC": {}}
    for _fig, controller, k, stem in PAPER_CASES:
        table[controller][f"{k:.0f}"] = cases[stem][1]["corner_overshoots"]
    return table


def claims(cases: dict[str, Any]) -> list[tuple[str, bool, str]]:
    """Check the paper's qualitative claims (SPEC §8) on the four cases."""
    m = {stem: cases[stem][1] for stem in cases}
    claims = []
    for k, d_stem, m_stem in (("500", "fig1_dsac_nominal", "fig2_dmsac_nominal"),
                              ("200", "fig3_dsac_uncertain", "fig4_dmsac_uncertain")):
        d, dm = np.asarray(m[d_stem]["corner_overshoots"]), np.asarray(m[m_stem]["corner_overshoots"])
        if d.size == 0:
            continue  # a path without corners: the overshoot claims do not apply
        per_corner = ", ".join(f"{a:.3f} vs {b:.3f}" for a, b in zip(d, dm, strict=True))
        claims.append((f"DSAC overshoots less than DMSAC at k = {k} (every corner)", bool(np.all(d < dm)),
                       f"DSAC vs DMSAC per corner: {per_corner}"))
        claims.append((f"DSAC overshoots less than DMSAC at k = {k} (worst corner)", bool(d.max() < dm.max()),
                       f"{d.max():.4f} vs {dm.max():.4f} m"))
    osc_d = np.nanmean(m["fig3_dsac_uncertain"]["residual_oscillation"])
    osc_m = np.nanmean(m["fig4_dmsac_uncertain"]["residual_oscillation"])
    claims.append(("At k = 200 DSAC has larger residual oscillations than DMSAC", bool(osc_d > osc_m),
                   f"mean residual cross-track RMS {osc_d * 1e3:.2f} vs {osc_m * 1e3:.2f} mm"))
    stable = not any(m[s]["diverged"] for s in ("fig3_dsac_uncertain", "fig4_dmsac_uncertain"))
    claims.append(("Gains tuned at k = 500 keep both controllers stable at k = 200", stable,
                   "no divergence at k = 200" if stable else "a k = 200 case diverged"))
    return claims


def _figure(path: Path, rollout, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fjsac_jax.trajectory import corner_indices

    wp = np.asarray(rollout.trajectory.waypoints)
    corners = wp[np.asarray(corner_indices(rollout.trajectory))[:3]]
    xy = np.asarray(rollout.y[:, :2])
    fig = plt.figure(figsize=(10, 7))
    ax = fig.add_axes([0.07, 0.08, 0.55, 0.85])
    ax.plot(wp[:, 0], wp[:, 1], "k--", lw=1, label="desired $x_{r_d}$")
    ax.plot(xy[:, 0], xy[:, 1], "C0-", lw=1.3, label="actual $x_r$")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="center")
    for i, corner in enumerate(corners):
        inset = fig.add_axes([0.69, 0.71 - 0.31 * i, 0.26, 0.22])
        near = np.max(np.abs(xy - corner), axis=1) < 0.25
        inset.plot(wp[:, 0], wp[:, 1], "k--", lw=1)
        inset.plot(xy[near, 0], xy[near, 1], "C0.", ms=1)
        inset.set_xlim(corner[0] - 0.2, corner[0] + 0.2)
        inset.set_ylim(corner[1] - 0.2, corner[1] + 0.2)
        inset.set_aspect("equal")
        inset.set_title(f"corner {i + 1} ({corner[0]:+.1f}, {corner[1]:+.1f}) m", fontsize=8)
        inset.tick_params(labelsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _timeseries(path: Path, cases: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 4, figsize=(16, 11), sharex=True)
    for col, (_fig, controller, k, stem) in enumerate(PAPER_CASES):
        r = cases[stem][0]
        t = np.asarray(r.t)
        e = np.asarray(r.y_m[:, :2] - r.y[:, :2])
        axes[0, col].plot(t, np.linalg.norm(e, axis=1) * 1e3)
        axes[0, col].set_title(f"{controller}, k = {k:.0f}")
        axes[1, col].plot(t, np.asarray(r.q - r.q_m) * 1e3, label=["joint 1", "joint 2"])
        axes[2, col].plot(t, np.asarray(r.tau), label=["joint 1", "joint 2"])
        axes[1, col].legend(fontsize=7)
        if r.adaptive_gains is not None:
            kg = np.asarray(r.adaptive_gains)
            labels = ["K_e", "K_x", "K_u"]
            for row in range(kg.shape[1]):
                axes[3, col].plot(t, kg[:, row, 0], label=f"{labels[row]}[x]")
                axes[3, col].plot(t, kg[:, row, 2], "--", label=f"{labels[row]}[ẋ]")
            axes[3, col].legend(fontsize=6)
        axes[3, col].set_xlabel("t [s]")
    for row, label in enumerate(["‖p_m − x_r‖ [mm]", "q − q_m [mrad]", "τ [N·m]", "adaptive gain"]):
        axes[row, 0].set_ylabel(label)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _report(path: Path, main: dict[str, Any], beta: float, beta_one: dict[str, Any] | None,
            path_name: str = "square", loop: LoopSpec = LoopSpec()) -> None:
    square, paper_loop = path_name == "square", loop.ideal
    comparable = square and paper_loop  # the paper's numbers are for the ideal loop and the square
    lines = ["# Reproduction of Ulrich & Sasiadek (2015), Figs. 1–4", "",
             f"Plant: SPEC §1 defaults; paper gains; reference model β = {beta:g}; dt = 1 ms, RK4 + Tustin.",
             f"Loop: {loop.describe(1e-3)}" + ("" if paper_loop else
                                               " (the paper's loop is ideal: its numbers do not apply)."),
             f"Path: {path_name}" + ("" if square else " (the paper flew the square: its numbers do not apply)."),
             "Overshoots are the exact SPEC §7 metric of each rollout (nothing fitted afterwards).", "",
             "| case | ours (m) | paper (m) | ours − paper (m) |", "|---|---|---|---|"]
    for _fig, controller, k, stem in PAPER_CASES:
        ours = main[stem][1]["corner_overshoots"]
        paper = PAPER_OVERSHOOTS[controller][f"{k:.0f}"] if comparable else None
        fmt = lambda v: ", ".join(f"{x:.3f}" for x in v)  # noqa: E731
        diff = fmt(np.subtract(ours, paper)) if paper else "—"
        shown = fmt(paper) if paper else ("not printed" if comparable else "—")
        lines.append(f"| {controller}, k = {k:.0f} | {fmt(ours) or 'no corners'} | {shown} | {diff} |")
    if beta_one is not None:
        lines += ["", "## Same cases with β = 1 (velocity feed-in)", "",
                  "| case | ours, β = 1 (m) | paper (m) |", "|---|---|---|"]
        for _fig, controller, k, stem in PAPER_CASES:
            paper = PAPER_OVERSHOOTS[controller][f"{k:.0f}"]
            lines.append(f"| {controller}, k = {k:.0f} | "
                         + ", ".join(f"{x:.3f}" for x in beta_one[stem][1]["corner_overshoots"])
                         + f" | {', '.join(f'{x:.3f}' for x in paper) if paper else 'not printed'} |")
    for label, cases in ((f"β = {beta:g}", main), ("β = 1", beta_one)):
        if cases is None:
            continue
        lines += ["", f"## The paper's qualitative claims ({label})", ""]
        for claim, holds, evidence in claims(cases):
            lines.append(f"- **{'holds' if holds else 'does NOT hold'}**: {claim} — {evidence}")
    lines += ["", f"## Other SPEC §7 metrics (β = {beta:g})", "",
              "| case | RMS model error (mm) | RMS path error (mm) | residual osc. per side (mm) | peak τ (N·m) "
              "| peak deflection (mrad) |",
              "|---|---|---|---|---|---|"]
    for _fig, controller, k, stem in PAPER_CASES:
        m = main[stem][1]
        measured = [x for x in m["residual_oscillation"] if not np.isnan(x)]
        osc = ", ".join(f"{x * 1e3:.2f}" for x in measured[:8]) + (" …" if len(measured) > 8 else "")
        osc = osc or "n/a (no segment ≥ 2 s)"
        lines.append(f"| {controller}, k = {k:.0f} | {m['model_error_rms'] * 1e3:.2f} "
                     f"| {m['path_error_rms'] * 1e3:.1f} "
                     f"| {osc} | {m['torque_peak']:.2f} | {m['deflection_peak'] * 1e3:.1f} |")
    lines += ["", "The paper's link masses and motor inertias are not published; the SPEC defaults are a "
              "documented guess (see `fjsac-calibrate` for a fit to the published overshoots).", ""]
    path.write_text("\n".join(lines))


def run(out: Path, beta: float, dt: float, duration: float, beta_one: bool, loop_args: argparse.Namespace,
        path: str = "square", plant_file: str | None = None) -> dict[str, Any]:
    """Run everything and write the outputs; returns the overshoots.json content.

    ``loop_args``: the parsed loop flags (``--control-rate``, ``--noise``, ...; none given: the ideal loop).
    ``plant_file`` (``--plant``) replaces the SPEC §1 arm; each case still sets the stiffness.
    """
    import fjsac_jax as fj
    from fjsac_jax.files import write_json_atomic

    plant = plant_from_option(plant_file)
    trajectory = fj.path_from_option(path, duration, plant)
    loop, key = loop_from_args(loop_args, dt)
    loop_text = loop.describe(dt)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    log(f"four paper cases, beta = {beta:g}, path = {path}, {loop_text}")
    kw = dict(plant=plant, trajectory=trajectory, loop=loop, key=key)
    main = run_cases(beta, dt, duration, **kw)
    second = None
    if beta_one and beta != 1.0:
        log("four paper cases, beta = 1")
        second = run_cases(1.0, dt, duration, record_gains=False, **kw)
    result: dict[str, Any] = {**_table(main), "paper": PAPER_OVERSHOOTS, "beta": beta,
                              "metrics": {stem: main[stem][1] for stem in main}}
    if second is not None:
        result["beta_1"] = {**_table(second), "metrics": {stem: second[stem][1] for stem in second}}
    result["claims"] = [{"claim": c, "holds": h, "evidence": e} for c, h, e in claims(main)]
    result["settings"] = {"dt": dt, "duration": duration, "path": path, "loop": loop_text,
                          "plant": plant_file or "SPEC §1 defaults", "plant_values": fj.plant_to_dict(plant)}
    result["versions"] = versions()
    log("figures")
    for fig_no, controller, k, stem in PAPER_CASES:
        _figure(out / f"{stem}.png", main[stem][0],
                f"Fig. {fig_no}: {controller}, k = {k:.0f} N·m/rad, β = {beta:g}")
    _timeseries(out / "timeseries.png", main)
    result["seconds"] = time.perf_counter() - t0
    write_json_atomic(out / "overshoots.json", jsonable(result))
    _report(out / "report.md", main, beta, second, path, loop)
    log(f"done in {result['seconds']:.1f} s -> {out}")
    return result


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    return run_cli(
        "fjsac-reproduce",
        build_parser(),
        lambda a: run(Path(a.out), a.beta, a.dt, a.duration, not a.no_beta_one, a, a.path, a.plant),
        argv,
        show="report.md",
    )


if __name__ == "__main__":
    raise SystemExit(main())
