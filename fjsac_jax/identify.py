"""Identify the arm from a logged closed-loop run: output-error Levenberg–Marquardt through the simulator.

The logged run is replayed in closed loop (the same gains, path and reference
model): the simulator's columns at the log's times minus the measured ones,
each divided by its column's noise level, form the residual ``r(θ)``. Its
Jacobian comes from JAX in forward mode (one tangent per fitted parameter, all
in one pass through the 60 000-step scan; reverse mode would need a pass per
residual entry), so each Gauss–Newton step costs a few simulations where a
black-box fit needs hundreds.

The fit is multimodal over a long closed-loop run (the adaptive gains make the
output depend on the plant through the whole history), so it starts on the
first seconds of the log and grows the window to the whole run, each stage
warm-started from the last (:data:`WINDOWS`). Every stage runs the full
simulation with the samples beyond the window weighted 0, so one compiled
program serves all of them. The noise level of each column is re-estimated
from the residuals after each stage; the standard errors are cluster-robust over
blocks of the log (:func:`cluster_covariance`), with ``(JᵀJ)⁻¹ s²`` reported
beside them.

The replay runs the loop the log states (a :class:`~fjsac_jax.LoopSpec`) but without its
noise and disturbances, so it is consistent only for a log from a loop without
them; :mod:`fjsac_jax.shooting` is the fit for a real loop's log.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .config import SimConfig
from .dynamics import inverse_kinematics, jacobian, mass_matrix, plant_derivative
from .gains import Gains
from .logs import LOG_COLUMNS, RunLog
from .loop import LoopSpec, loop_settings
from .named import (
    PARAMETERS,
    base_values,
    check_names,
    from_internal,
    internal_lower,
    internal_slope,
    physical_bounds,
    sets_losses,
    to_internal,
    undetermined,
    with_values,
)
from .params import PlantParams, validate_plant
from .reference_model import reference_from_config
from .simulate import prepare, rollout
from .system import System, static_config
from .trajectory import Trajectory, desired_state

#: What ``--fit`` can name: what it is and its unit in the results (:data:`fjsac_jax.named.PARAMETERS`).
FIT_PARAMETERS = {name: (p.what, p.unit) for name, p in PARAMETERS.items()}
#: Parameters fitted on the growing windows; the others (inertia and mass factors, the §1b losses) join on the
#: whole log.
PRIMARY = ("k", "k1", "k2", "payload")
#: Whole-log stages repeated at most this many times with re-estimated noise levels.
MAX_REWEIGHTINGS = 3
#: The fit's windows [s]: it starts on the first seconds of the log and grows to the whole run.
WINDOWS = (3.0, 6.0, 12.0, 24.0, 48.0)
#: Blocks of the log [s] that the replay's standard errors take as independent.
BLOCK_S = 4.0
#: Blocks of the log [s] that the motors' friction estimate takes as independent: a few times the 0.3 s
#: smoothing of its signals (its default), the residual's correlation length. Longer blocks are fewer
#: clusters and their errors came out low (joint 2's over twenty disturbed logs: 0.68 of the estimates'
#: spread with 4 s blocks, 0.84 with 1 s; ``docs/transmission.md``).
FRICTION_BLOCK_S = 1.0
#: The motors' friction is read where the path's motor rate stays above this over the smoothing
#: window [rad/s]: at a reversal the loop's noise and disturbance make the rate dither faster than
#: a 100 Hz log shows, and the logged sign there overstates the friction's swing (a 1–2 % low
#: estimate on a disturbed loop; ``docs/transmission.md``).
REVERSAL_RATE = 0.05
#: A parameter whose standard error exceeds this fraction of its value (or of 1 kg for the payload) is
#: reported as not determined by the log.
UNDETERMINED = 1.0


def check_fit_names(names: list[str]) -> list[str]:
    """The ``--fit`` names, checked.

    Raises:
        ValueError: for an unknown name, a repeated one or two that set the same plant entry.
    """
    if not names:
        raise ValueError(f"--fit needs at least one of {', '.join(FIT_PARAMETERS)}")
    return check_names(names, "--fit")


def start_values(base: PlantParams, names: list[str]) -> np.ndarray:
    """The starting plant's value of each fitted parameter, in result units."""
    return base_values(base, names)


def plant_with(base: PlantParams, names: list[str], values) -> PlantParams:
    """``base`` with the fitted parameters set to ``values`` (result units; traced values allowed)."""
    return with_values(base, names, values)


class Replay(NamedTuple):
    """The logged run as the fit sees it."""

    columns: list[str]  # measured columns, in LOG_COLUMNS order
    measured: np.ndarray  # (N, C)
    t: np.ndarray  # (N,)
    lower: np.ndarray  # (N,) int: the simulator row at or before each sample
    weight: np.ndarray  # (N,) interpolation weight of the next row


def make_replay(log: RunLog, dt: float) -> Replay:
    """Sample indices and interpolation weights of the log's times on the simulator's rows.

    The log's first sample sits at ``log.start`` on the run (and the desired path).
    """
    pos = (log.t + log.start) / dt
    lower = np.floor(pos + 1e-9).astype(np.int64)
    weight = np.clip(pos - lower, 0.0, 1.0)
    weight[weight < 1e-9] = 0.0
    columns = [c for c in LOG_COLUMNS if c in log.columns]
    return Replay(columns, np.stack([log.columns[c] for c in columns], axis=1), log.t, lower, weight)


def simulated_columns(rollout_, replay: Replay) -> jax.Array:
    """The simulator's values of the logged columns at the log's times, (N, C)."""
    table = {"x": rollout_.y[:, 0], "y": rollout_.y[:, 1], "q1": rollout_.q[:, 0], "q2": rollout_.q[:, 1],
             "qm1": rollout_.q_m[:, 0], "qm2": rollout_.q_m[:, 1], "tau1": rollout_.tau[:, 0],
             "tau2": rollout_.tau[:, 1]}
    rows = jnp.stack([table[c] for c in replay.columns], axis=1)
    last = rows.shape[0] - 1
    lo = np.minimum(replay.lower, last)
    hi = np.minimum(replay.lower + 1, last)
    w = replay.weight[:, None]
    return rows[lo] * (1.0 - w) + rows[hi] * w


@dataclasses.dataclass
class Problem:
    """The fit: jitted simulated columns and their forward-mode Jacobian in the fit's coordinates."""

    names: list[str]
    base: PlantParams
    replay: Replay
    columns: Callable  # u -> ((N, C) simulated, diverged)
    jacobian: Callable  # u -> ((N, C) simulated, (N, C, P) d/du, diverged)
    batch_columns: Callable  # (B, P) u -> ((B, N, C), (B,) diverged), for black-box methods


class LoggedRun(NamedTuple):
    """The run a log came from: the log, and what drove the arm while it was written.

    Attributes:
        log: the log.
        gains, controller: the controller that ran (``"DSAC"`` or ``"DMSAC"``).
        trajectory: the path it followed; beta: its reference feed-in.
        loop: the loop it ran in (its control period, delay and torque limits).
        dt: the replay's integration step [s].
    """

    log: RunLog
    gains: Gains
    controller: str
    trajectory: Trajectory
    beta: float = 0.0
    loop: LoopSpec = LoopSpec()
    dt: float = 1e-3


def make_problem(base: PlantParams, names: list[str], run: LoggedRun) -> Problem:
    """The output-error problem of ``run``'s log replayed in closed loop, ``names`` free.

    The replay runs the loop the arm ran (``run.loop``: the control period, the delay, the
    torque limits), without noise or disturbances, from rest at t = 0; the log's samples
    sit at ``log.start`` on.

    Raises:
        ValueError: for bad names or inputs (as :func:`fjsac_jax.simulate`).
    """
    names, base, replay, replayed = _replayed(base, names, run)

    def columns(u):
        return replayed(u, None)

    return Problem(names, base, replay, jax.jit(columns), jax.jit(_forward_jacobian(columns)),
                   jax.jit(jax.vmap(columns)))


def replay_at_delays(base: PlantParams, names: list[str], run: LoggedRun,
                     most: int) -> tuple[Replay, Callable]:
    """The replay of :func:`make_problem` for every delay up to ``most`` periods in one program.

    Returns:
        ``(replay, columns)``: the log's samples, and the jitted ``(u, delay) -> ((N, C) simulated,
        diverged)`` with the loop's delay ``delay`` (a value, 0…``most``) in place of ``run``'s.
    """
    _, _, replay, replayed = _replayed(base, names, run._replace(loop=run.loop.replace(delay=most)))
    return replay, jax.jit(replayed)


def _replayed(base: PlantParams, names: list[str], run: LoggedRun):
    """The checked names and base plant, the log's replay, and ``(u, delay) -> (simulated columns, diverged)``."""
    names = check_fit_names(names)
    base = validate_plant(base)
    log, loop, dt = run.log, run.loop, run.dt
    steps = int(math.floor((log.start + log.t[-1]) / dt + 1e-9)) + 2  # rows up to and past the last sample
    # The replay is the stated loop without its noise: the logged torques carry the run's own draws.
    replay_loop = loop.replace(hold_command=False, settings=loop_settings(torque_limit=loop.settings.torque_limit))
    config, settings, realistic = replay_loop.resolve(SimConfig(dt=dt, duration=steps * dt, controller=run.controller,
                                                                beta=run.beta))
    base, gains, trajectory, reference = prepare(base, run.gains, config, run.trajectory,
                                                 reference_from_config(config))
    static = static_config(config, realistic=realistic, plant=None if sets_losses(names) else base)
    replay = make_replay(log, dt)

    def replayed(u, delay):
        plant = plant_with(base, names, from_internal(names, u))
        r = rollout(System(plant, gains, reference, trajectory, config.dt, config.divergence_bound, settings,
                           delay), static)
        return simulated_columns(r, replay), r.diverged

    return names, base, replay, replayed


def _forward_jacobian(columns: Callable) -> Callable:
    """``u -> (columns(u), ∂columns/∂u, diverged)`` in one forward-mode pass (vmapped tangents)."""

    def value_and_jacobian(u):
        def push(direction):
            return jax.jvp(lambda v: columns(v)[0], (u,), (direction,))

        values, tangents = jax.vmap(push, out_axes=(None, -1))(jnp.eye(u.shape[0], dtype=u.dtype))
        return values, tangents, columns(u)[1]

    return value_and_jacobian


class FitResult(NamedTuple):
    """The outcome of :func:`fit`."""

    values: np.ndarray  # (P,) estimates in result units
    std_errors: np.ndarray  # (P,) standard errors, same units
    correlation: np.ndarray  # (P, P)
    noise: dict[str, float]  # estimated noise level per column (its unit)
    residual_rms: dict[str, float]  # RMS residual per column at the solution
    iterations: int  # Jacobian evaluations
    stages: list[dict[str, Any]]  # per window: its end, values, cost, iterations
    undetermined: list[str]  # parameters the log does not pin down
    condition: float  # condition number of JᵀJ at the solution
    seconds: float
    white_std_errors: np.ndarray | None = None  # (P,) what (JᵀJ)⁻¹ s² would say (white residuals)


def fit(problem: Problem, start: np.ndarray, *, windows: tuple[float, ...] = WINDOWS, max_iterations: int = 12,
        tolerance: float = 1e-8, progress: Callable[[str], None] | None = None) -> FitResult:
    """Levenberg–Marquardt on the windowed, noise-weighted output error, from ``start`` (result units).

    Each window stage iterates until the relative cost change falls under ``tolerance``
    or ``max_iterations`` steps; the last stage is the whole log.
    """
    t0 = time.perf_counter()
    names, replay = problem.names, problem.replay
    u = to_internal(names, start)
    noise = _initial_noise(replay)
    ends = [w for w in windows if w < replay.t[-1]] + [math.inf]
    primary = np.array([n in PRIMARY for n in names])
    # The secondary parameters (inertia and mass factors) wait for the primary ones to settle: a
    # stage of their own on the whole log after the growing windows, unless nothing primary is fitted.
    plan = [(end, primary) for end in ends] if primary.any() and not primary.all() else [(end, None) for end in ends]
    if plan[0][1] is not None:
        plan.append((math.inf, None))
    stages, evaluations = [], 0
    lower_u = internal_lower(names)
    reweightings = 0
    while plan:
        end, free = plan.pop(0)
        free = np.ones(len(names), bool) if free is None else free
        mask = (replay.t <= end).astype(float)[:, None]
        u, sim, jac, used = _lm_stage(problem, u, noise, mask, free, lower_u, max_iterations, tolerance)
        evaluations += used
        used_noise, noise = noise, _estimate_noise(sim, replay, mask)
        if not plan and reweightings < MAX_REWEIGHTINGS and np.max(np.abs(np.log(noise / used_noise))) > 0.1:
            # The whole-log stage ran with noise levels more than 10 % off the ones its residuals show:
            # again with these, so the estimate is the weighted least-squares one its standard errors assume.
            plan.append((math.inf, None))
            reweightings += 1
        cost = _cost(sim, replay, noise, mask)
        values = np.asarray(from_internal(names, u))
        stages.append({"window_end_s": None if math.isinf(end) else end, "values": values.tolist(),
                       "fitted": [n for n, f in zip(names, free, strict=True) if f],
                       "cost": cost, "evaluations": evaluations})
        if progress is not None:
            shown = ", ".join(f"{n} {v:.5g}" for n, v in zip(names, values, strict=True))
            which = "" if free.all() else f" ({', '.join(n for n, f in zip(names, free, strict=True) if f)})"
            progress(f"window {'whole log' if math.isinf(end) else f'{end:g} s'}{which}: {shown}")
    values, se, corr, cond, undetermined, white_se = _fit_errors(names, u, sim, jac, replay, noise)
    res = sim - replay.measured
    return FitResult(values, se, corr, {c: float(v) for c, v in zip(replay.columns, noise, strict=True)},
                     {c: float(np.sqrt(np.mean(res[:, i] ** 2))) for i, c in enumerate(replay.columns)},
                     evaluations, stages, undetermined, cond, time.perf_counter() - t0, white_se)


def _lm_stage(problem: Problem, u, noise, mask, free, lower_u, max_iterations: int, tolerance: float):
    """One Levenberg–Marquardt stage over the rows ``mask`` keeps, moving the ``free`` parameters.

    Returns ``(u, sim, jac, evaluations)``.

    Raises:
        ValueError: when the stage's starting replay diverges.
    """
    replay, names = problem.replay, problem.names
    lam = 1e-3
    sim, jac, diverged = _host(problem.jacobian(u))
    evaluations = 1
    if diverged:
        raise ValueError("the starting plant's replay diverges: start closer (--plant) or check the log")
    cost = _cost(sim, replay, noise, mask)
    for _ in range(max_iterations):
        r = ((sim - replay.measured) / noise * mask).reshape(-1)
        jw = (jac / noise[None, :, None] * mask[..., None]).reshape(-1, len(names))
        jtj, jtr = jw.T @ jw, jw.T @ r
        improved = False
        while lam < 1e12:
            step = np.zeros(len(names))
            sub = jtj[np.ix_(free, free)]
            step[free] = np.linalg.solve(sub + lam * np.diag(np.diag(sub) + 1e-12), -jtr[free])
            trial = np.maximum(u + step, lower_u)
            sim_t, jac_t, div_t = _host(problem.jacobian(trial))
            evaluations += 1
            cost_t = math.inf if div_t else _cost(sim_t, replay, noise, mask)
            if cost_t < cost:
                rel = (cost - cost_t) / max(cost, 1e-300)
                u, sim, jac, cost, lam, improved = trial, sim_t, jac_t, cost_t, max(lam / 5.0, 1e-9), True
                break
            lam *= 8.0
        if not improved or rel < tolerance:
            break
    return u, sim, jac, evaluations


def _fit_errors(names, u, sim, jac, replay, noise):
    """Values, standard errors (the larger of cluster-robust and white), correlations, condition, undetermined."""
    r = ((sim - replay.measured) / noise).reshape(-1)
    jw = (jac / noise[None, :, None]).reshape(-1, len(names))
    jtj = jw.T @ jw
    dof = max(r.size - len(names), 1)
    scale = float(r @ r) / dof  # ≈ 1 when the noise levels are right
    white_u = np.linalg.pinv(jtj) * scale
    # Blocks of BLOCK_S seconds of the log as the clusters of a cluster-robust covariance: it holds when the
    # residuals are coloured (a loop that ran with noise leaves residuals the replay cannot remove).
    block = np.repeat(np.floor(replay.t / BLOCK_S).astype(int), len(replay.columns))
    groups = [np.flatnonzero(block == b) for b in np.unique(block)]
    cov_u = cluster_covariance([jw[g] for g in groups], [r[g] for g in groups]) if len(groups) > 2 else white_u
    values = np.asarray(from_internal(names, u))
    # Chain rule to result units: d value / d u is the value itself for the log-fitted ones.
    grad = internal_slope(names, values)
    cov = cov_u * np.outer(grad, grad)
    white_se = np.sqrt(np.maximum(np.diag(white_u), 0.0)) * np.abs(grad)
    # The larger of the two: a cluster-robust estimate over a few blocks is itself uncertain; white noise's
    # is the floor.
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se = np.maximum(sd, white_se)
    corr = cov / np.maximum(np.outer(sd, sd), 1e-300)
    cond = float(np.linalg.cond(jtj))
    loose = undetermined(names, values, se, UNDETERMINED)
    if cond > 1e12:
        loose = sorted(set(loose) | set(names[i] for i in np.flatnonzero(np.abs(np.linalg.eigh(jtj)[1][:, 0]) > 0.5)))
    return values, se, corr, cond, loose, white_se


def cluster_covariance(jacobians: list[np.ndarray], residuals: list[np.ndarray]) -> np.ndarray:
    """The cluster-robust covariance of a least-squares estimate, with the bias-reduced ("CR2") correction.

    For clusters g with Jacobian ``A_g`` (K_g, P) and residual ``r_g`` (K_g,) at the
    solution: ``H = Σ A_gᵀ A_g`` and ``H⁻¹ (Σ s_g s_gᵀ) H⁻¹`` with the scores
    ``s_g = A_gᵀ (I − P_g)^(−1/2) r_g``, ``P_g = A_g H⁻¹ A_gᵀ`` the cluster's leverage
    (Bell and McCaffrey). Unlike ``(JᵀJ)⁻¹ s²`` it needs neither white residuals nor
    the right noise levels, only clusters that are nearly independent. The correction
    undoes most of the plain sandwich's downward bias, which is large when a few clusters
    carry much of the information (a cluster fits its own noise); the stronger
    jackknife correction ``(I − P_g)⁻¹`` was measured too wide with ten clusters.
    """
    h_inv = np.linalg.pinv(sum(a.T @ a for a in jacobians))
    scores = []
    for a, r in zip(jacobians, residuals, strict=True):
        q, upper = np.linalg.qr(a)
        lam, vec = np.linalg.eigh(upper @ h_inv @ upper.T)  # the nonzero eigenvalues of P_g
        u = q @ vec
        scale = 1.0 / np.sqrt(np.clip(1.0 - lam, 1e-6, None)) - 1.0
        scores.append(a.T @ (r + u @ (scale * (u.T @ r))))
    scores = np.stack(scores)
    return h_inv @ (scores.T @ scores) @ h_inv


class EquationErrorStart(NamedTuple):
    """The linear-in-parameters estimate that starts the output-error fit."""

    values: np.ndarray  # (P,) in result units (the starting plant's where it could not be formed)
    used: bool  # False when the log lacks what it needs (then ``values`` is the start)
    reason: str  # why it was not used, or the smoothing it used
    seconds: float


def savitzky_golay(h: float, half: int, order: int = 3) -> np.ndarray:
    """Rows: the centre-point value, first and second derivative of a local polynomial fit.

    Over ``2 half + 1`` samples ``h`` apart; apply a row with ``np.correlate(signal, row, "valid")``.
    """
    offsets = np.arange(-half, half + 1) * h
    vander = np.vander(offsets, order + 1, increasing=True)  # columns 1, t, t², t³
    coefficients = np.linalg.pinv(vander)  # (order + 1, 2 half + 1): polynomial coefficients
    return np.stack([coefficients[0], coefficients[1], 2.0 * coefficients[2]])


def equation_error_start(base: PlantParams, names: list[str], log: RunLog, start: np.ndarray,
                         smoothing_s: float = 0.3) -> EquationErrorStart:
    """A first estimate from the equations of motion (SPEC §1, §1b) with the measured signals in them.

    ``M(q) q̈ + C(q, q̇) q̇ + B_l q̇ + τ_s = 0`` and ``J_m q̈_m − τ_s + B_m q̇_m + F_c tanh(q̇_m / v_s) = τ``
    (``τ_s = k δ + k3 δ³ + D δ̇``) are affine in every fittable parameter, so with q (the logged link angles, or the
    inverse kinematics of x, y), q_m and τ smoothed and differentiated by a local cubic
    fit over ``smoothing_s``, a weighted linear least-squares fit gives all of them at
    once, without any simulation and without a start to be trapped by. It is biased
    (noise and smoothing enter the regressors), so it only starts the output-error fit.
    Needs uniform sampling and the columns q (or x, y), q_m and τ; otherwise returns ``start``.
    """
    t0 = time.perf_counter()
    signals, how = _smoothed_signals(base, log, smoothing_s)
    if signals is None:
        return EquationErrorStart(start, False, how, 0.0)

    def residual(values):
        plant = plant_with(base, names, values)

        def one(q_, qd_, qdd_, qm_, qmd_, qmdd_, tau_):
            # The model's own accelerations (every term of plant_derivative), turned back into forces:
            # M (q̈ − q̈_model) = M q̈ + C q̇ + B_l q̇ + τ_s, J_m (q̈_m − q̈_m,model) = J_m q̈_m − τ_s + friction − τ.
            model = plant_derivative(plant, jnp.concatenate([q_, qd_, qm_, qmd_]), tau_)
            link = mass_matrix(plant, q_) @ (qdd_ - model[2:4])
            motor = plant.motor_inertias * (qmdd_ - model[6:8])
            return jnp.concatenate([link, motor])

        return jax.vmap(one)(*(jnp.asarray(a) for a in signals))

    v0 = jnp.asarray(start, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    # Jitted: run op by op, the residual and its Jacobian compiled some hundred small programs.
    r0 = np.asarray(jax.jit(residual)(v0), np.float64)  # (N, 4); affine in the values, so one Jacobian is exact
    jac = np.asarray(jax.jit(jax.jacfwd(residual))(v0), np.float64)  # (N, 4, P)
    scale = np.where(np.abs(start) > 0, np.abs(start), 1.0)
    weight = np.ones(4)
    values = np.asarray(start, float)
    for _ in range(3):  # weights re-estimated from each equation's residual
        a = (jac * weight[None, :, None] * scale[None, None, :]).reshape(-1, len(names))
        b = -(r0 * weight[None, :]).reshape(-1)
        delta, *_ = np.linalg.lstsq(a, b, rcond=1e-10)
        values = np.asarray(start, float) + delta * scale
        res = r0 + np.einsum("nep,p->ne", jac, values - start)
        weight = 1.0 / np.maximum(np.sqrt(np.mean(res**2, axis=0)), 1e-12)
    # Physical values only: positive (a twentieth to twenty times the start), the payload >= 0.
    values = np.clip(values, *physical_bounds(names, start))
    return EquationErrorStart(values, True, how, time.perf_counter() - t0)


class FrictionEstimate(NamedTuple):
    """The motors' Coulomb friction per joint by instrumental variables (:func:`motor_friction_iv`)."""

    values: np.ndarray  # (2,) F_c [N·m]
    std_errors: np.ndarray  # (2,) cluster-robust
    instrument_correlation: np.ndarray  # (2,) z·r / (|z| |r|) of the instrument and the regressor (no intercept)
    seconds: float


def motor_friction_iv(plant: PlantParams, log: RunLog, trajectory: Trajectory, smoothing_s: float = 0.3,
                      sign_window_s: float = 0.05, reversal_rate: float = REVERSAL_RATE) -> FrictionEstimate | None:
    """Each motor's Coulomb friction F_c from the motor equation, with the desired path as the instrument.

    The motor side of SPEC §1b, ``J_m q̈_m − τ − τ_s = −F_c tanh(q̇_m / v_s) − B_m q̇_m + d``, is linear in F_c
    once the link side is known (``plant``: its stiffnesses, stiffening and damping as fitted). ``d`` is
    whatever torque the log does not hold, a disturbance at the motors above all; the loop's feedback
    puts it into the motor's rate, so least squares on ``tanh(q̇_m / v_s)`` takes it for friction. The
    instrument ``tanh(q̇_d / v_s)``, the motor rate the desired path asks for (its joint rates by the
    inverse kinematics), follows the regressor's sign wherever the arm tracks the path and owes nothing
    to ``d``. The signals are the local cubic fit's of :func:`equation_error_start`; the regressor is
    the sign of a short-window rate (``sign_window_s``) put through the same smoothing as the equation's
    other terms, since a friction that flips sign at a reversal is smoothed by it too. The samples whose
    smoothing window holds a desired motor rate below ``reversal_rate`` (:data:`REVERSAL_RATE`) are left
    out: the path's own reversals, chosen by the instrument, not by the noisy rate. Standard errors are
    cluster-robust over :data:`FRICTION_BLOCK_S` blocks. Returns None where the log lacks what it needs (as
    :func:`equation_error_start`), where the path gives no instrument (a motor it does not move) or
    where the signals are not finite.
    """
    t0 = time.perf_counter()
    signals, _ = _smoothed_signals(plant, log, smoothing_s)
    if signals is None:
        return None
    q, qd, _, qm, qmd, qmdd, tau = signals
    h = float(np.median(np.diff(log.t)))
    half = (len(log.t) - q.shape[0]) // 2
    value_row = savitzky_golay(h, half)[0]
    rate_row = savitzky_golay(h, max(2, int(round(sign_window_s / (2.0 * h)))))[1]

    def smoothed(signal):  # the equation's smoothing, aligned with the smoothed signals
        return np.stack([np.correlate(signal[:, j], value_row, "valid") for j in range(2)], axis=1)

    no_coulomb = plant._replace(motor_coulomb=jnp.zeros(2))
    state = jnp.asarray(np.concatenate([q, qd, qm, qmd], axis=1))
    model = np.asarray(jax.jit(jax.vmap(lambda x, u: plant_derivative(no_coulomb, x, u)))(state, jnp.asarray(tau)))
    jm, v_s = np.asarray(plant.motor_inertias, float), np.asarray(plant.coulomb_velocity, float)
    force = jm * (qmdd - model[:, 6:8])  # −F_c tanh(q̇_m / v_s) + d
    q_m = np.stack([log.columns["qm1"], log.columns["qm2"]], axis=1)
    short_rate = np.stack([np.convolve(q_m[:, j], rate_row[::-1], "same") for j in range(2)], axis=1)
    regressor = smoothed(-np.tanh(short_rate / v_s))
    desired = np.asarray(_desired_motor_rates(plant, trajectory, log.start + np.asarray(log.t, float)))
    instrument = smoothed(-np.tanh(desired / v_s))
    if not (np.all(np.isfinite(instrument)) and np.all(np.isfinite(regressor)) and np.all(np.isfinite(force))):
        return None  # a path the arm cannot reach, or a log with gaps
    blocks = np.floor(np.asarray(log.t, float)[half:half + q.shape[0]] / FRICTION_BLOCK_S).astype(int)
    # The slowest desired rate over each smoothed sample's window (the windows of the 'valid' smoothing).
    slowest = np.lib.stride_tricks.sliding_window_view(np.abs(desired), len(value_row), axis=0).min(axis=-1)
    values, errors, corr = np.zeros(2), np.zeros(2), np.zeros(2)
    for j in range(2):
        keep = slowest[:, j] > reversal_rate
        z, r, y, block = instrument[keep, j], regressor[keep, j], force[keep, j], blocks[keep]
        cross, norms = float(z @ r), max(float(np.sqrt((z @ z) * (r @ r))), 1e-300)
        if abs(cross) <= 1e-9 * norms:
            return None  # the path asks this motor for no motion: nothing to tell friction from
        values[j] = float(z @ y) / cross
        e = y - values[j] * r
        scores = np.array([z[block == b] @ e[block == b] for b in np.unique(block)])
        errors[j] = float(np.sqrt(np.sum(scores**2)) / abs(cross))
        corr[j] = cross / norms
    return FrictionEstimate(values, errors, corr, time.perf_counter() - t0)


def _desired_motor_rates(plant: PlantParams, trajectory: Trajectory, t: np.ndarray) -> jax.Array:
    """The joint rates ``J(q_d)⁻¹ ẋ_d`` of the desired path at times ``t`` (elbow q2 < 0), (N, 2)."""
    path = jax.tree_util.tree_map(jnp.asarray, trajectory)

    def rate(time_):
        x_d, xd_d = desired_state(path, time_)
        return jnp.linalg.solve(jacobian(plant, inverse_kinematics(plant, x_d)), xd_d)

    return jax.jit(jax.vmap(rate))(jnp.asarray(t))


def _smoothed_signals(base: PlantParams, log: RunLog, smoothing_s: float):
    """``(q, q̇, q̈, q_m, q̇_m, q̈_m, τ)`` of the log by a local cubic fit, and how; ``(None, why not)`` if it cannot."""
    cols = log.columns
    if not all(c in cols for c in ("qm1", "qm2", "tau1", "tau2")) or not (
            all(c in cols for c in ("q1", "q2")) or all(c in cols for c in ("x", "y"))):
        return None, "needs qm1, qm2, tau1, tau2 and q1, q2 or x, y"
    steps = np.diff(log.t)
    h = float(np.median(steps))
    if not np.allclose(steps, h, rtol=1e-6, atol=1e-9):
        return None, "needs uniformly sampled times"
    half = max(3, int(round(smoothing_s / (2.0 * h))))
    if len(log.t) < 8 * half:
        return None, f"needs at least {8 * half} samples"
    if all(c in cols for c in ("q1", "q2")):
        q = np.stack([cols["q1"], cols["q2"]], axis=1)
    else:
        xy = np.stack([cols["x"], cols["y"]], axis=1)
        q = np.asarray(jax.jit(jax.vmap(lambda p: inverse_kinematics(base, p)))(jnp.asarray(xy)))
        q = np.unwrap(q, axis=0)
    q_m = np.stack([cols["qm1"], cols["qm2"]], axis=1)
    tau = np.stack([cols["tau1"], cols["tau2"]], axis=1)
    rows = savitzky_golay(h, half)

    def smooth(signal, which):
        return np.stack([np.correlate(signal[:, j], rows[which], "valid") for j in range(signal.shape[1])], axis=1)

    signals = (smooth(q, 0), smooth(q, 1), smooth(q, 2), smooth(q_m, 0), smooth(q_m, 1), smooth(q_m, 2),
               smooth(tau, 0))
    return signals, f"local cubic fit over {2 * half + 1} samples ({(2 * half) * h:g} s)"


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _cost(sim: np.ndarray, replay: Replay, noise: np.ndarray, mask: np.ndarray) -> float:
    return float(np.sum(((sim - replay.measured) / noise * mask) ** 2))


def _initial_noise(replay: Replay) -> np.ndarray:
    """A column's starting weight: a tenth of its spread (so no column dominates before the first estimate)."""
    spread = np.std(replay.measured, axis=0)
    return np.maximum(0.1 * spread, 1e-9)


def _estimate_noise(sim: np.ndarray, replay: Replay, mask: np.ndarray) -> np.ndarray:
    """Each column's noise level: the RMS of its residual inside the window (floored, to stay finite)."""
    inside = mask[:, 0] > 0
    res = (sim - replay.measured)[inside]
    rms = np.sqrt(np.mean(res**2, axis=0))
    return np.maximum(rms, 1e-6 * np.maximum(np.std(replay.measured, axis=0), 1e-9))
