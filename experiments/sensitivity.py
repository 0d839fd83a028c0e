"""``fjsac-sensitivity``: d(worst corner overshoot)/d(stiffness) over a range of k, from one vmap(grad).

Worst corner overshoot of the paper's gains and its derivative with respect to the joint stiffness,
over a range of k, from one jax.vmap(jax.grad(...)); central differences check a few slopes.

The README's example of differentiating with respect to the plant: the public
constructor ``fj.default_plant`` takes the traced stiffness, ``jax.grad``
differentiates the 60 s closed loop and ``jax.vmap`` runs every k at once. A
few central differences (separate forward runs) check the slopes.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from fjsac_jax.commands.common import command_parser, help_text, jsonable, log, run_cli, versions


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-sensitivity``."""
    p = command_parser("fjsac-sensitivity", help_text(__doc__), out="results/sensitivity")
    p.add_argument("--controller", choices=("DSAC", "DMSAC"), default="DSAC")
    p.add_argument("--k-min", type=float, default=150.0, help="lowest stiffness [N·m/rad] (default 150)")
    p.add_argument("--k-max", type=float, default=900.0, help="highest stiffness [N·m/rad] (default 900)")
    p.add_argument("--num", type=int, default=16, help="stiffness values (default 16)")
    p.add_argument("--checks", type=int, default=3, help="slopes checked by central differences (default 3)")
    p.add_argument("--duration", type=float, default=60.0, help="horizon in s")
    return p


def worst_overshoot_fn(controller: str, duration: float):
    """``k -> worst corner overshoot [m]`` of the paper's gains, differentiable in ``k``."""
    import jax.numpy as jnp

    import fjsac_jax as fj

    gains, config = fj.paper_gains(controller), fj.SimConfig(controller=controller, duration=duration)

    def worst_overshoot(k):
        rollout = fj.simulate(fj.default_plant(stiffness=k), gains, config)
        return jnp.max(fj.corner_overshoots(rollout))

    return worst_overshoot


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Compute, check, plot and save; returns the ``sensitivity.json`` content."""
    import jax

    from fjsac_jax.files import write_json_atomic

    if args.num < 2 or not 0 < args.k_min < args.k_max:
        raise ValueError(f"need --num >= 2 and 0 < --k-min < --k-max, got {args.num}, {args.k_min}, {args.k_max}")
    if not 0 <= args.checks <= args.num:
        raise ValueError(f"--checks must be in [0, --num], got {args.checks}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    f = worst_overshoot_fn(args.controller, args.duration)
    ks = np.linspace(args.k_min, args.k_max, args.num)
    log(f"{args.controller}: worst overshoot and its slope at {args.num} stiffness values, one vmap(grad)")
    t0 = time.perf_counter()
    values, slopes = jax.jit(jax.vmap(jax.value_and_grad(f)))(ks)
    values, slopes = np.asarray(values), np.asarray(slopes)
    grad_seconds = time.perf_counter() - t0
    checks = []
    forward = jax.jit(f)
    for i in np.linspace(0, args.num - 1, args.checks).round().astype(int) if args.checks else []:
        h = 1e-3 * ks[i]
        fd = (float(forward(ks[i] + h)) - float(forward(ks[i] - h))) / (2 * h)
        checks.append({"k": float(ks[i]), "grad": float(slopes[i]), "central_difference": fd, "step": h})
        log(f"  k = {ks[i]:.0f}: grad {slopes[i]:.4e}, central difference {fd:.4e} m per N·m/rad")
    result = {"controller": args.controller, "duration": args.duration, "stiffness": ks.tolist(),
              "worst_overshoot": values.tolist(), "d_worst_overshoot_dk": slopes.tolist(),
              "finite_difference_checks": checks, "vmap_grad_seconds": grad_seconds, "versions": versions()}
    write_json_atomic(out / "sensitivity.json", jsonable(result))
    _plot(out / "sensitivity.png", result)
    log(f"wrote {out}/sensitivity.json, sensitivity.png ({grad_seconds:.1f} s for the vmap(grad))")
    return result


def _plot(path: Path, result: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = np.asarray(result["stiffness"])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    a1.plot(ks, np.asarray(result["worst_overshoot"]) * 1e3, "o-")
    a1.set_ylabel("worst corner overshoot [mm]")
    a1.set_title(f"{result['controller']}, paper gains: overshoot and its stiffness derivative (one vmap(grad))")
    a2.plot(ks, np.asarray(result["d_worst_overshoot_dk"]) * 1e3, "o-", label="jax.grad")
    checks = result["finite_difference_checks"]
    if checks:
        a2.plot([c["k"] for c in checks], [c["central_difference"] * 1e3 for c in checks], "kx", ms=9,
                label="central difference")
    a2.axhline(0.0, color="0.6", lw=0.8)
    a2.set_ylabel("d(worst overshoot)/dk [mm per N·m/rad]")
    a2.set_xlabel("joint stiffness k [N·m/rad]")
    a2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    return run_cli("fjsac-sensitivity", build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
