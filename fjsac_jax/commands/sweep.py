"""``fjsac-sweep``: where does a gain set stay safe? Metrics over stiffness (and more).

Evaluate gain sets over many plants (vmapped, chunked, sharded over all devices): corner overshoot,
RMS errors, torque and divergence vs joint stiffness, 2-D grids, or Monte-Carlo samples.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..loop import member_keys
from ..params import LOSS_FIELDS
from .common import command_parser, help_text, jsonable, log, run_cli, versions
from .flags import (
    add_cpu_devices_option,
    add_loop_options,
    add_path_option,
    add_plant_option,
    loop_from_args,
    plant_from_option,
)

#: The §1b loss fields a grid can put on its second axis (``k-joint_damping``, ...) and a Monte-Carlo run can draw.
LOSS_AXES = LOSS_FIELDS
GRIDS = ("k-payload", "k-inertia", "k1-k2", *(f"k-{name}" for name in LOSS_AXES))


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-sweep``."""
    p = command_parser("fjsac-sweep", help_text(__doc__), out="results/sweep")
    p.add_argument("--gains", action="append", default=[], metavar="FILE",
                   help="gains JSON (repeatable); default: paper DSAC and paper DMSAC")
    p.add_argument("--k-min", type=float, default=50.0, help="lowest stiffness [N·m/rad]")
    p.add_argument("--k-max", type=float, default=1500.0, help="highest stiffness [N·m/rad]")
    p.add_argument("--num", type=int, default=256, help="points on the stiffness axis")
    p.add_argument("--log", action="store_true", help="log-spaced stiffness (default linear)")
    p.add_argument("--joint", choices=("both", "1", "2"), default="both",
                   help="vary both joints together, or only joint 1 / 2 (the other keeps the arm's stiffness, "
                   "500 by default)")
    p.add_argument("--grid", choices=GRIDS, default=None,
                   help="2-D grid: stiffness x tip payload, stiffness x motor inertia, k1 x k2, or stiffness x one of "
                   "the transmission's terms (SPEC §1b, both joints, over --loss-range)")
    p.add_argument("--loss-range", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="the range of the transmission term of a k-<term> grid, in its unit (SPEC §1b)")
    p.add_argument("--sample-losses", nargs="+", default=[], metavar="TERM=LO:HI",
                   help="Monte-Carlo: also draw these transmission terms, U(LO, HI) per joint "
                   f"({', '.join(LOSS_AXES)})")
    p.add_argument("--grid-num", type=int, default=24, help="points per axis of the 2-D grid")
    p.add_argument("--payload-max", type=float, default=5.0, help="largest tip payload [kg] (k-payload)")
    p.add_argument("--inertia-range", type=float, nargs=2, default=[0.07, 1.0], metavar=("LO", "HI"),
                   help="motor inertia range [kg·m²] (k-inertia)")
    p.add_argument("--samples", type=int, default=0,
                   help="Monte-Carlo: N random plants (k1, k2 log-uniform in [k-min, k-max], masses and "
                   "motor inertias x U(0.8, 1.2), payload U(0, payload-max))")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the Monte-Carlo samples")
    p.add_argument("--duration", type=float, default=60.0, help="horizon in s")
    add_path_option(p)
    add_plant_option(p)
    p.add_argument("--chunk-size", type=int, default=256, help="members per compiled call")
    add_loop_options(p, seed=False, hold=True)
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted sweep in --out (same arguments): finished chunks, saved in "
                   "OUT/partial/ as they complete, are not run again")
    add_cpu_devices_option(p)
    return p


def _plants(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """The sweep's plant batch and the description of its axes: a Monte-Carlo sample, a grid or a 1-D line."""
    import fjsac_jax as fj

    base = plant_from_option(args.plant)
    if args.num < 1 or args.grid_num < 2 or args.samples < 0:
        raise ValueError("--num must be >= 1, --grid-num >= 2 and --samples >= 0")
    if not 0 < args.k_min <= args.k_max:
        raise ValueError(f"need 0 < --k-min <= --k-max, got {args.k_min}, {args.k_max}")
    if args.samples:
        return _monte_carlo(args, base)
    space = np.geomspace if args.log else np.linspace
    if args.grid:
        return _grid(args, base, space(args.k_min, args.k_max, args.grid_num))
    ks = space(args.k_min, args.k_max, args.num)
    if args.joint == "both":
        stiff = ks
    else:
        stiff = np.tile(np.asarray(base.stiffness, float), (ks.size, 1))  # the other joint keeps the arm's
        stiff[:, int(args.joint) - 1] = ks
    return fj.plant_batch(base, stiffness=stiff), {"kind": "1d", "joint": args.joint, "stiffness": ks.tolist()}


def _monte_carlo(args: argparse.Namespace, base) -> tuple[Any, dict[str, Any]]:
    """``--samples N`` plants drawn around ``base`` (stiffness log-uniform, masses and inertias ±20 %, ...)."""
    import jax

    import fjsac_jax as fj

    key = jax.random.PRNGKey(args.seed)
    keys = jax.random.split(key, 4)
    n = args.samples
    logk = jax.random.uniform(keys[0], (n, 2), minval=np.log(args.k_min), maxval=np.log(args.k_max))
    mass = np.asarray(base.link_masses) * np.asarray(jax.random.uniform(keys[1], (n, 2), minval=0.8, maxval=1.2))
    jm = np.asarray(base.motor_inertias) * np.asarray(jax.random.uniform(keys[2], (n, 2), minval=0.8, maxval=1.2))
    payload = np.asarray(jax.random.uniform(keys[3], (n,), minval=0.0, maxval=args.payload_max))
    losses = _loss_ranges(args.sample_losses)
    drawn = {name: np.asarray(jax.random.uniform(jax.random.fold_in(key, 100 + i), (n, 2), minval=lo,
                                                 maxval=hi)) for i, (name, (lo, hi)) in enumerate(losses.items())}
    plants = fj.plant_batch(base, stiffness=np.exp(np.asarray(logk)), link_masses=mass,
                            motor_inertias=jm, payload_mass=payload, **drawn)
    axes = {"kind": "monte-carlo", "seed": args.seed, "samples": n, "prng": "jax.random.PRNGKey",
            "distributions": {"stiffness": f"log-uniform [{args.k_min}, {args.k_max}] per joint",
                              "link_masses": "nominal x U(0.8, 1.2)", "motor_inertias": "nominal x U(0.8, 1.2)",
                              "payload_mass": f"U(0, {args.payload_max})",
                              **{name: f"U({lo:g}, {hi:g}) per joint" for name, (lo, hi) in losses.items()}}}
    return plants, axes


def _grid(args: argparse.Namespace, base, ks: np.ndarray) -> tuple[Any, dict[str, Any]]:
    """``--grid``: the stiffness values ``ks`` against the grid's second axis."""
    import fjsac_jax as fj

    if args.grid == "k-payload":
        other = np.linspace(0.0, args.payload_max, args.grid_num)
        names, fields = ("stiffness", "payload_mass"), lambda kk, oo: {"stiffness": kk, "payload_mass": oo}
    elif args.grid == "k-inertia":
        lo, hi = args.inertia_range
        other = np.geomspace(lo, hi, args.grid_num)
        names, fields = ("stiffness", "motor_inertia"), lambda kk, oo: {"stiffness": kk, "motor_inertias": oo}
    elif args.grid == "k1-k2":
        other = ks
        names, fields = ("stiffness_1", "stiffness_2"), lambda kk, oo: {"stiffness": np.stack([kk, oo], 1)}
    else:
        field = args.grid[2:]
        if args.loss_range is None:
            raise ValueError(f"--grid {args.grid} needs --loss-range LO HI (the range of {field})")
        lo, hi = _loss_ranges([f"{field}={args.loss_range[0]}:{args.loss_range[1]}"])[field]
        other = np.linspace(lo, hi, args.grid_num)
        names, fields = ("stiffness", field), lambda kk, oo: {"stiffness": kk, field: oo}
    kk, oo = np.meshgrid(ks, other, indexing="ij")
    plants = fj.plant_batch(base, **fields(kk.ravel(), oo.ravel()))
    return plants, {"kind": "grid", "grid": args.grid, "x_name": names[0], "y_name": names[1],
                    "x": ks.tolist(), "y": other.tolist()}


def _loss_ranges(items: list[str]) -> dict[str, tuple[float, float]]:
    """``["motor_coulomb=0:3"]`` -> ``{"motor_coulomb": (0.0, 3.0)}``, checked (0 <= LO <= HI, a known term)."""
    out = {}
    for item in items:
        name, _, text = item.partition("=")
        lo_text, colon, hi_text = text.partition(":")
        try:
            lo, hi = float(lo_text), float(hi_text)
        except ValueError:
            lo = hi = math.nan
        if name not in LOSS_AXES or not colon:
            raise ValueError(f"a transmission range is TERM=LO:HI with TERM one of {', '.join(LOSS_AXES)}; "
                             f"got {item!r}")
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi) or name in out:
            raise ValueError(f"{name}: the range must be finite with 0 <= LO <= HI, given once; got {text!r}")
        out[name] = (lo, hi)
    return out


def _segments(flag: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges ``(first, last)`` of the runs of True in ``flag``."""
    out, start = [], None
    for i, f in enumerate(np.asarray(flag, bool)):
        if f and start is None:
            start = i
        if not f and start is not None:
            out.append((start, i - 1))
            start = None
    if start is not None:
        out.append((start, len(flag) - 1))
    return out


def stable_ranges(k: np.ndarray, diverged: np.ndarray) -> list[list[float]]:
    """Contiguous stiffness intervals (sampled endpoints) where no run diverged."""
    return [[float(k[a]), float(k[b])] for a, b in _segments(~np.asarray(diverged, bool))]


def _plot_1d(path: Path, axes: dict[str, Any], sets: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = np.asarray(axes["stiffness"])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for i, (name, res) in enumerate(sets.items()):
        m = res["metrics"]
        over, top_label = _headline(m)
        div = np.asarray(m["diverged"], bool)
        color = f"C{i}"
        a1.plot(k, np.where(div, np.nan, over), color=color, label=name)
        a2.plot(k, np.where(div, np.nan, np.asarray(m["model_error_rms"], float)), color=color, label=name)
        for lo, hi in _runs(k, div):
            for ax in (a1, a2):
                ax.axvspan(lo, hi, color=color, alpha=0.15, lw=0)
    a1.set_ylabel(top_label)
    a2.set_ylabel("RMS model-following error [m]")
    for ax in (a1, a2):
        if any(np.any(np.isfinite(np.asarray(line.get_ydata(), float)) & (np.asarray(line.get_ydata(), float) > 0))
               for line in ax.get_lines()):
            ax.set_yscale("log")
    a2.set_xlabel("joint stiffness k [N·m/rad]" + ("" if axes["joint"] == "both" else f" (joint {axes['joint']})"))
    a1.set_title("overshoot and error vs stiffness (shaded: diverged)")
    a1.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _worst(overshoots) -> np.ndarray:
    """Worst corner per point, ignoring corners the horizon never reached (NaN for a path without corners)."""
    arr = np.asarray(overshoots, float)
    if arr.ndim < 2 or arr.shape[1] == 0:
        return np.full(arr.shape[0], np.nan)
    finite_any = np.any(~np.isnan(arr), axis=1)
    return np.where(finite_any, np.nanmax(np.where(np.isnan(arr), -np.inf, arr), axis=1), np.nan)


def _headline(metrics: dict[str, Any]) -> tuple[np.ndarray, str]:
    """The plotted metric: worst corner overshoot, or the RMS path error on a path without corners."""
    if np.asarray(metrics["corner_overshoots"], float).shape[-1] == 0:
        return np.asarray(metrics["path_error_rms"], float), "RMS path error [m] (the path has no corners)"
    return _worst(metrics["corner_overshoots"]), "worst corner overshoot [m]"


def _runs(k: np.ndarray, flag: np.ndarray) -> list[tuple[float, float]]:
    """Shaded intervals (half a step beyond the sampled ends) where ``flag`` holds."""
    step = (k[1] - k[0]) / 2 if k.size > 1 else 1.0
    return [(k[a] - step, k[b] + step) for a, b in _segments(flag)]


def _plot_grid(path: Path, axes: dict[str, Any], sets: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x, y = np.asarray(axes["x"]), np.asarray(axes["y"])
    fig, ax_list = plt.subplots(1, len(sets), figsize=(6 * len(sets), 5), squeeze=False)
    for ax, (name, res) in zip(ax_list[0], sets.items(), strict=True):
        m = res["metrics"]
        over, label = _headline(m)
        over = over.reshape(x.size, y.size)
        div = np.asarray(m["diverged"], bool).reshape(x.size, y.size)
        im = ax.pcolormesh(x, y, np.where(div, np.nan, over).T, shading="auto", cmap="viridis")
        if div.any() and (~div).any():
            ax.contour(x, y, div.T.astype(float), levels=[0.5], colors="r", linewidths=2)
        fig.colorbar(im, ax=ax, label=label)
        ax.set_xlabel(axes["x_name"])
        ax.set_ylabel(axes["y_name"])
        ax.set_title(f"{name} (red: stability boundary, blank: diverged)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_mc(path: Path, plants, sets: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = np.asarray(plants.stiffness)
    fig, ax_list = plt.subplots(1, len(sets), figsize=(6 * len(sets), 5), squeeze=False)
    for ax, (name, res) in zip(ax_list[0], sets.items(), strict=True):
        div = np.asarray(res["metrics"]["diverged"], bool)
        over, label = _headline(res["metrics"])
        shown = ~div & np.isfinite(over)
        if shown.any():
            sc = ax.scatter(k[shown, 0], k[shown, 1], c=over[shown], s=12, cmap="viridis")
            fig.colorbar(sc, ax=ax, label=label)
        blank = ~div & ~np.isfinite(over)
        if blank.any():  # a horizon that ends before the path's first corner has no overshoot to colour by
            ax.scatter(k[blank, 0], k[blank, 1], c="0.6", s=12, label="held, no corner within the horizon")
        ax.scatter(k[div, 0], k[div, 1], marker="x", c="r", s=16, label="diverged")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("k1 [N·m/rad]")
        ax.set_ylabel("k2 [N·m/rad]")
        ax.set_title(f"{name}: {div.sum()} of {div.size} diverged")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the sweep for every gain set and write JSON, CSV and figures.

    Each finished chunk is saved at once (atomically) under ``OUT/partial/``, so
    an interrupted sweep continues with ``--resume``; the partial files are
    removed once the final files are written.
    """
    import fjsac_jax as fj

    from ..files import write_json_atomic
    from ..progress import Progress

    out = Path(args.out)
    gain_sets = _gain_sets(args.gains)
    plants, axes = _plants(args)
    trajectory = fj.path_from_option(args.path, args.duration, plant_from_option(args.plant))
    total = int(np.shape(plants.stiffness)[0])
    loop, _ = loop_from_args(args, 1e-3)
    # Each point its own draws (stream 1 of --seed; stream 0 draws the Monte-Carlo plants).
    members = fj.with_loop(fj.Scenario(plants, trajectory), loop.settings, member_keys(args.seed, total, 1))
    store = PartialStore(out / PARTIAL_DIR, _fingerprint(args, plants, gain_sets, trajectory), resume=args.resume)
    loop_text = loop.describe(1e-3)
    log(f"loop: {loop_text}")
    sets: dict[str, Any] = {}
    try:
        for index, (name, (gains, controller, source)) in enumerate(gain_sets.items()):
            done = store.load(index)
            log(f"{name}: {total} closed-loop runs of {args.duration:g} s"
                + (f" ({sum(len(v[1]) for v in done.values())} done before)" if done else ""))
            bar = Progress(f"  {name}", total)
            cfg = loop.config(fj.SimConfig(duration=args.duration, controller=controller))
            hooks = fj.SweepHooks(done, on_chunk=lambda chunk, m, t, index=index: store.save(index, chunk, m, t),
                                  progress=lambda d, n, sec, bar=bar: bar.update(d, f"{d / max(sec, 1e-9):.1f} runs/s"))
            res = fj.sweep(members, gains, cfg, chunk_size=args.chunk_size, hooks=hooks)
            bar.close()
            metrics = fj.metrics_to_dict(res.metrics)
            entry = {"controller": controller, "source": source, "metrics": metrics,
                     "diverged_time": res.diverged_time.tolist(), "seconds": res.seconds,
                     "runs_per_second": total / res.seconds, "devices": res.devices,
                     "diverged_count": int(np.sum(metrics["diverged"]))}
            if axes["kind"] == "1d":
                entry["stable_ranges"] = stable_ranges(np.asarray(axes["stiffness"]), np.asarray(metrics["diverged"]))
                log(f"  stable over {entry['stable_ranges']} N·m/rad; {entry['diverged_count']} diverged")
            sets[name] = entry
    except KeyboardInterrupt:
        log(f"interrupted: {store.count()} finished chunks are saved in {store.folder}; continue with the same "
            "command plus --resume")
        raise
    result = {"axes": axes, "gain_sets": sets, "plants": jsonable(plants._asdict()),
              "duration": args.duration, "path": args.path, "plant": args.plant or "SPEC §1 defaults",
              "loop": {"description": loop_text, **loop.to_json(), "seed": args.seed, "key_stream": 1},
              "versions": versions()}
    write_json_atomic(out / "sweep.json", jsonable(result))
    _write_csv(out / "sweep.csv", plants, sets)
    _plot(out, axes, plants, sets)
    store.remove()
    log(f"wrote {out}")
    return result


def _gain_sets(paths: list[str] | None) -> dict[str, tuple[Any, str, str]]:
    """``name -> (gains, controller, source)``: the ``--gains`` files, or the paper's gains of each controller."""
    import fjsac_jax as fj

    if not paths:
        return {f"paper {c}": (fj.paper_gains(c), c, "paper") for c in fj.CONTROLLERS}
    sets = {}
    for path in paths:
        gains, controller = fj.load_gains(path)
        sets[f"{Path(path).stem} ({controller})"] = (gains, controller, str(path))
    return sets


def _plot(out: Path, axes: dict[str, Any], plants, sets: dict[str, Any]) -> None:
    """The sweep's figure: stability along the line, the grid's map, or the Monte-Carlo scatter."""
    if axes["kind"] == "1d":
        _plot_1d(out / "sweep.png", axes, sets)
    elif axes["kind"] == "grid":
        _plot_grid(out / f"grid_{axes['grid']}.png", axes, sets)
    else:
        _plot_mc(out / "monte_carlo.png", plants, sets)


#: Sub-folder of ``--out`` with the finished chunks of a sweep in progress.
PARTIAL_DIR = "partial"


def _fingerprint(args: argparse.Namespace, plants, gain_sets: dict[str, Any], trajectory) -> dict[str, Any]:
    """What fixes a sweep's results: the points, the path, the gain sets, the horizon and the chunk layout."""
    import hashlib

    import jax

    import fjsac_jax as fj

    digest = hashlib.sha256()
    for leaf in (*plants, trajectory.waypoints, trajectory.times):
        digest.update(np.ascontiguousarray(np.asarray(leaf, np.float64)).tobytes())
    return {"points": digest.hexdigest(), "total": int(np.shape(plants.stiffness)[0]),
            "gain_sets": {name: fj.gains_to_dict(g, c) for name, (g, c, _) in gain_sets.items()},
            "duration": args.duration, "chunk_size": args.chunk_size, "devices": len(jax.devices()),
            "loop": [args.noise, args.disturbance, args.torque_limit, args.control_rate, args.delay, args.seed]}


class PartialStore:
    """Finished sweep chunks on disk: ``manifest.json`` plus one ``.npz`` per chunk, written atomically."""

    def __init__(self, folder: Path, fingerprint: dict[str, Any], *, resume: bool):
        import json
        import shutil

        self.folder, self.fingerprint = folder, fingerprint
        manifest = folder / "manifest.json"
        if resume:
            if not manifest.exists():
                raise ValueError(f"--resume: no interrupted sweep in {folder.parent} ({manifest} not found)")
            try:
                saved = json.loads(manifest.read_text())["fingerprint"]
            except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"--resume: {manifest} is unreadable ({type(exc).__name__}: {exc}); delete "
                                 f"{folder} to start the sweep again") from None
            if saved != fingerprint:
                changed = sorted(k for k in fingerprint if saved.get(k) != fingerprint[k]) if isinstance(saved, dict) \
                    else ["all"]
                raise ValueError(f"--resume: the sweep in {folder.parent} was started with other arguments "
                                 f"(differs in: {', '.join(changed)}); rerun it with the same ones, or without "
                                 "--resume to start again")
            return
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        from ..files import write_json_atomic

        write_json_atomic(manifest, {"fingerprint": fingerprint})

    def _path(self, set_index: int, chunk_index: int) -> Path:
        return self.folder / f"set{set_index:02d}_chunk{chunk_index:05d}.npz"

    def save(self, set_index: int, chunk, metrics, diverged_time) -> None:
        """Write one finished chunk (a temporary file renamed into place)."""
        import os

        path = self._path(set_index, chunk.index)
        tmp = path.with_name(f".{path.stem}.tmp.npz")
        np.savez(tmp, start=chunk.start, stop=chunk.stop, diverged_time=diverged_time,
                 **{f"m_{k}": np.asarray(v) for k, v in metrics._asdict().items()})
        os.replace(tmp, path)

    def load(self, set_index: int) -> dict[int, tuple[Any, np.ndarray]]:
        """The chunks of gain set ``set_index`` saved so far; a corrupted file is refused by name."""
        import zipfile

        import fjsac_jax as fj

        done = {}
        for path in sorted(self.folder.glob(f"set{set_index:02d}_chunk*.npz")):
            try:
                index = int(path.stem.split("chunk")[1])
                with np.load(path, allow_pickle=False) as data:
                    metrics = fj.Metrics(**{k: np.asarray(data[f"m_{k}"]) for k in fj.Metrics._fields})
                    dtime = np.asarray(data["diverged_time"])
                    size = int(data["stop"]) - int(data["start"])
                if dtime.shape != (size,) or np.shape(metrics.diverged) != (size,):
                    raise ValueError("sizes disagree")
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
                raise ValueError(f"--resume: {path} is unreadable or corrupted ({type(exc).__name__}: {exc}); "
                                 "delete it to run that chunk again") from None
            done[index] = (metrics, dtime)
        return done

    def count(self) -> int:
        """Number of chunk files saved."""
        return len(list(self.folder.glob("set*_chunk*.npz")))

    def remove(self) -> None:
        """Delete the partial folder (after the final files are written)."""
        import shutil

        shutil.rmtree(self.folder, ignore_errors=True)


def _nanmean(values) -> float:
    """Mean of the measured entries (NaN when none was measured), without NumPy's empty-slice warning."""
    arr = np.asarray(values, float)
    arr = arr[~np.isnan(arr)]
    return float(arr.mean()) if arr.size else float("nan")


def _write_csv(path: Path, plants, sets: dict[str, Any]) -> None:
    k = np.asarray(plants.stiffness)
    corners = max((np.asarray(e["metrics"]["corner_overshoots"], float).shape[-1] for e in sets.values()), default=0)
    fields = ["gain_set", "k1", "k2", "payload_mass", "motor_inertia_1", "motor_inertia_2", "diverged",
              *(f"overshoot_{c + 1}" for c in range(corners)), "model_error_rms", "path_error_rms",
              "torque_peak", "residual_oscillation_mean", "deflection_peak"]
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(fields)
        for name, entry in sets.items():
            m = entry["metrics"]
            for i in range(k.shape[0]):
                w.writerow([name, k[i, 0], k[i, 1], np.asarray(plants.payload_mass)[i],
                            np.asarray(plants.motor_inertias)[i, 0], np.asarray(plants.motor_inertias)[i, 1],
                            m["diverged"][i], *m["corner_overshoots"][i], m["model_error_rms"][i],
                            m["path_error_rms"][i], m["torque_peak"][i],
                            _nanmean(m["residual_oscillation"][i]), m["deflection_peak"][i]])
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    return run_cli("fjsac-sweep", build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
