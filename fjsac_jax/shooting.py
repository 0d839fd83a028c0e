"""Identify the plant from a log by multiple shooting on measured inputs (Bock's method, open loop).

A closed-loop replay (:mod:`fjsac_jax.identify`) runs the controller again
without the noise and disturbances the real loop had, so it cannot reproduce
the torques the real controller computed: its residual is correlated with the
input and the fit is biased. This fit leaves the controller out and simulates
a part of the arm under a signal the log measured:

* ``"link"`` (the default): the link side ``M(q) q̈ + C(q, q̇) q̇ + B_l q̇ + τ_s = 0``,
  ``τ_s = k δ + k3 δ³ + D δ̇`` (SPEC §1, §1b), driven by the logged motor angles (and their
  rates, from the same splines). Neither the motor torque nor a
  disturbance at the motors enters it, so whatever the loop did (its noise,
  its disturbances, its torque limits, its rate and delay) is in the input, and
  the output error is only the sensors' noise. It determines the stiffnesses,
  the payload, the link masses and the link-side losses (everything in M and τ_s, and B_l).
* ``"arm"``: all eight states driven by the logged torque, which the motor
  inertias and the motor's friction need. A disturbance torque at the motors is then unmodelled process
  noise and biases the fit (see ``docs/identification.md``).

The log is cut into short windows; each starts from a state of its own,
fitted with the plant parameters, so what happened before a window costs
nothing and the drift within one stays small. The problem
``min Σ_w Σ_i ‖(ŷ_w,i(θ, s_w) − y_w,i) / σ‖²`` over the plant parameters θ
and the window states s_w is solved by Levenberg–Marquardt with the window
states eliminated by their Schur complement; the Jacobian comes from JAX in
forward mode, every window at once (``vmap`` over windows of ``jacfwd``).

The standard errors come from the fit's own structure: the windows are nearly
independent, so the cluster-robust covariance ``H⁻¹ (Σ_w g_w g_wᵀ) H⁻¹``, with
``H`` the normal matrix of θ with the window states profiled out and ``g_w``
each window's leverage-corrected score
(:func:`fjsac_jax.identify.cluster_covariance`), holds when the residuals
within a window are coloured or their levels misjudged. Its floor is the
noise model's: white noise in the outputs plus, on the link side, the motor
encoders' noise that the logged angles carry into the drive (errors in
variables). That part runs through the same link dynamics as the
parameters' own effect, so the fit absorbs it into θ and the window states
and the residuals barely show it; it is computed at the solution by
linearising the predictions in the drive, over random draws of the noise
level the log's angles show (:func:`white_level`).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import inverse_kinematics, kinematic_terms, plant_derivative
from .identify import cluster_covariance, plant_with, savitzky_golay
from .logs import RunLog
from .named import (
    PARAMETERS,
    from_internal,
    internal_lower,
    internal_slope,
    physical_value,
    sets_losses,
    to_internal,
)
from .params import PlantParams, is_lossless, validate_plant

#: Window length [s]: several periods of the joint oscillations, short enough that a window's drift
#: (the motor angles' sensor noise integrated by the links) stays small (docs/identification.md).
WINDOW_S = 2.0
#: What each subsystem predicts, its state size and the side of the named parameters it determines
#: (:data:`fjsac_jax.named.PARAMETERS`; None: every one).
SUBSYSTEMS = {
    "link": (("x", "y", "q1", "q2"), 4, "link"),
    "arm": (("x", "y", "q1", "q2", "qm1", "qm2"), 8, None),
}
#: Random draws of the motor encoders' noise behind the link side's input-noise covariance (its
#: standard errors then carry about 1/√(2·64) ≈ 9 % of Monte-Carlo error of their own).
INPUT_PROBES = 64
#: Scale of the window-state unknowns (angles [rad], then rates [rad/s]) for a well-conditioned step.
STATE_SCALE = {"link": np.array([1e-3, 1e-3, 1e-2, 1e-2]),
               "arm": np.array([1e-3, 1e-3, 1e-2, 1e-2, 1e-3, 1e-3, 1e-2, 1e-2])}


class Windows(NamedTuple):
    """The log cut into G windows of S samples (the last padded; ``mask`` marks the real samples)."""

    subsystem: str  # "link" or "arm" (SUBSYSTEMS)
    columns: list[str]  # predicted columns, in the subsystem's order
    measured: np.ndarray  # (G, S, C)
    mask: np.ndarray  # (G, S) 1 for a real sample, 0 for padding
    drive: np.ndarray  # (G, S - 1, m, 3, d) the input at each step's RK4 stage times (t, mid, end): the motor
    # angles and rates (d = 4) for the link side, the torque (d = 2) for the arm
    start: np.ndarray  # (G, n) first guess of each window's state from the log (n = 4 or 8)
    t0: np.ndarray  # (G,) each window's first sample time [s]
    steps_per_sample: int  # m, integration steps between two samples
    sample_time: float = 0.0  # h, the log's sample interval [s]
    drive_noise: np.ndarray | None = None  # (2,) the link side's motor angles' noise σ [rad], from the log;
    # None for the arm (its logged torque's roughness is mostly the controller's own)


def check_subsystem(subsystem: str, names: list[str], columns=None) -> None:
    """Whether ``subsystem`` can fit ``names``, and (given ``columns``) from a log with those columns.

    Raises:
        ValueError: naming what is missing or which parameter the subsystem cannot determine.
    """
    if subsystem not in SUBSYSTEMS:
        raise ValueError(f"unknown subsystem {subsystem!r}; allowed: {', '.join(SUBSYSTEMS)}")
    if columns is not None:
        cols = set(columns)
        position = {"q1", "q2"} <= cols or {"x", "y"} <= cols
        if not ({"qm1", "qm2"} <= cols and position):
            raise ValueError("multiple shooting needs the motor angles qm1, qm2 and q1, q2 or x, y in the log")
        if subsystem == "arm" and not {"tau1", "tau2"} <= cols:
            raise ValueError("multiple shooting of the whole arm needs the logged torques tau1, tau2 (its input)")
    side = SUBSYSTEMS[subsystem][2]
    for name in names if side is not None else ():
        if PARAMETERS[name].side != side:
            raise ValueError(f"{name} does not enter the link-side equations; fit it on the whole arm "
                             "(it needs the logged torques)")


def make_windows(base: PlantParams, log: RunLog, dt: float, window_s: float = WINDOW_S,
                 subsystem: str = "link", hold: bool = False) -> Windows:
    """Cut ``log`` into windows, build each window's input and guess its starting state from the log.

    ``hold`` (the arm only): the logged torque was held between samples, as when the log
    samples every control instant; otherwise it is interpolated linearly (the controller
    changed it at instants the log does not show). The motor angles of the link side are
    interpolated by cubic Hermite splines through the samples.

    Raises:
        ValueError: when the log lacks a needed column, is not uniformly sampled on the
            step ``dt``, or is shorter than two windows.
    """
    check_subsystem(subsystem, [], log.columns)
    steps = np.diff(log.t)
    h = float(np.median(steps))
    m = int(round(h / dt))
    if m < 1 or not np.allclose(steps, m * dt, rtol=1e-6, atol=1e-9):
        raise ValueError(f"multiple shooting needs samples a whole number of steps dt = {dt:g} s apart, "
                         f"uniformly (got intervals of {steps.min():g} to {steps.max():g} s)")
    size = max(3, int(round(window_s / h)))
    n = len(log.t)
    if n < 2 * size:
        raise ValueError(f"the log ({log.t[-1]:g} s) is shorter than two windows of {window_s:g} s")
    cols = log.columns
    columns = [c for c in SUBSYSTEMS[subsystem][0] if c in cols]
    measured = np.stack([cols[c] for c in columns], axis=1)
    guess = _state_guess(base, log, h)
    drive_noise = None
    if subsystem == "link":
        motors = np.stack([cols["qm1"], cols["qm2"]], axis=1)
        drive = _hermite_stages(motors, m, h)
        guess = guess[:, :4]
        drive_noise = white_level(motors)
    else:
        drive = _torque_stages(np.stack([cols["tau1"], cols["tau2"]], axis=1), m, hold)
    count, rest = divmod(n, size)
    if rest >= size // 2:  # the samples past the last whole window: a padded window of their own
        pad = size - rest
        count += 1
        measured = np.concatenate([measured, np.repeat(measured[-1:], pad, axis=0)])
        guess = np.concatenate([guess, np.repeat(guess[-1:], pad, axis=0)])
    total = count * size
    mask = (np.arange(total) < n).astype(float)
    shape = (count, size)
    t0 = log.t[0] + h * size * np.arange(count)
    return Windows(subsystem, columns, measured[:total].reshape(shape + (-1,)), mask.reshape(shape),
                   _in_windows(drive, count, size), guess[:total][::size], t0, m, h, drive_noise)


def _in_windows(drive: np.ndarray, count: int, size: int) -> np.ndarray:
    """The (N − 1, ...) per-interval input cut into ``count`` windows of ``size`` samples (the last padded)."""
    total = count * size
    if len(drive) + 1 < total:
        drive = np.concatenate([drive, np.repeat(drive[-1:], total - len(drive) - 1, axis=0)])
    drive = np.concatenate([drive, drive[-1:]])[:total]  # one more interval than needed, dropped per window
    return drive.reshape((count, size) + drive.shape[1:])[:, : size - 1]


def white_level(signal: np.ndarray, order: int = 6) -> np.ndarray:
    """Each column's white-noise σ from its ``order``-th differences (an upper bound: the motion's roughness adds).

    A smooth signal's high differences vanish while white noise's grow as ``√C(2·order, order)``.
    """
    d = np.diff(np.asarray(signal, float), order, axis=0)
    return np.std(d, axis=0) / np.sqrt(math.comb(2 * order, order))


def _torque_stages(tau: np.ndarray, m: int, hold: bool) -> np.ndarray:
    """(N − 1, m, 3, 2): the torque at the stage times of each step between samples."""
    frac = (np.arange(m)[:, None] + np.array([0.0, 0.5, 1.0])[None]) / m  # (m, 3)
    if hold:
        frac = np.zeros_like(frac)
    return tau[:-1, None, None, :] + frac[None, :, :, None] * (tau[1:] - tau[:-1])[:, None, None, :]


def _hermite_stages(signal: np.ndarray, m: int, h: float = 1.0) -> np.ndarray:
    """(N − 1, m, 3, 4): a signal (2 columns) and its rate at the stage times of each step.

    On Catmull–Rom splines through its samples, ``h`` apart; the rate is the spline's own derivative.
    """
    padded = np.concatenate([2 * signal[:1] - signal[1:2], signal, 2 * signal[-1:] - signal[-2:-1]])
    p0, p1, p2, p3 = padded[:-3], padded[1:-2], padded[2:-1], padded[3:]
    s = ((np.arange(m)[:, None] + np.array([0.0, 0.5, 1.0])[None]) / m)[None, :, :, None]  # (1, m, 3, 1)

    def at(a):
        return a[:, None, None, :]

    m1, m2 = 0.5 * (at(p2) - at(p0)), 0.5 * (at(p3) - at(p1))
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    value = h00 * at(p1) + h10 * m1 + h01 * at(p2) + h11 * m2
    d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
    rate = (d00 * at(p1) + d10 * m1 + d01 * at(p2) + d11 * m2) / h
    return np.concatenate([value, rate], axis=-1)


def _state_guess(base: PlantParams, log: RunLog, h: float) -> np.ndarray:
    """(N, 8) link and motor angles and rates from the log, smoothed and differentiated by a local cubic fit."""
    cols = log.columns
    if "q1" in cols and "q2" in cols:
        q = np.stack([cols["q1"], cols["q2"]], axis=1)
    else:
        xy = jnp.asarray(np.stack([cols["x"], cols["y"]], axis=1))
        q = np.unwrap(np.asarray(jax.vmap(lambda p: inverse_kinematics(base, p))(xy)), axis=0)
    q_m = np.stack([cols["qm1"], cols["qm2"]], axis=1)
    half = max(2, int(round(0.05 / h)))
    rows = savitzky_golay(h, half)

    def smooth(signal, which):
        pad = np.pad(signal, ((half, half), (0, 0)), mode="edge")
        return np.stack([np.correlate(pad[:, j], rows[which], "valid") for j in range(2)], axis=1)

    return np.concatenate([smooth(q, 0), smooth(q, 1), smooth(q_m, 0), smooth(q_m, 1)], axis=1)


class ShootingProblem(NamedTuple):
    """The jitted pieces of the fit."""

    names: list[str]
    base: PlantParams
    windows: Windows
    predict: Callable  # (u (P,), delta (G, n)) -> (G, S, C) predicted columns
    jacobian: Callable  # (u, delta) -> (pred, d/du (G, S, C, P), d/ddelta (G, S, C, n))
    drive_tangent: Callable  # (u, delta, (B, *drive) input changes) -> (B, G, S, C) the predictions' changes


def make_shooting_problem(base: PlantParams, names: list[str], windows: Windows, dt: float,
                          program: list[str] | None = None) -> ShootingProblem:
    """The windows' predictions and their forward-mode Jacobian for this log.

    The compiled programs depend only on the parameters they take, the columns, the subsystem and
    the windows' shapes, so logs of one shape share them. ``program`` (a superset of ``names``):
    the programs take these parameters, those not in ``names`` held at ``base``'s values, so fits
    of different subsets of it (a term selection's) share one program, and each gives what a
    program of its own names would (a term held at 0 adds exact zeros).

    Raises:
        ValueError: for a parameter the subsystem does not determine, or ``names`` not in ``program``.
    """
    names = list(names)
    program = names if program is None else list(program)
    if not set(names) <= set(program):
        raise ValueError(f"the fitted parameters {names} are not all among the program's {program}")
    check_subsystem(windows.subsystem, program)
    base = validate_plant(base)
    static = (tuple(program), tuple(windows.columns), windows.subsystem,
              sets_losses(program) or not is_lossless(base))
    dtype = jnp.zeros(()).dtype
    data = (jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype), base), jnp.asarray(windows.start, dtype),
            jnp.asarray(windows.drive, dtype), jnp.asarray(dt, dtype))
    free = np.asarray([program.index(n) for n in names], int)
    others = [n for n in program if n not in names]
    held = np.zeros(len(program))
    held[[program.index(n) for n in others]] = to_internal(others, [physical_value(base, n) for n in others])
    whole = names == program

    def full(u):  # the program's parameters: the fitted ones from u, the rest at the base's values
        if whole:
            return u
        values = held.copy()
        values[free] = np.asarray(u, float)
        return values

    def predict(u, delta):
        return _predict(static, full(u), delta, *data)

    def jacobian(u, delta):
        value, du, dd = _jacobian(static, full(u), delta, *data)
        return value, (du if whole else np.asarray(du)[..., free]), dd

    def drive_tangent(u, delta, changes):
        return _drive_tangent(static, full(u), delta, *data, jnp.asarray(changes, dtype))

    return ShootingProblem(names, base, windows, predict, jacobian, drive_tangent)


def _window(static, u, delta, base, start, drive, dt):
    """One window's predicted columns (S, C) from its state offset ``delta`` under the plant ``u``."""
    names, columns, subsystem, losses = static
    dtype = start.dtype
    plant = plant_with(base, list(names), from_internal(list(names), u))
    x0 = start + jnp.asarray(STATE_SCALE[subsystem], dtype) * delta

    def derivative(x, given):
        if subsystem == "link":  # the link rows with the motor angles and rates given (no torque in them)
            full = jnp.concatenate([x[0:2], x[2:4], given[0:2], given[2:4]])
            return plant_derivative(plant, full, jnp.zeros(2, dtype), losses)[:4]
        return plant_derivative(plant, x, given, losses)

    def integrate(x, stages):  # one RK4 step, the input at its stage times (start, middle, end)
        k1 = derivative(x, stages[0])
        k2 = derivative(x + 0.5 * dt * k1, stages[1])
        k3 = derivative(x + 0.5 * dt * k2, stages[1])
        k4 = derivative(x + dt * k3, stages[2])
        return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), None

    def interval(x, stages):
        x, _ = jax.lax.scan(integrate, x, stages)
        return x, x

    _, states = jax.lax.scan(interval, x0, drive)
    states = jnp.concatenate([x0[None], states])  # (S, n)
    return jax.vmap(lambda s: _outputs(plant, s, columns))(states)


@functools.partial(jax.jit, static_argnums=0)
def _predict(static, u, delta, base, start, drive, dt):
    return jax.vmap(_window, in_axes=(None, None, 0, None, 0, 0, None))(static, u, delta, base, start, drive, dt)


@functools.partial(jax.jit, static_argnums=0)
def _jacobian(static, u, delta, base, start, drive, dt):
    def per_window(d, s, dr):
        value = _window(static, u, d, base, s, dr, dt)
        du, dd = jax.jacfwd(_window, argnums=(1, 2))(static, u, d, base, s, dr, dt)
        return value, du, dd

    return jax.vmap(per_window)(delta, start, drive)


@functools.partial(jax.jit, static_argnums=0)
def _drive_tangent(static, u, delta, base, start, drive, dt, changes):
    def along(change):
        return jax.jvp(lambda d: _predict(static, u, delta, base, start, d, dt), (drive,), (change,))[1]

    return jax.vmap(along)(changes)


def _outputs(plant: PlantParams, state: jax.Array, columns: list[str]) -> jax.Array:
    px, py = kinematic_terms(plant, state[0:2])[:2]
    table = {"x": px, "y": py, "q1": state[0], "q2": state[1]}
    if state.shape[0] == 8:
        table.update(qm1=state[4], qm2=state[5])
    return jnp.stack([table[c] for c in columns])


class ShootingFit(NamedTuple):
    """The outcome of :func:`fit_shooting`."""

    values: np.ndarray  # (P,) estimates in result units
    std_errors: np.ndarray  # (P,) the larger of the windows' cluster-robust ones and the noise model's
    white_std_errors: np.ndarray  # (P,) what (JᵀJ)⁻¹ s² (white residuals) would say
    correlation: np.ndarray  # (P, P) of the sandwich covariance
    noise: dict[str, float]  # estimated noise level per column
    residual_rms: dict[str, float]  # RMS residual per column
    residuals: np.ndarray  # (G, S, C) at the solution, in the columns' units (padding zero)
    delta: np.ndarray  # (G, n) the window states' scaled offsets from the log's guess
    evaluations: int  # simulations of all windows (with or without the Jacobian)
    condition: float  # condition number of the profiled normal matrix
    seconds: float


def fit_shooting(problem: ShootingProblem, start: np.ndarray, *, max_iterations: int = 30,
                 tolerance: float = 1e-10, progress: Callable[[str], None] | None = None) -> ShootingFit:
    """Levenberg–Marquardt on the windows' noise-weighted output error, from ``start`` (result units).

    The noise level of each column is re-estimated from the residuals and the fit
    repeated until the levels settle (within 2 %), so the estimate is the weighted
    least-squares one.

    Raises:
        ValueError: when the start's prediction is not finite.

    Example:
        >>> arm, names = fj.default_plant(), ["k1", "k2", "payload"]  # doctest: +SKIP
        >>> windows = make_windows(arm, load_log("run.csv"), 1e-3)  # doctest: +SKIP
        >>> problem = make_shooting_problem(arm, names, windows, 1e-3)  # doctest: +SKIP
        >>> fit_shooting(problem, np.array([500.0, 500.0, 0.0])).values  # doctest: +SKIP
    """
    t0 = time.perf_counter()
    names, win = problem.names, problem.windows
    u = to_internal(names, np.asarray(start, float))
    delta = np.zeros(win.start.shape)
    noise = np.maximum(np.std(win.measured[win.mask > 0], axis=0) * 1e-2, 1e-9)
    evaluations = 0
    for round_ in range(5):
        u, delta, (pred, ju, jd), count = _levenberg_marquardt(problem, u, delta, noise, max_iterations, tolerance)
        evaluations += count
        used, noise = noise, _noise_levels(pred, win)
        if progress is not None:
            progress(f"multiple shooting ({win.subsystem}), pass {round_ + 1}: " + ", ".join(
                f"{n} {v:.6g}" for n, v in zip(names, np.asarray(from_internal(names, u)), strict=True)))
        if np.max(np.abs(np.log(noise / used))) < 0.02:
            break
    r, a, b = _weighted(pred, ju, jd, win, noise)
    values = np.asarray(from_internal(names, u))
    grad = internal_slope(names, values)
    cov_u, white_u, cond = _covariances(r, a, b, win.mask)
    cov = cov_u * np.outer(grad, grad)
    white = np.sqrt(np.maximum(np.diag(white_u), 0.0)) * np.abs(grad)
    # The noise model's errors: white noise in the outputs plus the motor encoders' noise carried
    # in through the drive, which the fit absorbs and the residuals hide (errors in variables).
    modelled = np.sqrt(np.maximum(np.diag(white_u + _input_noise_covariance(problem, u, delta, a, b, noise)),
                                  0.0)) * np.abs(grad)
    # The larger of the two: the cluster-robust one holds for coloured residuals of any cause, but
    # with a few tens of windows it is itself uncertain by a third, and it misses what the fit absorbs.
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se = np.maximum(sd, modelled)
    res = (pred - win.measured) * win.mask[..., None]
    count = np.sum(win.mask)
    return ShootingFit(values, se, white, cov / np.maximum(np.outer(sd, sd), 1e-300),
                       dict(zip(win.columns, noise.tolist(), strict=True)),
                       {c: float(np.sqrt(np.sum(res[..., i] ** 2) / count)) for i, c in enumerate(win.columns)},
                       res, delta, evaluations, cond, time.perf_counter() - t0)


def _levenberg_marquardt(problem: ShootingProblem, u, delta, noise, max_iterations: int, tolerance: float):
    """Damped Gauss–Newton steps at fixed noise levels: ``(u, delta, (pred, ju, jd) there, simulations)``."""
    win, lower_u = problem.windows, internal_lower(problem.names)
    pred, ju, jd = _host(problem.jacobian(u, delta))
    evaluations = 1
    cost, lam = _cost(pred, win, noise), 1e-3
    if not np.isfinite(cost):
        raise ValueError("the shooting fit's starting plant gives a non-finite prediction of the log: start "
                         "closer (--plant) or check the log's units")
    for _ in range(max_iterations):
        system = _weighted(pred, ju, jd, win, noise)
        improved = False
        while lam < 1e10:
            step_u, step_d = _lm_step(*system, lam)
            trial_u, trial_d = np.maximum(u + step_u, lower_u), delta + step_d
            cost_t = _cost(np.asarray(problem.predict(trial_u, trial_d)), win, noise)
            evaluations += 1
            if np.isfinite(cost_t) and cost_t < cost:
                rel = (cost - cost_t) / max(cost, 1e-300)
                u, delta, cost, lam, improved = trial_u, trial_d, cost_t, max(lam / 5.0, 1e-9), True
                break
            lam *= 8.0
        if not improved:
            break
        pred, ju, jd = _host(problem.jacobian(u, delta))
        evaluations += 1
        if rel < tolerance:
            break
    return u, delta, (pred, ju, jd), evaluations


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _noise_levels(pred: np.ndarray, win: Windows) -> np.ndarray:
    res = (pred - win.measured) * win.mask[..., None]
    return np.maximum(np.sqrt(np.sum(res**2, axis=(0, 1)) / np.sum(win.mask)), 1e-12)


def _cost(pred: np.ndarray, win: Windows, noise: np.ndarray) -> float:
    return float(np.sum(((pred - win.measured) / noise * win.mask[..., None]) ** 2))


def _weighted(pred, ju, jd, win: Windows, noise):
    """Residuals and Jacobian blocks per window, noise-weighted and masked: (G, K), (G, K, P), (G, K, n)."""
    w = win.mask[..., None] / noise
    g = pred.shape[0]
    r = ((pred - win.measured) * w).reshape(g, -1)
    return r, (ju * w[..., None]).reshape(g, r.shape[1], -1), (jd * w[..., None]).reshape(g, r.shape[1], -1)


def _lm_step(r, a, b, lam: float):
    """The damped Gauss–Newton step of the bordered system, the window states eliminated (Schur complement)."""
    h_gg = np.einsum("wkp,wkq->pq", a, a)
    h_gl = np.einsum("wkp,wkj->wpj", a, b)
    h_ll = np.einsum("wki,wkj->wij", b, b)
    g_g, g_l = np.einsum("wkp,wk->p", a, r), np.einsum("wkj,wk->wj", b, r)
    eye = np.eye(b.shape[-1])
    inv = np.linalg.inv(h_ll + lam * (h_ll * eye) + 1e-12 * eye)
    schur = h_gg + lam * np.diag(np.diag(h_gg)) + 1e-12 * np.eye(a.shape[-1]) - np.einsum(
        "wpj,wjk,wqk->pq", h_gl, inv, h_gl)
    step_u = np.linalg.solve(schur, -(g_g - np.einsum("wpj,wjk,wk->p", h_gl, inv, g_l)))
    step_d = -np.einsum("wjk,wk->wj", inv, g_l + np.einsum("wpk,p->wk", h_gl, step_u))
    return step_u, step_d


def _profiled(a, b):
    """Each window's Jacobian of θ with its own state profiled out, ``A − B (BᵀB)⁻¹ BᵀA`` (G, K, P)."""
    inv = np.linalg.inv(np.einsum("wki,wkj->wij", b, b) + 1e-12 * np.eye(b.shape[-1]))
    # Contracted pairwise, BᵀA first: one product over the window's K rows at a time (never K²).
    return a - np.einsum("wki,wip->wkp", b, inv @ np.einsum("wlj,wlp->wjp", b, a))


def _input_noise_covariance(problem: ShootingProblem, u, delta, a, b, noise, probes: int = INPUT_PROBES):
    """The covariance of θ (the fit's coordinates) that the motor encoders' noise carries in through the drive.

    The link side is driven by the logged motor angles, noise and all (errors in variables). Their
    noise's response in the predictions runs through the same link dynamics as the parameters' own,
    so the fit absorbs most of it into θ and the window states and the residuals, on which the
    cluster-robust covariance rests, barely show it. Linearised at the solution: ``δθ = −H⁻¹ Σ_w
    P_wᵀ δr_w`` for the predictions' change ``δr`` under a change of the motor angles; its covariance
    is estimated over :data:`INPUT_PROBES` draws of white noise at the level the log's motor angles
    show (:func:`white_level`), always the same draws (``default_rng(0)``). Zero for the arm.
    """
    win = problem.windows
    if win.drive_noise is None or not np.any(win.drive_noise > 0):
        return np.zeros((a.shape[-1], a.shape[-1]))
    proj = _profiled(a, b)
    h_inv = np.linalg.pinv(np.einsum("wkp,wkq->pq", proj, proj))
    count, size = win.mask.shape
    samples = int(round(np.sum(win.mask)))
    weight = win.mask[..., None] / noise
    rng = np.random.default_rng(0)
    shifts = []
    for _ in range(-(-probes // 16)):
        draws = rng.standard_normal((16, samples, 2)) * win.drive_noise
        changes = np.stack([_in_windows(_hermite_stages(d, win.steps_per_sample, win.sample_time), count, size)
                            for d in draws])
        dr = (np.asarray(problem.drive_tangent(u, delta, changes)) * weight).reshape(len(draws), count, -1)
        shifts.append(np.einsum("pq,wkq,bwk->bp", h_inv, proj, dr))
    shifts = np.concatenate(shifts)[:probes]
    return shifts.T @ shifts / len(shifts)


def _covariances(r, a, b, mask):
    """(cluster-robust covariance, white-residual covariance, condition number) of θ in the fit's coordinates.

    Each window's Jacobian of θ with its own state profiled out, ``A − B (BᵀB)⁻¹ BᵀA``,
    and its residual are one cluster of :func:`fjsac_jax.identify.cluster_covariance`.
    """
    proj = _profiled(a, b)
    h = np.einsum("wkp,wkq->pq", proj, proj)
    g = r.shape[0]
    residuals = float(np.sum(mask)) * r.shape[1] / mask.shape[1]
    dof = max(residuals - a.shape[-1] - b.shape[-1] * g, 1.0)
    white = np.linalg.pinv(h) * float(np.sum(r**2)) / dof
    return cluster_covariance(list(proj), list(r)), white, float(np.linalg.cond(h))
