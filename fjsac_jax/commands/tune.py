"""``fjsac-tune``: tune the adaptation gains, robustly over the arm's uncertainty and over paths.

Tune DSAC/DMSAC adaptation gains for the stiffness range of your arm, robustly over it and over the
paths you give, and check paper vs tuned gains on held-out stiffness values and on paths the tuning
never saw (with each gain set's stable stiffness edge).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tuning.members import GUARD_FACTORS, TASK_GUARD_FACTORS
from tuning.optimizer import METHODS
from tuning.options import (
    DEFAULT_EVAL_POINTS,
    DEFAULT_K_RANGE,
    DEFAULT_METHOD,
    DEFAULT_RANDOM_PATHS,
    OPTION_NAMES,
    UNCERTAIN_OVERSHOOT_WEIGHT,
    option_default,
    tune_spec,
)
from tuning.run import check_resumable, read_spec, tune, write_report
from tuning.spec import DEFAULT_ITERATIONS, MemberSpec, ParamSpec

from ..compilation import use_compilation_cache
from ..devices import use_cpu_cores
from .common import command_parser, help_text
from .flags import add_loop_options, add_path_option, add_plant_option

#: When this module was imported (the command's start): the first step's latency is measured from it.
PROCESS_START = time.perf_counter()


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-tune``."""
    p = command_parser("fjsac-tune", help_text(__doc__), out="results/tune")
    _add_member_options(p)
    _add_task_options(p)
    _add_loss_options(p)
    _add_method_options(p)
    _add_run_options(p)
    p.set_defaults(**{name: option_default(name) for name in OPTION_NAMES})  # declared once, on the options
    return p


def spec_from_args(args: argparse.Namespace):
    """The :class:`~tuning.TuneSpec` of the parsed flags (``ValueError`` naming a bad one)."""
    return tune_spec(**{name: getattr(args, name) for name in OPTION_NAMES})


def _d(name: str):
    """An option's default, for its help text."""
    return option_default(name)


def _add_member_options(p: argparse.ArgumentParser) -> None:
    """What the gains must hold on: stiffness values or an uncertainty box, paths, the arm, the loop."""
    p.add_argument("--controller", choices=("DSAC", "DMSAC"))
    p.add_argument("--k-range", metavar="LO:HI",
                   help=f"joint stiffness range of your arm [N·m/rad] (default {DEFAULT_K_RANGE[0]:g}:"
                   f"{DEFAULT_K_RANGE[1]:g}); the train values span it, ends included, the held-out values lie "
                   "between them")
    p.add_argument("--train-points", type=int,
                   help=f"train stiffness values over --k-range (default {_d('train_points')}, log-spaced)")
    p.add_argument("--train-k",
                   help="explicit train stiffness values instead, 'k1,k2,...' or 'A:B:N'")
    p.add_argument("--eval-k",
                   help=f"explicit held-out stiffness values (default: {DEFAULT_EVAL_POINTS} log-bin centres of "
                   "--k-range)")
    add_path_option(p, multiple=True, default=MemberSpec().paths)
    add_plant_option(p)
    p.add_argument("--eval-path", action="append", metavar="PATH",
                   help="held-out path to check the gains on (repeatable; default: each tuned path reversed, the "
                   "square and the circle both ways, random:900001 and random:900002); 'none' checks the tuned "
                   "paths only")
    p.add_argument("--guard-k",
                   help=f"constraint-only guard stiffness values (peak torque, divergence): 'auto' = "
                   f"{GUARD_FACTORS[0]:g}*min and {GUARD_FACTORS[1]:g}*max of the train values (a stability "
                   f"margin around the range; {TASK_GUARD_FACTORS[0]:g}*min with random tasks, on their paths too), "
                   "'none', or a list")
    p.add_argument("--uncertain", nargs="+", metavar="NAME=LO:HI",
                   help="tune robustly over several parameters at once instead of stiffness alone, e.g. "
                   "k1=150:900 k2=150:900 payload=0:2 motor_inertia=0.8:1.2 (names: k, k1, k2, payload [kg], "
                   "motor_inertia, motor_inertia1, motor_inertia2 [factor on the default]); train members by a "
                   "seeded Latin hypercube that touches every face of the box, guard members at its corners; the "
                   f"overshoot weight defaults to {UNCERTAIN_OVERSHOOT_WEIGHT:g} (--loss overshoot=W sets it)")
    p.add_argument("--uncertain-from", metavar="identification.json",
                   help="tune over what a fjsac-identify fit left uncertain: each estimate ± --sigmas standard "
                   "errors (clipped to physical values) is a range of --uncertain; use with --plant plant.json")
    p.add_argument("--sigmas", type=float, help="half-width of --uncertain-from's ranges in standard "
                   f"errors (default {_d('sigmas'):g})")
    p.add_argument("--train-samples", type=int,
                   help=f"train plants of --uncertain (Latin hypercube, default {_d('train_samples')})")
    p.add_argument("--eval-samples", type=int,
                   help=f"held-out plants of --uncertain (fresh uniform sample, default {_d('eval_samples')}; plus "
                   "the box corners)")
    p.add_argument("--noise-samples", type=int, metavar="N",
                   help="noise keys per train member on a noisy loop (common random numbers: fixed keys, so the "
                   "loss is a deterministic function of the gains; default 2 with noise or a disturbance, else 1); "
                   "the held-out check draws fresh keys")
    add_loop_options(p, seed=False)
    p.add_argument("--ideal-first", metavar="N|auto", help=IDEAL_FIRST_HELP)


def _add_task_options(p: argparse.ArgumentParser) -> None:
    """Random tasks besides the grid: train tasks, constraint-only guards, validation tasks."""
    p.add_argument("--random-paths", type=int, metavar="N",
                   help="train also on N random tasks: random polylines of the square's family (random:SEED, "
                   "3-5 corners of 20-160 degrees either way over 60 s, at the square's speed) each at a stiffness "
                   "drawn from --k-range, with a guard copy at the softer guard stiffness (with --uncertain: a point "
                   f"of the box, no guard copy); default {DEFAULT_RANDOM_PATHS['DSAC']} for DSAC on the ideal loop (a "
                   "stiffness range or a box) and in a realistic loop's curriculum (its stage on the loop), else 0")
    p.add_argument("--random-guards", type=int, metavar="N",
                   help="N random paths (drawn as --random-paths draws them) at the softest guard stiffness that "
                   "enter only the constraints (divergence, peak torque): a margin on other corners without "
                   "training on them (default 0)")
    pool = ("draw the --random-paths tasks afresh every step from a pool of P tasks (P > N; a stochastic loss, "
            "each step on another draw; with --validation the validation tasks choose the returned step, else the "
            "last step's best point is returned); default 0: the N tasks are fixed for the whole run")
    p.add_argument("--task-pool", type=int, metavar="P", help=pool)
    p.add_argument("--validation", type=int, metavar="N",
                   help="select the returned gains on N validation tasks drawn the same way from streams of their "
                   "own (never a train or held-out task), checked every --validate-every steps; default 0: the "
                   "best train loss is returned")
    p.add_argument("--validate-every", type=int, metavar="STEPS",
                   help=f"steps between validation checks (default {_d('validate_every')})")
    p.add_argument("--patience", type=int, metavar="CHECKS",
                   help="stop after this many validation checks without improvement (default 0: never)")


#: ``--ideal-first`` (docs/loop.md has the curriculum measured beside the one-stage tune).
IDEAL_FIRST_HELP = ("on a realistic loop, tune N steps on the ideal loop first (the tuned paths alone, with the K_v "
                    "floor) and start the tune on the stated loop from those gains (a curriculum); auto: unless "
                    "--init-gains, half the method's steps on each (population: 30 + 30); default: auto for DSAC "
                    "over a stiffness range, with random tasks (--random-paths) on the stated loop, else 0 (none)")


def _add_loss_options(p: argparse.ArgumentParser) -> None:
    """The loss: requirements, weights and the aggregation over the members."""
    p.add_argument("--require", action="append", metavar="NAME=LIMIT",
                   help="your requirements, checked on every path: NAME=0.1x (a ratio to the paper gains) or "
                   "NAME=VALUE (mm; N·m for torque; mrad for deflection); names: overshoot model_error "
                   "path_error oscillation torque deflection, e.g. --require overshoot=0.1x,torque=30")
    p.add_argument("--loss", action="append", metavar="NAME=W",
                   help="loss weights, e.g. --loss overshoot=1,peak_torque=50 (repeatable); names: "
                   "overshoot tracking path oscillation effort peak_torque divergence torque_limit")
    p.add_argument("--aggregate", choices=("mean", "softmax", "cvar"),
                   help=f"robust aggregation over the train members (default {_d('aggregate')})")
    p.add_argument("--cvar-alpha", type=float,
                   help=f"CVaR level (default {_d('cvar_alpha'):g}: the mean of the worst "
                   f"{100 * (1 - _d('cvar_alpha')):.0f} %% of the train members)")
    p.add_argument("--softmax-temperature", type=float, help="sharpness of --aggregate softmax (default %(default)s)")


def _add_method_options(p: argparse.ArgumentParser) -> None:
    """The optimiser, its budget and the gains it may move (parametrisation and bounds)."""
    p.add_argument("--method", choices=METHODS,
                   help="'population': Adam chains on gradients through the simulator, vmapped in one update; "
                   "'adam': one chain with backtracking; 'cmaes': pycma's CMA-ES, each generation one vmapped "
                   "batch (needs the compare extra); default: "
                   f"{', '.join(f'{c}: {m}' for c, m in DEFAULT_METHOD.items())}")
    p.add_argument("--chains", type=int, help=f"chains of the population method (default {_d('chains')})")
    p.add_argument("--seed", type=int, 
                   help="seed of the population's jitter, CMA-ES, the samples, the random tasks and the loop's "
                   "draws (default %(default)s)")
    p.add_argument("--iterations", type=int,
                   help="optimiser steps (default: " + ", ".join(f"{m} {n}" for m, n in DEFAULT_ITERATIONS.items())
                   + " generations)")
    p.add_argument("--time-budget", type=float, metavar="SECONDS",
                   help="stop tuning after this many seconds (compilation included)")
    p.add_argument("--lr", type=float,
                   help="peak learning rate in log-gain units (population 0.6, adam 0.2); CMA-ES: initial σ (0.3)")
    p.add_argument("--init-gains", help="start from this gains JSON (default: the paper's)")
    p.add_argument("--tune", nargs="*",
                   help="gain fields/entries to tune (default all), e.g. gamma_pe sigma_e k_v")
    p.add_argument("--freeze", nargs="*", help="gain fields/entries to keep fixed")
    p.add_argument("--tie", nargs="*", choices=("axes", "joints"),
                   help="tie the x and y entries of every gain ('axes', as the paper's gains are) and/or the two "
                   f"joints' K_v ('joints'); default: {' '.join(ParamSpec().tie) or 'none'}; --tie with no value "
                   "ties nothing")
    p.add_argument("--span", type=float, help="bounds [start/span, start*span] per gain (default %(default)s)")
    p.add_argument("--kv-floor", metavar="auto|none|K",
                   help="lowest joint damping K_v the tuner may reach [N·m·s/rad]: 'auto' keeps the motor-damping "
                   "rate K_v/J_m >= 150 1/s for DSAC, 80 1/s for DMSAC (K_v >= 15 and 8 on the SPEC arm), 'none' "
                   "leaves only --span, or a value; default: none with random tasks on the ideal loop (--random-paths: "
                   "they keep the gains stable on other paths), else auto")


def _add_run_options(p: argparse.ArgumentParser) -> None:
    """The horizon, checkpoints, outputs and devices."""
    p.add_argument("--save-every", type=int, help=f"loss sampling: every n-th step (default {_d('save_every')})")
    p.add_argument("--duration", type=float, help="horizon in s (default %(default)s)")
    p.add_argument("--beta", type=float, help="reference-model velocity feed-in (default %(default)s)")
    p.add_argument("--checkpoint-every", type=int, help="steps between checkpoints (default %(default)s)")
    p.add_argument("--pareto", type=int, metavar="N",
                   help="run N tunings over the torque-penalty weight and plot the front")
    p.add_argument("--resume", action="store_true", help="continue the run saved in --out")
    p.add_argument("--cpu-devices", type=int, default=0, metavar="N",
                   help="CPU devices the tuning members and the final sweep are split over "
                   "(default 0: one per core; 1 turns it off)")
    p.add_argument("--quick", action="store_true",
                   help="tiny run for tests: 20 s horizon, 2 train / 3 held-out k, 4 iterations, short edge sweeps")




#: Rows of the printed summary: summary key, label, scale, unit.
_PRINTED = (("worst_overshoot", "worst corner overshoot", 1e3, "mm"),
            ("model_error_rms", "RMS model-following error", 1e3, "mm"),
            ("torque_peak", "peak joint torque", 1.0, "N·m"),
            ("residual_oscillation", "residual oscillation", 1e3, "mm"))


def _print_summary(evaluation: dict[str, Any]) -> None:
    from tuning.evaluate import requirement_text

    held = evaluation["held_out"]
    n = len(evaluation["stiffness"])
    print(f"\nPaper vs tuned {evaluation['controller']} gains, worst over {n} held-out plants on each path:")
    if evaluation.get("loop"):
        print(f"loop: {evaluation['loop']['description']}\n{evaluation['loop']['reference']}; the start's K_v "
              f"kept under the sampling limit {evaluation['loop']['k_v_sampling_limit']:.3g} N·m·s/rad")
    width = max(24, *(len(p["path"]) + 12 for p in held["paths"]))
    print(f"{'path':{width}s} {'metric':28s} {'paper':>10s} {'tuned':>10s} {'ratio':>7s}")
    for entry in held["paths"]:
        label = entry["path"] + (" (tuned)" if entry["tuned_on"] else " (held out)")
        for key, name, scale, unit in _PRINTED:
            p, t = entry["paper"]["summary"][key], entry["tuned"]["summary"][key]
            if np.isnan(p) and np.isnan(t):
                continue
            shown = [("diverged" if np.isinf(v) else f"{v * scale:.2f}") for v in (p, t)]
            ratio = entry["ratios"][key]
            print(f"{label:{width}s} {name + ' [' + unit + ']':28s} {shown[0]:>10s} {shown[1]:>10s} "
                  f"{'' if np.isnan(ratio) else f'{ratio:.3f}':>7s}")
            label = ""
        edge_text = [_edge_cell(entry[g]["edge"]) for g in ("paper", "tuned")]
        print(f"{'':{width}s} {'stable from k [N·m/rad]':28s} {edge_text[0]:>10s} {edge_text[1]:>10s}")
    if held["requirements"]:
        verdict = "met on every path" if held["requirements_met"] else "NOT met on every path (see evaluation.md)"
        print(f"your requirements ({requirement_text(held['requirements'])}, no divergence): {verdict}")
    print(f"(tuning {evaluation['tune_seconds']:.0f} s)")


def _edge_cell(edge: dict[str, Any]) -> str:
    """The stable edge in a table cell: ``<= 10`` when the whole sweep is stable."""
    if edge["stable_from"] is None:
        return "diverges"
    if edge["diverged_below"] is None:
        return f"<= {edge['stable_from']:.3g}"
    return f"{edge['stable_from']:.3g}" + ("*" if edge["unstable_within"] else "")


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    use_compilation_cache()
    out = Path(args.out)
    try:
        use_cpu_cores(args.cpu_devices or None)
        spec = spec_from_args(args)
        if args.resume:
            saved = out / "run.json"
            if not saved.exists():
                raise ValueError(f"--resume: {saved} not found")
            spec = read_spec(saved)
            check_resumable(out, spec)
            if args.iterations is not None:
                spec = spec.replace(iterations=args.iterations)
        outcome = tune(spec, out, args.resume, started=PROCESS_START)
        write_report(outcome)
        evaluation = outcome.evaluation
    except ValueError as exc:
        print(f"fjsac-tune: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fjsac-tune: interrupted; gains.json, history.json and the checkpoint in {out} are saved "
              "(continue with --resume)", file=sys.stderr)
        return 130
    _print_summary(evaluation)
    print(f"wrote {out}/gains.json, history.json, evaluation.json, evaluation.md, tuning.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
