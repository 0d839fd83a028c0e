"""The loop's steps: one RK4 step of the plant, the ideal loop's step and the sampled loop's control period."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from .controller import control_law, control_step
from .dynamics import kinematic_terms, plant_derivative, rk4_step
from .params import PlantParams
from .reference_model import reference_derivative
from .system import LoopState, Static, System

#: A state entry above this magnitude counts as divergence (keeps frozen states finite).
STATE_BOUND = 1e6


#: ``checkpoint_name`` of the joint torque (kept by the single-run checkpoint policy).
TORQUE = "torque"


def _max_abs(v: jax.Array) -> jax.Array:
    """``max_i |v_i|`` of a short vector as a chain of elementwise maxima (NaN if any is NaN)."""
    out = jnp.abs(v[0])
    for i in range(1, v.shape[0]):
        out = jnp.maximum(out, jnp.abs(v[i]))
    return out


def plant_output(plant: PlantParams, x: jax.Array) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    """The true output ``y = [x_r; J(q) q̇]`` (4,) of the loop state ``x`` and ``J(q)`` as ``(J11, J12, J21, J22)``."""
    q, qd = x[0:2], x[2:4]
    px, py, j11, j12, j21, j22 = kinematic_terms(plant, q)
    return jnp.stack([px, py, j11 * qd[0] + j12 * qd[1], j21 * qd[0] + j22 * qd[1]]), (j11, j12, j21, j22)


def plant_step(system: System, x, y, t, u_m, tau, status, extra_ok=True, losses=True):
    """One RK4 step of the plant (under the torque ``tau`` at the plant) and the reference model (under ``u_m``).

    ``status = (diverged, diverged_time)`` before the step; returns ``(x, diverged, diverged_time)``
    after it. The step counts as diverged when the new state
    is non-finite or beyond :data:`STATE_BOUND`, when the true error ``|x_m − y|`` exceeds
    ``bound``, or when ``extra_ok`` is false; a diverged run keeps its last good state, so a
    batch or a gradient never sees NaN. The maxima are elementwise chains, not reductions
    (a reduction is a kernel of its own on the CPU); NaN fails every comparison. ``losses``: as
    :func:`fjsac_jax.dynamics.plant_derivative`.
    """
    def f(xx):
        return jnp.concatenate([plant_derivative(system.plant, xx[:8], tau, losses),
                                reference_derivative(system.reference, xx[8:], u_m)])

    diverged, diverged_time = status
    x_new = rk4_step(f, x, system.dt)
    ok = (_max_abs(x_new) < STATE_BOUND) & (_max_abs(x[8:12] - y) <= system.bound) & extra_ok
    now = diverged | ~ok
    return jnp.where(now, x, x_new), now, jnp.where(now & ~diverged, t, diverged_time)


def pack_row(x: jax.Array, y: jax.Array, tau: jax.Array, k: jax.Array, record_gains: bool) -> jax.Array:
    """One recorded row (the fields of :data:`ROW_FIELDS`, then K if recorded): one buffer update a step."""
    parts = [y, x[8:12], tau, x[0:2], x[4:6]] + ([k.reshape(-1)] if record_gains else [])
    return jnp.concatenate(parts)


def _finite(adapt: jax.Array) -> jax.Array:
    return _max_abs(adapt[0].reshape(-1)) < jnp.inf


def make_step(system: System, static: Static):
    """The ideal loop's step ``(state, (t_n, u_m,n)) -> (state, row)`` of SPEC §6 (one RK4 step).

    The controller (:func:`fjsac_jax.controller.control_step`) sees the exact output every
    step; the time and the command ``u_m = [x_rd; ẋ_rd]`` come in precomputed (the same for
    every member of a batch, so they stay unbatched under vmap).
    """
    law = control_law(system.gains, static.controller, system.dt)

    def step(state: LoopState, inputs):
        t, u_m = inputs
        x, adapt = state.x, state.adapt
        y, jac = plant_output(system.plant, x)
        tau, adapt_new, k = control_step(law, adapt, y, jac, x[2:4], x[6:8], x[8:12], u_m)
        tau = checkpoint_name(tau, TORQUE)
        x_new, diverged, diverged_time = plant_step(system, x, y, t, u_m, tau, (state.diverged, state.diverged_time),
                                                    _finite(adapt_new), static.losses)
        new_state = LoopState(x=x_new, adapt=jnp.where(diverged, adapt, adapt_new), diverged=diverged,
                              diverged_time=diverged_time)
        return new_state, pack_row(x, y, tau, k, static.record_gains)

    return step


#: A control period of at most this many steps has its plant steps unrolled (a ``lax.scan`` otherwise).
UNROLL_PERIOD = 8


def make_realistic_period(system: System, static: Static):
    """One control period of the sampled loop (:mod:`fjsac_jax.loop`): ``(state, inputs) -> (state, rows)``.

    ``inputs = (t, u_m, ν, d)``: the times (m,) and commands (m, 4) of the period's m steps, the
    standard-normal measurement draws ν (6,) of its control instant and the disturbance draws d (m, 2)
    of its steps (:func:`fjsac_jax.loop.measurement_draws`, :func:`fjsac_jax.loop.disturbance_draws`).
    m is the control period in steps, or fewer for a horizon's last, partial period.

    A schedule around the ideal loop's pieces: at the period's first step the controller
    takes a noisy measurement into its buffer, reads the one ``delay`` periods old and runs
    :func:`fjsac_jax.controller.control_step` with the Tustin step of the period; the motors
    clip its torque at the limit, and it is held over the m plant steps
    (:func:`plant_step`), each with its own disturbance draw added at the plant. The rows
    (m, F) record the true output and the clipped torque. With ``static.hold_command`` the reference
    model integrates the instant's command over the whole period (the controller on the arm
    is given the path at its own rate); otherwise each step's own.
    """
    loop, dt, record_gains = system.loop, system.dt, static.record_gains
    law = control_law(system.gains, static.controller, dt * static.control_every)
    dtype = dt.dtype
    scale = jnp.stack([loop.noise_pos, loop.noise_pos, loop.noise_vel, loop.noise_vel,
                       loop.noise_motor_vel, loop.noise_motor_vel]).astype(dtype)

    def held_step(x, y, t, u_m, tau, disturbance, status, extra_ok=True):
        tau_plant = checkpoint_name(tau + loop.disturbance * disturbance.astype(dtype), TORQUE)
        return plant_step(system, x, y, t, u_m, tau_plant, status, extra_ok, static.losses)

    def step_period(state: LoopState, inputs):
        t, u_m, nu, disturbance = inputs
        x, adapt = state.x, state.adapt
        y, jac = plant_output(system.plant, x)
        nu = nu.astype(dtype) * scale
        # What the controller keeps of an instant: the noisy output, J(q) of the exact link angles (kept
        # rather than q, so the delayed Jacobian costs no second sin/cos), q̇ and the noisy q̇_m.
        measured = jnp.concatenate([y + nu[:4], jnp.stack(jac), x[2:4], x[6:8] + nu[4:]])
        buffer = jnp.concatenate([state.buffer[1:], measured[None]])
        seen = buffer[0]  # the measurement `delay` control periods old
        commanded, adapt_new, k = control_step(law, adapt, seen[0:4], tuple(seen[4:8]), seen[8:10], seen[10:12],
                                               x[8:12], u_m[0])
        tau = jnp.clip(commanded, -loop.torque_limit, loop.torque_limit)
        first = pack_row(x, y, tau, k, record_gains)
        x, diverged, diverged_time = held_step(x, y, t[0], u_m[0], tau, disturbance[0],
                                               (state.diverged, state.diverged_time), _finite(adapt_new))
        # The controller's state is committed with the first step (frozen with it on divergence).
        adapt = jnp.where(diverged, adapt, adapt_new)
        new_state = LoopState(
            x=x, adapt=adapt, diverged=diverged, diverged_time=diverged_time,
            buffer=jnp.where(diverged, state.buffer, buffer),
        )
        steps = t.shape[0]
        if steps == 1:
            return new_state, first[None]
        k_held = law.gamma_p * adapt[1] + adapt[0]  # the gains in force until the next instant

        def hold(carry, inp):
            x_, diverged_, diverged_time_ = carry
            t_, u_m_, d_ = inp
            y_, _ = plant_output(system.plant, x_)
            out = pack_row(x_, y_, tau, k_held, record_gains)
            command = u_m[0] if static.hold_command else u_m_
            return held_step(x_, y_, t_, command, tau, d_, (diverged_, diverged_time_)), out

        x, diverged, diverged_time, later = _hold_period(hold, (x, diverged, diverged_time), t, u_m, disturbance)
        new_state = new_state._replace(x=x, diverged=diverged, diverged_time=diverged_time)
        return new_state, jnp.concatenate([first[None], later])

    return step_period


def _hold_period(hold, carry, t, u_m, disturbance):
    """The plant steps 1…m−1 of a control period under its held torque: unrolled up to :data:`UNROLL_PERIOD`."""
    steps = t.shape[0]
    if steps <= UNROLL_PERIOD:
        later = []
        for j in range(1, steps):
            carry, out = hold(carry, (t[j], u_m[j], disturbance[j]))
            later.append(out)
        later = jnp.stack(later)
    else:
        carry, later = jax.lax.scan(hold, carry, (t[1:], u_m[1:], disturbance[1:]))
    return (*carry, later)


#: Layout of the packed per-step row: name -> (first, last) feature index.
ROW_FIELDS = {"y": (0, 4), "y_m": (4, 8), "tau": (8, 10), "q": (10, 12), "q_m": (12, 14)}


def row_field(packed: jax.Array, name: str) -> jax.Array:
    """One field of packed rows: (N, n) unbatched; (N, n, B) batched (batch last)."""
    lo, hi = ROW_FIELDS[name]
    return jax.lax.slice_in_dim(packed, lo, hi, axis=1)
