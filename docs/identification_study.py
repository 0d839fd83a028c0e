"""The identification study behind docs/identification.md: estimates, coverage and methods over many logs.

Logs of 60 s of the square at 100 Hz (``--log-rate``) are simulated (the JAX simulator, one batch
of noise seeds per case) on arms that differ from SPEC §1, with log noise 1 mm /
1e-4 rad / 0.05 N·m; each is identified by multiple shooting on the link side
(the default) and, on a few, by the closed-loop replay. Arm H has a harmonic
drive's transmission (SPEC §1b): its link side is fitted with its stiffening and
damping terms, by shooting alone. ``--shuffle`` adds a fit of each log with the
logged position's noise shuffled in time: the same noise values, no longer the
ones the controller acted on; ``--noise-free`` one of each run logged without
noise. Writes ``identification_study.json`` and ``.md``
to ``--out``.

    python docs/identification_study.py --seeds 20 --out results/identification_study
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import fjsac_jax as fj  # noqa: E402
from fjsac_jax.commands.simulate import controller_positions  # noqa: E402
from fjsac_jax.identify import (  # noqa: E402
    LoggedRun,
    equation_error_start,
    fit,
    make_problem,
    start_values,
    to_internal,
)
from fjsac_jax.logs import RunLog  # noqa: E402
from fjsac_jax.loopcheck import replay_check, replay_explains, replay_rejected  # noqa: E402
from fjsac_jax.named import physical_value  # noqa: E402
from fjsac_jax.shooting import WINDOW_S, fit_shooting, make_shooting_problem, make_windows  # noqa: E402
from fjsac_jax.versions import versions  # noqa: E402

NAMES = ["k1", "k2", "payload"]
ARMS = {"A": (420.0, 560.0, 0.5), "B": (340.0, 655.0, 0.85), "H": (420.0, 560.0, 0.5)}
#: The arms' SPEC §1b terms (a harmonic drive's: docs/transmission.md) and the link-side ones their fit adds.
LOSSES = {"H": {"stiffness_cubic": [14000.0, 13440.0], "joint_damping": [0.8, 0.9], "motor_coulomb": [0.9, 0.9]}}
LINK_TERMS = {"H": ["stiffness_cubic1", "stiffness_cubic2", "joint_damping1", "joint_damping2"]}
LOG_NOISE = {"x": 1e-3, "y": 1e-3, "qm1": 1e-4, "qm2": 1e-4, "tau1": 0.05, "tau2": 0.05}
#: name -> (control period [s] or None, delay, loop settings or None)
LOOPS = {
    "ideal": (None, 0, None),
    "500 Hz, delay 1, no noise": (2e-3, 1, None),
    "realistic": (2e-3, 1, dict(noise_pos=1e-3, noise_vel=1e-2, noise_motor_vel=1e-2, disturbance=0.5,
                                disturbance_time=0.05, torque_limit=30.0)),
}


def true_plant(arm_name: str):
    """The arm ``arm_name`` names: its stiffnesses and payload (:data:`ARMS`) and its §1b terms (:data:`LOSSES`)."""
    k1, k2, payload = ARMS[arm_name]
    return fj.default_plant(stiffness=np.array([k1, k2]), payload_mass=payload)._replace(
        **{k: np.asarray(v, float) for k, v in LOSSES.get(arm_name, {}).items()})


def make_logs(plant, loop_name: str, gains, seeds: list[int], duration: float = 60.0, rate: float = 100.0):
    """One log per seed: the loop's own draws from the seed's key, the log noise from a NumPy generator."""
    period, delay, settings = LOOPS[loop_name]
    config = fj.SimConfig(duration=duration + 0.01, control_period=period, delay=delay)
    loop = None if settings is None else fj.loop_settings(**settings)
    plants = fj.stack_plants([plant] * len(seeds))
    keys = np.stack([np.asarray(jax.random.PRNGKey(s)) for s in seeds])
    batch = fj.simulate_batch(plants, gains, config, loop=loop, key=keys if loop is not None else None)
    every = round(1.0 / (rate * config.dt))
    logs, cleans = [], []
    for i, seed in enumerate(seeds):
        one = jax.tree_util.tree_map(lambda a, i=i: np.asarray(a)[i], batch._replace(trajectory=None))
        rows = slice(0, round(duration / config.dt) + 1, every)
        clean = {"x": one.y[rows, 0], "y": one.y[rows, 1], "qm1": one.q_m[rows, 0], "qm2": one.q_m[rows, 1],
                 "tau1": one.tau[rows, 0], "tau2": one.tau[rows, 1]}
        rng = np.random.default_rng(1000 + seed)
        cols = {c: v + LOG_NOISE[c] * rng.standard_normal(v.shape) for c, v in clean.items()}
        if loop is not None and float(loop.noise_pos) > 0:
            xy = controller_positions(one, loop, config, keys[i])
            cols["x"], cols["y"] = xy[rows, 0], xy[rows, 1]
        logs.append(RunLog(one.t[rows], cols, f"{loop_name} seed {seed}"))
        cleans.append(RunLog(one.t[rows], clean, f"{loop_name} seed {seed}, no noise"))
    return logs, (period, delay, settings), cleans


def shoot(log, window_s=WINDOW_S, terms=()):
    """Multiple shooting on the link side from the equation-error start (``terms``: §1b terms fitted too, from 0)."""
    base = fj.default_plant()
    first = equation_error_start(base, NAMES, log, start_values(base, NAMES))
    windows = make_windows(base, log, 1e-3, window_s)
    names = NAMES + list(terms)
    start = np.concatenate([first.values, np.zeros(len(terms))])
    return fit_shooting(make_shooting_problem(base, names, windows, 1e-3), start)


def shuffled(log, clean, seed: int):
    """The log with its position columns' noise (against the ``clean`` log of the same run) permuted in time."""
    cols = dict(log.columns)
    perm = np.random.default_rng(2000 + seed).permutation(len(log.t))
    for c in ("x", "y"):
        cols[c] = clean.columns[c] + (cols[c] - clean.columns[c])[perm]
    return log._replace(columns=cols)


def _replay_loop(loop):
    period, delay, settings = loop
    return fj.LoopSpec(period, delay, settings=None if settings is None else
                       fj.loop_settings(torque_limit=settings["torque_limit"]))


def replay(log, gains, loop, start=None):
    """The closed-loop replay fit of the whole log (the loop's period, delay and limits, no noise)."""
    base = fj.default_plant()
    if start is None:
        start = equation_error_start(base, NAMES, log, start_values(base, NAMES)).values
    trajectory = fj.path_from_option("square", float(log.t[-1]), base)
    problem = make_problem(base, NAMES, LoggedRun(log, gains, "DSAC", trajectory, loop=_replay_loop(loop)))
    return fit(problem, start, windows=())


def auto(log, gains, loop, shot):
    """fjsac-identify's default: the shooting estimate, refined by the replay where the replay explains the log."""
    base = fj.default_plant()
    trajectory = fj.path_from_option("square", float(log.t[-1]), base)
    check = replay_check(base, NAMES, shot.values, LoggedRun(log, gains, "DSAC", trajectory, loop=_replay_loop(loop)))
    if not replay_explains(check, loop[1], shot.noise):
        return shot
    refined = replay(log, gains, loop, shot.values)
    problem = make_problem(base, NAMES, LoggedRun(log, gains, "DSAC", trajectory, loop=_replay_loop(loop)))
    sim = np.asarray(problem.columns(to_internal(NAMES, refined.values))[0])
    reason = replay_rejected(NAMES, (shot.values, shot.std_errors), refined.values, problem.replay.measured - sim,
                             problem.replay.columns)
    return shot if reason else refined


def summarise(truth, fits, label, names=NAMES):
    """Per parameter: errors, spread, median standard error and coverage within 2 SE."""
    values = np.array([f.values for f in fits])
    ses = np.array([f.std_errors for f in fits])
    rows = []
    for j, name in enumerate(names):
        err = values[:, j] - truth[j]
        rows.append({"method": label, "parameter": name, "fits": len(fits), "truth": truth[j],
                     "mean_error": float(np.mean(err)), "max_abs_error": float(np.max(np.abs(err))),
                     "relative_max_error": float(np.max(np.abs(err)) / truth[j]),
                     "spread": float(np.std(values[:, j], ddof=1)) if len(fits) > 1 else None,
                     "median_se": float(np.median(ses[:, j])),
                     "within_2se": float(np.mean(np.abs(err) <= 2 * ses[:, j])),
                     "values": values[:, j].tolist(), "std_errors": ses[:, j].tolist()})
    return rows


def main() -> None:
    """Run the study and write its tables."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--first-seed", type=int, default=0, help="the first noise seed (default 0)")
    p.add_argument("--log-rate", type=float, default=100.0, help="log samples per second (default 100)")
    p.add_argument("--shuffle", action="store_true",
                   help="also fit each log with its position noise shuffled in time (decoupled from the motion)")
    p.add_argument("--noise-free", action="store_true",
                   help="also fit each run's log without its sensors' noise (what the splines and the model cost)")
    p.add_argument("--gains", default=None, help="gains JSON (default: a fresh fjsac-tune's, else the paper's "
                   "with K_v = 15)")
    p.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    p.add_argument("--loops", nargs="+", default=list(LOOPS), choices=list(LOOPS))
    p.add_argument("--replay", type=int, default=3, help="logs per case also fitted by the closed-loop replay")
    p.add_argument("--windows", nargs="*", type=float, default=[], help="other window lengths to compare [s]")
    p.add_argument("--out", default="results/identification_study")
    args = p.parse_args()
    gains = fj.load_gains(args.gains)[0] if args.gains else fj.paper_gains("DSAC")._replace(k_v=np.array([15.0, 15.0]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, started = [], time.perf_counter()
    for arm_name in args.arms:
        terms = LINK_TERMS.get(arm_name, [])
        names = NAMES + terms
        plant = true_plant(arm_name)
        truth = [physical_value(plant, n) for n in names]
        for loop_name in args.loops:
            seeds = list(range(args.first_seed, args.first_seed + args.seeds))
            logs, loop, cleans = make_logs(plant, loop_name, gains, seeds, rate=args.log_rate)
            t0 = time.perf_counter()
            fits = [shoot(log, terms=terms) for log in logs]
            seconds = (time.perf_counter() - t0) / len(logs)
            for r in summarise(truth, fits, f"shooting {WINDOW_S:g} s", names):
                rows.append({"arm": arm_name, "loop": loop_name, "seconds_per_fit": seconds, **r})
            if args.shuffle and (loop[2] or {}).get("noise_pos", 0.0) > 0:  # x, y as the controller measured them
                mixed = [shoot(shuffled(log, clean, seed), terms=terms)
                         for log, clean, seed in zip(logs, cleans, seeds, strict=True)]
                for r in summarise(truth, mixed, f"shooting {WINDOW_S:g} s, position noise shuffled", names):
                    rows.append({"arm": arm_name, "loop": loop_name, **r})
            if args.noise_free:
                exact = [shoot(clean, terms=terms) for clean in cleans]
                for r in summarise(truth, exact, f"shooting {WINDOW_S:g} s, the same runs logged without noise", names):
                    rows.append({"arm": arm_name, "loop": loop_name, **r})
            if not terms:  # the replay and the default's refinement are for SPEC §1 arms
                t0 = time.perf_counter()
                chosen = [auto(log, gains, loop, shot) for log, shot in zip(logs, fits, strict=True)]
                seconds = (time.perf_counter() - t0) / len(logs)
                refined = sum(not hasattr(c, "delta") for c in chosen)
                for r in summarise(truth, chosen, f"default (refined by the replay on {refined} of {len(logs)})"):
                    rows.append({"arm": arm_name, "loop": loop_name, "seconds_extra_per_fit": seconds, **r})
                for w in args.windows:
                    for r in summarise(truth, [shoot(log, w) for log in logs], f"shooting {w:g} s"):
                        rows.append({"arm": arm_name, "loop": loop_name, **r})
                if args.replay:
                    t0 = time.perf_counter()
                    fits = [replay(log, gains, loop) for log in logs[: args.replay]]
                    seconds = (time.perf_counter() - t0) / len(fits)
                    for r in summarise(truth, fits, "closed-loop replay"):
                        rows.append({"arm": arm_name, "loop": loop_name, "seconds_per_fit": seconds, **r})
            print(f"{arm_name} {loop_name}: done ({time.perf_counter() - started:.0f} s)", flush=True)
            write_tables(out, rows, args)


def write_tables(out: Path, rows: list[dict], args) -> None:
    """identification_study.json and .md, rewritten after every case (an interrupted study keeps its cases)."""
    (out / "identification_study.json").write_text(json.dumps({"rows": rows, "seeds": args.seeds,
                                                               "first_seed": args.first_seed, "log_rate": args.log_rate,
                                                               "versions": versions(),
                                                               "gains": args.gains or "paper, K_v = 15"}, indent=1))
    lines = ["| arm | loop | method | parameter | truth | max error | mean error | spread | median SE | "
             "within 2 SE |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        spread = "—" if r["spread"] is None else f"{r['spread']:.3g}"
        lines.append(f"| {r['arm']} | {r['loop']} | {r['method']} | {r['parameter']} | {r['truth']:g} | "
                     f"{r['max_abs_error']:.3g} ({100 * r['relative_max_error']:.2f} %) | {r['mean_error']:+.3g} | "
                     f"{spread} | {r['median_se']:.3g} | {r['within_2se'] * r['fits']:.0f}/{r['fits']} |")
    (out / "identification_study.md").write_text("\n".join(lines) + "\n")

if __name__ == "__main__":
    main()
