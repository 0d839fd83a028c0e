"""``fjsac-calibrate``: fit the unpublished arm parameters to the paper's nine overshoots.

Fit link masses and motor inertias (and optionally beta) to the paper's nine published corner
overshoots, and report residuals, curvature and profiles.

Link masses and motor inertias (per joint, in log space) and optionally the
reference-model β are fitted with Optax through the differentiable simulator
to the published corner overshoots of DSAC at k = 500 and 200 and DMSAC at
k = 200 (SPEC §8). The fit uses the smooth overshoot; the residuals reported
are those of the exact SPEC §7 metric at the fitted values.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from fjsac_jax.commands.common import command_parser, help_text, jsonable, log, run_cli, versions

from .common import PAPER_OVERSHOOTS

#: The fitted cases: (controller, stiffness) with published overshoots.
FIT_CASES = [("DSAC", 500.0), ("DSAC", 200.0), ("DMSAC", 200.0)]
#: The fitted parameters, as fjsac_jax.named spells them (here absolute, in log units, not factors).
PARAM_NAMES = ["link_mass1", "link_mass2", "motor_inertia1", "motor_inertia2"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``fjsac-calibrate``."""
    p = command_parser("fjsac-calibrate", help_text(__doc__), out="results/calibrate")
    p.add_argument("--iterations", type=int, default=60, help="Adam steps (default 60)")
    p.add_argument("--lr", type=float, default=0.03, help="Adam learning rate (log units, default 0.03)")
    p.add_argument("--fit-beta", action="store_true", help="also fit beta in [0, 1]")
    p.add_argument("--beta", type=float, default=0.0, help="beta (start value if --fit-beta)")
    p.add_argument("--window", type=float, default=5.0, help="overshoot window in s (SPEC §7: 5)")
    p.add_argument("--quick", action="store_true", help="tiny run for tests (20 s horizon, 3 steps)")
    return p


def _targets(duration: float) -> np.ndarray:
    rows = [PAPER_OVERSHOOTS[c][f"{k:.0f}"] for c, k in FIT_CASES]
    target = np.array(rows, dtype=np.float64)
    reached = (15.0 * np.arange(1, 4) + 5.0 <= duration + 1e-9)
    return np.where(reached[None, :], target, np.nan)


#: Residual unit [m]: residuals are absolute overshoot errors in centimetres, so the fit
#: minimises the same RMS error that the report shows (relative errors would favour the
#: 3 cm targets at the expense of the 8–11 cm ones).
RESIDUAL_SCALE = 0.01


def make_residuals(duration: float, window: float, fit_beta: bool, save_every: int = 10):
    """``theta -> residuals (9,)`` in cm, using the smooth overshoot (differentiable)."""
    import jax
    import jax.numpy as jnp

    import fjsac_jax as fj
    from fjsac_jax.reference_model import ReferenceModel
    from fjsac_jax.simulate import rollout_batch
    from fjsac_jax.system import System, static_config
    from tuning.losses import soft_corner_overshoots

    traj = fj.square_trajectory()
    base = fj.default_plant()
    target = jnp.asarray(_targets(duration))
    mask = ~jnp.isnan(target)
    safe_target = jnp.where(mask, target, 1.0)

    # One batched closed loop per controller (the controller is static): two scans, not three.
    groups = {}
    for row, (controller, k) in enumerate(FIT_CASES):
        groups.setdefault(controller, []).append((row, k))

    def residuals(theta):
        masses, inertias = jnp.exp(theta[0:2]), jnp.exp(theta[2:4])
        beta = jax.nn.sigmoid(theta[4]) if fit_beta else theta[4]
        ref = ReferenceModel(10.0, 0.9, beta)
        rows = [None] * len(FIT_CASES)
        for controller, members in groups.items():
            cfg = fj.SimConfig(duration=duration, controller=controller, save_every=save_every)
            ks = jnp.array([[k, k] for _, k in members])
            plants = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (len(members), *jnp.shape(a))),
                                            base._replace(link_masses=masses, motor_inertias=inertias))
            system = System(plants._replace(stiffness=ks), fj.paper_gains(controller), ref, traj, cfg.dt,
                            cfg.divergence_bound)
            r = rollout_batch(system, static_config(cfg, remat=True, plant=base))
            over = jax.vmap(lambda r: soft_corner_overshoots(r, overshoot_window=window))(r)
            for i, (row, _) in enumerate(members):
                rows[row] = over[i]
        pred = jnp.stack(rows)
        return jnp.where(mask, (pred - safe_target) / RESIDUAL_SCALE, 0.0).ravel()

    return residuals


def exact_overshoots(theta: np.ndarray, duration: float, window: float, fit_beta: bool) -> np.ndarray:
    """Exact SPEC §7 overshoots (3, 3) of the fitted cases at ``theta``."""
    import fjsac_jax as fj

    plant, beta = theta_to_plant(theta, fit_beta)
    out = []
    for controller, k in FIT_CASES:
        cfg = fj.SimConfig(duration=duration, controller=controller, beta=beta)
        r = fj.simulate(plant._replace(stiffness=np.array([k, k])), fj.paper_gains(controller), cfg)
        out.append(np.asarray(fj.corner_overshoots(r, window)))
    return np.array(out)


def theta_to_plant(theta: np.ndarray, fit_beta: bool):
    """The plant and beta that ``theta`` describes."""
    import fjsac_jax as fj

    theta = np.asarray(theta, dtype=np.float64)
    plant = fj.default_plant()._replace(link_masses=np.exp(theta[0:2]), motor_inertias=np.exp(theta[2:4]))
    beta = float(1 / (1 + np.exp(-theta[4]))) if fit_beta else float(theta[4])
    return fj.validate_plant(plant), beta


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Fit, analyse and write ``calibration.json`` / ``calibration.md`` / ``calibration.png``."""
    import jax
    import jax.numpy as jnp

    from fjsac_jax.files import write_json_atomic

    from .reproduce import claims, run_cases

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    duration = 20.0 if args.quick else 60.0
    iterations = 3 if args.quick else args.iterations
    if iterations < 1 or not args.lr > 0:
        raise ValueError("--iterations must be >= 1 and --lr > 0")
    if args.fit_beta and not 0.0 < args.beta < 1.0:
        args.beta = min(max(args.beta, 0.02), 0.98)
    t0 = time.perf_counter()
    residuals = make_residuals(duration, args.window, args.fit_beta)
    evaluate = _residuals_and_jacobian(residuals)
    theta0, step, opt_state = _optimiser(evaluate, args)
    loss_jit = jax.jit(lambda theta: jnp.sum(residuals(theta) ** 2))  # the final value and the profiles
    theta_best, history = _descend(step, loss_jit, theta0, opt_state, iterations, args.fit_beta)
    log("curvature (Gauss-Newton) and profiles")
    n_par = 5 if args.fit_beta else 4
    names = PARAM_NAMES + (["beta_logit"] if args.fit_beta else [])
    jac, eigval, eigvec, factors, profile = _curvature(evaluate, loss_jit, theta_best, n_par, names)
    target = _targets(duration)
    fitted = exact_overshoots(theta_best, duration, args.window, args.fit_beta)
    default = exact_overshoots(np.asarray(theta0), duration, args.window, args.fit_beta)
    plant, beta = theta_to_plant(theta_best, args.fit_beta)
    rel = lambda pred: np.where(np.isnan(target), np.nan, (pred - target))  # noqa: E731
    rms = lambda pred: float(np.sqrt(np.nanmean((pred - target) ** 2)))  # noqa: E731
    claim_list = [] if args.quick else [
        {"claim": c, "holds": h, "evidence": e} for c, h, e in claims(run_cases(beta, 1e-3, 60.0, False, plant))
    ]
    result = {
        "fitted": {"link_masses": plant.link_masses.tolist(), "motor_inertias": plant.motor_inertias.tolist(),
                   "beta": beta, "overshoot_window": args.window},
        "cases": [f"{c}, k = {k:.0f}" for c, k in FIT_CASES],
        "paper": target.tolist(), "fitted_overshoots": fitted.tolist(), "default_overshoots": default.tolist(),
        "residual_fitted": rel(fitted).tolist(), "residual_default": rel(default).tolist(),
        "rms_residual_fitted": rms(fitted), "rms_residual_default": rms(default),
        "gauss_newton": {"parameters": names, "eigenvalues": eigval.tolist(), "eigenvectors": eigvec.tolist(),
                         "sensitivity": np.linalg.norm(jac[:, :n_par], axis=0).tolist(),
                         "note": "J^T J of the residuals (cm) w.r.t. log-parameters; small eigenvalues "
                                 "are poorly determined directions"},
        "profiles": {"factors": factors, "loss": profile},
        "claims_at_fit": claim_list, "history": history, "seconds": time.perf_counter() - t0,
        "quick": args.quick, "versions": versions(),
    }
    write_json_atomic(out / "calibration.json", jsonable(result))
    _write_report(out / "calibration.md", result)
    _plot(out / "calibration.png", result)
    log(f"done in {result['seconds']:.0f} s -> {out}")
    return result


def _residuals_and_jacobian(residuals):
    """``theta -> (residuals, Jacobian)``: one compiled program for the Adam steps and the curvature.

    Forward mode: five parameters are five tangents through the closed loop, about what one
    reverse-mode gradient costs, and the Gauss–Newton gradient ``2 Jᵀ r`` is the loss's gradient.
    """
    import jax

    def with_value(theta):
        r = residuals(theta)
        return r, r

    jacobian = jax.jit(jax.jacfwd(with_value, has_aux=True))

    def evaluate(theta):
        jac, r = jacobian(theta)
        return r, jac

    return evaluate


def _optimiser(evaluate, args: argparse.Namespace):
    """The start, the clipped Adam step within the bounds (``(theta, state) -> (theta, state, loss)``), its state."""
    import jax
    import jax.numpy as jnp
    import optax

    beta0 = float(np.log(args.beta / (1 - args.beta))) if args.fit_beta else args.beta
    theta0 = jnp.array([0.0, 0.0, np.log(0.1), np.log(0.1), beta0])
    # Bounds: masses 0.05–50 kg; motor inertias above the DSAC K_v stability limit.
    lower = jnp.array([np.log(0.05), np.log(0.05), np.log(0.07), np.log(0.07), -6.0 if args.fit_beta else beta0])
    upper = jnp.array([np.log(50.0), np.log(50.0), np.log(10.0), np.log(10.0), 6.0 if args.fit_beta else beta0])
    free = jnp.array([1.0, 1.0, 1.0, 1.0, 1.0 if args.fit_beta else 0.0])
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(args.lr))

    @jax.jit
    def update(theta, state, r, jac):
        grad = 2.0 * jac.T @ r  # the gradient of Σ r²
        updates, state = tx.update(grad * free, state, theta)
        return jnp.clip(theta + updates, lower, upper), state, jnp.sum(r**2)

    def step(theta, state):
        return update(theta, state, *evaluate(theta))

    return theta0, step, tx.init(theta0)


def _descend(step, loss_jit, theta0, state, iterations: int, fit_beta: bool):
    """``iterations`` clipped Adam steps; the best parameters seen (the final point included) and the history."""
    theta = theta0
    history, best = [], (np.inf, np.asarray(theta0))
    log(f"calibrating {'masses, inertias and beta' if fit_beta else 'masses and inertias'}: {iterations} steps")
    for i in range(iterations):
        new_theta, state, value = step(theta, state)
        value = float(value)
        history.append({"iteration": i, "loss": value, "theta": np.asarray(theta).tolist()})
        if np.isfinite(value) and value < best[0]:
            best = (value, np.asarray(theta))
        theta = new_theta
        print(f"\r  step {i + 1}/{iterations} loss {value:.5f} best {best[0]:.5f}", end="", file=sys.stderr)
    print(file=sys.stderr)
    final = float(loss_jit(theta))
    if np.isfinite(final) and final < best[0]:
        best = (final, np.asarray(theta))
    return best[1], history


def _curvature(evaluate, loss_jit, theta_best, n_par: int, names: list[str]):
    """The Gauss–Newton curvature of the residuals at the fit and the loss along each mass and inertia."""
    import jax.numpy as jnp

    theta_best = jnp.asarray(theta_best)
    r, jac = evaluate(theta_best)
    jac = np.asarray(jac)
    jtj = jac[:, :n_par].T @ jac[:, :n_par]
    eigval, eigvec = np.linalg.eigh(jtj)
    factors = [0.5, 0.7, 1.0, 1.4, 2.0]
    at_fit = float(np.sum(np.asarray(r) ** 2))  # factor 1 of every profile
    profile = {name: [at_fit if f == 1.0 else float(loss_jit(theta_best.at[j].add(np.log(f)))) for f in factors]
               for j, name in enumerate(names[:4])}
    return jac, eigval, eigvec, factors, profile


def _write_report(path: Path, r: dict[str, Any]) -> None:
    f = r["fitted"]
    lines = ["# Calibration of the unpublished arm parameters", "",
             f"Fitted: link masses {np.round(f['link_masses'], 3).tolist()} kg, motor inertias "
             f"{np.round(f['motor_inertias'], 4).tolist()} kg·m², β = {f['beta']:.3f} "
             f"(SPEC defaults: 1, 1 kg; 0.1, 0.1 kg·m²; β = 0).", "",
             "| case | paper (m) | SPEC defaults (m) | fitted (m) |", "|---|---|---|---|"]
    for case, p, d, fi in zip(r["cases"], r["paper"], r["default_overshoots"], r["fitted_overshoots"], strict=True):
        fmt = lambda v: ", ".join("—" if not np.isfinite(x) else f"{x:.3f}" for x in v)  # noqa: E731
        lines.append(f"| {case} | {fmt(p)} | {fmt(d)} | {fmt(fi)} |")
    lines += ["", f"RMS residual: SPEC defaults {r['rms_residual_default'] * 1e3:.1f} mm, fitted "
              f"{r['rms_residual_fitted'] * 1e3:.1f} mm.", "",
              "Gauss-Newton curvature (log-parameters): eigenvalues "
              + ", ".join(f"{v:.3g}" for v in r["gauss_newton"]["eigenvalues"])
              + "; sensitivities " + ", ".join(f"{n} {s:.3g}" for n, s in zip(
                  r["gauss_newton"]["parameters"], r["gauss_newton"]["sensitivity"], strict=True)), ""]
    if r["claims_at_fit"]:
        lines += ["Qualitative claims at the fitted plant (β as fitted):", ""]
        lines += [f"- **{'holds' if c['holds'] else 'does NOT hold'}**: {c['claim']} — {c['evidence']}"
                  for c in r["claims_at_fit"]]
    path.write_text("\n".join(lines) + "\n")


def _plot(path: Path, r: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    axes[0].semilogy([h["loss"] for h in r["history"]])
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("Σ residual² [cm²]")
    for name, values in r["profiles"]["loss"].items():
        axes[1].plot(r["profiles"]["factors"], values, "o-", label=name)
    axes[1].set_xscale("log")
    axes[1].set_xlabel("factor on the fitted value")
    axes[1].set_ylabel("loss")
    axes[1].set_title("1-D profiles")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    return run_cli("fjsac-calibrate", build_parser(), run, argv, show="calibration.md")


if __name__ == "__main__":
    raise SystemExit(main())
