"""The closed loop as one ``lax.scan`` over a jitted step (SPEC §6)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._validate import is_traced
from .config import SimConfig
from .controller import adaptation_rows, cartesian_force, joint_torque, stacked_gains, tustin_integral
from .dynamics import forward_kinematics, inverse_kinematics, jacobian, plant_derivative, rk4_step
from .gains import Gains, validate_gains
from .params import PlantParams, validate_plant
from .reference_model import ReferenceModel, reference_derivative, reference_from_config
from .stability import check_step_size
from .trajectory import Trajectory, desired_state, square_trajectory, validate_trajectory

#: A state entry above this magnitude counts as divergence (keeps frozen states finite).
STATE_BOUND = 1e6
#: Number of times the closed loop has been traced (tests use it to detect retracing).
TRACE_COUNT = [0]


class Rollout(NamedTuple):
    """One closed-loop run; row n holds values at t_n before step n is integrated."""

    t: jax.Array  # (N,) time [s]
    y: jax.Array  # (N, 4) plant output (x, y, ẋ, ẏ)
    y_m: jax.Array  # (N, 4) reference-model output
    x_rd: jax.Array  # (N, 2) desired position
    tau: jax.Array  # (N, 2) joint torque held over [t_n, t_n+1)
    q: jax.Array  # (N, 2) link angles
    q_m: jax.Array  # (N, 2) motor angles
    diverged: jax.Array  # () bool, the run left the divergence bound
    diverged_time: jax.Array  # () first time it did, inf if never
    trajectory: Trajectory  # the desired path (for the metrics)
    adaptive_gains: jax.Array | None = None  # (N, rows, 4) K = K_P + K_I, if recorded


class LoopState(NamedTuple):
    """The scan carry, packed into a few arrays (grad-through-scan is faster so)."""

    x: jax.Array  # (12,) plant [q, q̇, q_m, q̇_m] then reference model [p_m, v_m]
    adapt: jax.Array  # (2, rows, 4) integral gains K_I and last products g = e ⊙ z
    diverged: jax.Array  # () bool
    diverged_time: jax.Array  # () first divergence time, inf if none


class _Static(NamedTuple):
    """The parts of :class:`SimConfig` that shape the compiled program."""

    controller: str
    num_rows: int
    save_every: int
    record_gains: bool
    dtype: str | None
    unroll: int
    remat: bool


def static_config(config: SimConfig, remat: bool = False) -> _Static:
    """The static (compile-shaping) part of ``config``; ``remat`` checkpoints each block."""
    return _Static(
        config.controller,
        config.num_rows,
        config.save_every,
        config.record_gains,
        config.dtype,
        config.unroll,
        remat,
    )


def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=dtype), tree)


def _float_dtype(name: str | None):
    return jnp.dtype(name) if name else jnp.zeros(()).dtype


def initial_state(
    plant: PlantParams, trajectory: Trajectory, controller: str, dtype=None
) -> LoopState:
    """At rest on the first waypoint (elbow q2 < 0), zero deflection, K_I = 0 (SPEC §1, §4)."""
    dtype = dtype or _float_dtype(None)
    q0 = inverse_kinematics(plant, trajectory.waypoints[0]).astype(dtype)
    zeros2 = jnp.zeros(2, dtype)
    x = jnp.concatenate([q0, zeros2, q0, zeros2, trajectory.waypoints[0].astype(dtype), zeros2])
    rows = adaptation_rows(controller)
    return LoopState(
        x=x,
        adapt=jnp.zeros((2, rows, 4), dtype),
        diverged=jnp.zeros((), bool),
        diverged_time=jnp.full((), jnp.inf, dtype),
    )


def make_step(
    plant: PlantParams,
    gains: Gains,
    reference: ReferenceModel,
    trajectory: Trajectory,
    dt: jax.Array,
    bound: jax.Array,
    controller: str,
):
    """The closed-loop step ``(state, (t_n, u_m,n)) -> (state, row)`` of SPEC §6 (one RK4 step).

    The time and the command ``u_m = [x_rd; ẋ_rd]`` come in precomputed: they are
    the same for every member of a batch, so they stay unbatched under vmap.

    Once the run diverges (non-finite or out-of-bound state, or |e| above
    ``bound``) the state is frozen at its last good value, so a batch or a
    gradient never sees NaN.
    """
    rows = adaptation_rows(controller)
    gamma_p, gamma_i, sigma = stacked_gains(gains, rows)

    def step(state: LoopState, inputs):
        t, u_m = inputs
        x, adapt = state.x, state.adapt
        x_rd = u_m[:2]
        q, qd, qd_m, x_m = x[0:2], x[2:4], x[6:8], x[8:12]
        jac = jacobian(plant, q)
        y = jnp.concatenate([forward_kinematics(plant, q), jac @ qd])
        e = x_m - y
        z = jnp.stack([e, x_m, u_m][:rows])
        g = e * z
        k_int = tustin_integral(adapt[0], adapt[1], g, gamma_i, sigma, dt)
        k = gamma_p * g + k_int
        tau = joint_torque(jac, cartesian_force(k, z), gains.k_v, qd, qd_m)

        def f(xx):
            return jnp.concatenate(
                [plant_derivative(plant, xx[:8], tau), reference_derivative(reference, xx[8:], u_m)]
            )

        x_new = rk4_step(f, x, dt)
        ok = (
            jnp.all(jnp.isfinite(x_new))
            & jnp.all(jnp.abs(x_new) < STATE_BOUND)
            & jnp.all(jnp.isfinite(k_int))
            & jnp.all(jnp.abs(e) <= bound)
        )
        diverged = state.diverged | ~ok
        new_state = LoopState(
            x=jnp.where(diverged, x, x_new),
            adapt=jnp.where(diverged, adapt, jnp.stack([k_int, g])),
            diverged=diverged,
            diverged_time=jnp.where(diverged & ~state.diverged, t, state.diverged_time),
        )
        row = (t, y, x_m, x_rd, tau, q, x[4:6], k)
        return new_state, row

    return step


def run_loop(
    plant: PlantParams,
    gains: Gains,
    reference: ReferenceModel,
    trajectory: Trajectory,
    dt: jax.Array,
    bound: jax.Array,
    state: LoopState,
    static: _Static,
    num_rows: int,
    start: jax.Array | int = 0,
):
    """Run ``num_rows * save_every`` steps from step index ``start``; return the state and the rows.

    One row is recorded every ``save_every`` steps (the first of each block);
    with ``static.remat`` each block is a ``jax.checkpoint``, so the backward
    pass stores only the carry at block boundaries.
    """
    step = make_step(plant, gains, reference, trajectory, dt, bound, static.controller)
    se = static.save_every
    skip = se - 1
    # t_n = n·dt as a product (SPEC §6), and the desired state, for every step at once.
    t = (start + jnp.arange(num_rows * se)).astype(state.x.dtype) * dt
    x_rd, xd_rd = jax.vmap(desired_state, in_axes=(None, 0))(trajectory, t)
    inputs = (t.reshape(num_rows, se), jnp.concatenate([x_rd, xd_rd], axis=-1).reshape(num_rows, se, 4))

    def block(carry, blk):
        t_blk, u_blk = blk
        carry, row = step(carry, (t_blk[0], u_blk[0]))
        if skip:
            carry = jax.lax.fori_loop(1, se, lambda i, c: step(c, (t_blk[i], u_blk[i]))[0], carry)
        return carry, row

    if static.remat:
        block = jax.checkpoint(block)
    unroll = static.unroll if skip == 0 else 1
    return jax.lax.scan(block, state, inputs, length=num_rows, unroll=unroll)


def _rows_to_rollout(final: LoopState, rows, trajectory: Trajectory, record_gains: bool) -> Rollout:
    t, y, y_m, x_rd, tau, q, q_m, k = rows
    return Rollout(
        t=t,
        y=y,
        y_m=y_m,
        x_rd=x_rd,
        tau=tau,
        q=q,
        q_m=q_m,
        diverged=final.diverged,
        diverged_time=final.diverged_time,
        trajectory=trajectory,
        adaptive_gains=k if record_gains else None,
    )


def prepare_member(plant, gains, reference, trajectory, dt, bound, static: _Static):
    """Cast one member's inputs to the run's dtype and build its initial state."""
    dtype = _float_dtype(static.dtype)
    plant, gains, reference, trajectory, dt, bound = _cast(
        (plant, gains, reference, trajectory, dt, bound), dtype
    )
    gains = gains._replace(k_v=jnp.broadcast_to(gains.k_v, (2,)))
    state = initial_state(plant, trajectory, static.controller, dtype)
    return plant, gains, reference, trajectory, dt, bound, state


def rollout(
    plant: PlantParams,
    gains: Gains,
    reference: ReferenceModel,
    trajectory: Trajectory,
    dt: jax.Array,
    bound: jax.Array,
    static: _Static,
) -> Rollout:
    """Unchecked, un-jitted single rollout (for use inside the caller's jit/vmap/grad)."""
    TRACE_COUNT[0] += 1
    plant, gains, reference, trajectory, dt, bound, state = prepare_member(
        plant, gains, reference, trajectory, dt, bound, static
    )
    final, rows = run_loop(
        plant, gains, reference, trajectory, dt, bound, state, static, static.num_rows
    )
    return _rows_to_rollout(final, rows, trajectory, static.record_gains)


_rollout_jit = jax.jit(rollout, static_argnames=("static",))


@functools.partial(jax.jit, static_argnames=("static", "gains_batched"))
def _rollout_batch(plants, gains, reference, trajectory, dt, bound, static, gains_batched):
    gains_axis = 0 if gains_batched else None
    return jax.vmap(rollout, in_axes=(0, gains_axis, None, None, None, None, None))(
        plants, gains, reference, trajectory, dt, bound, static
    )


def prepare(
    plant: PlantParams,
    gains: Gains,
    config: SimConfig,
    trajectory: Trajectory | None,
    reference: ReferenceModel | None,
    *,
    batch: bool = False,
    gains_batched: bool = False,
):
    """Validate user inputs (when concrete) and fill in the defaults."""
    if not isinstance(config, SimConfig):
        raise ValueError(f"config must be a SimConfig, got {type(config).__name__}")
    plant = validate_plant(plant, batch=batch)
    gains = validate_gains(gains, batch=gains_batched)
    trajectory = validate_trajectory(trajectory if trajectory is not None else square_trajectory())
    reference = reference if reference is not None else reference_from_config(config)
    if not is_traced(plant, gains):
        if batch and np.ndim(plant.stiffness) != 2:
            raise ValueError(
                "simulate_batch needs plants with a leading batch axis (e.g. from plant_batch)"
            )
        check_step_size(plant, gains, config.dt)
        l_sum = np.sum(np.asarray(plant.link_lengths), axis=-1)
        l_diff = np.abs(np.diff(np.asarray(plant.link_lengths), axis=-1))[..., 0]
        r0 = float(np.linalg.norm(np.asarray(trajectory.waypoints)[0]))
        if np.any(r0 > l_sum) or np.any(r0 < l_diff):
            raise ValueError(f"the first waypoint (radius {r0:.3f} m) is out of the arm's reach")
    return plant, gains, trajectory, reference


def simulate(
    plant: PlantParams,
    gains: Gains,
    config: SimConfig = SimConfig(),
    *,
    trajectory: Trajectory | None = None,
    reference: ReferenceModel | None = None,
) -> Rollout:
    """Simulate the closed loop (plant, reference model, DSAC/DMSAC) over the horizon.

    Args:
        plant: arm parameters (see :func:`default_plant`).
        gains: adaptation gains (see :func:`paper_gains`).
        config: static settings: step, horizon, controller, recording.
        trajectory: desired path; the paper's square by default.
        reference: traced reference-model numbers; by default taken from ``config``.

    Returns:
        A :class:`Rollout`; ``diverged`` says whether the run blew up (its
        state is then frozen at the last good value).

    Raises:
        ValueError: on invalid inputs or a ``dt`` too large for the fast modes.

    Example:
        >>> import fjsac_jax as fj
        >>> r = fj.simulate(fj.default_plant(200.0), fj.paper_gains("DSAC"))
        >>> fj.corner_overshoots(r).shape
        (3,)
    """
    plant, gains, trajectory, reference = prepare(plant, gains, config, trajectory, reference)
    return _rollout_jit(
        plant, gains, reference, trajectory, config.dt, config.divergence_bound, static_config(config)
    )


def simulate_batch(
    plants: PlantParams,
    gains: Gains,
    config: SimConfig = SimConfig(),
    *,
    trajectory: Trajectory | None = None,
    reference: ReferenceModel | None = None,
    gains_batched: bool = False,
) -> Rollout:
    """:func:`simulate` vmapped over a leading batch axis of ``plants``.

    Args:
        plants: batched plant parameters (see :func:`plant_batch`).
        gains: one gain set for all members, or batched with ``gains_batched=True``.
        config: as for :func:`simulate`.
        trajectory: as for :func:`simulate` (shared by all members).
        reference: as for :func:`simulate` (shared by all members).
        gains_batched: whether ``gains`` carry the same leading batch axis.

    Returns:
        A :class:`Rollout` whose every field has a leading batch axis.

    Example:
        >>> import fjsac_jax as fj
        >>> batch = fj.plant_batch(stiffness=[200.0, 500.0])
        >>> fj.simulate_batch(batch, fj.paper_gains()).y.shape[0]
        2
    """
    plants, gains, trajectory, reference = prepare(
        plants, gains, config, trajectory, reference, batch=True, gains_batched=gains_batched
    )
    return _rollout_batch(
        plants,
        gains,
        reference,
        trajectory,
        config.dt,
        config.divergence_bound,
        static_config(config),
        gains_batched,
    )
