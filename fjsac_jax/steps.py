"""The loop's steps: one RK4 step of the plant, and one control period of the loop around the controller."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from .controller import Controller, ControllerState, Measurement, make_controller
from .dynamics import kinematic_terms, plant_derivative, rk4_step
from .params import PlantParams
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


def plant_step(system: System, x, y, t, u_m, tau, controller: Controller, status, extra_ok=True, losses=True):
    """One RK4 step of the loop's continuous state ``x`` (12,): the plant and the controller's reference model.

    The plant is driven by the torque ``tau`` at the plant, the reference model
    (:meth:`fjsac_jax.controller.Controller.rate`) by the command ``u_m``.

    ``status = (diverged, diverged_time)`` before the step; returns ``(x, diverged, diverged_time)``
    after it. The step counts as diverged when the new state
    is non-finite or beyond :data:`STATE_BOUND`, when the true error ``|x_m − y|`` exceeds
    ``bound``, or when ``extra_ok`` is false; a diverged run keeps its last good state, so a
    batch or a gradient never sees NaN. The maxima are elementwise chains, not reductions
    (a reduction is a kernel of its own on the CPU); NaN fails every comparison. ``losses``: as
    :func:`fjsac_jax.dynamics.plant_derivative`.
    """
    def f(xx):
        return jnp.concatenate([plant_derivative(system.plant, xx[:8], tau, losses), controller.rate(xx[8:], u_m)])

    diverged, diverged_time = status
    x_new = rk4_step(f, x, system.dt)
    ok = (_max_abs(x_new) < STATE_BOUND) & (_max_abs(x[8:12] - y) <= system.bound) & extra_ok
    now = diverged | ~ok
    return jnp.where(now, x, x_new), now, jnp.where(now & ~diverged, t, diverged_time)


def pack_row(x: jax.Array, y: jax.Array, tau: jax.Array, k: jax.Array, record_gains: bool) -> jax.Array:
    """One recorded row (the fields of :data:`ROW_FIELDS`, then K if recorded): one buffer update a step."""
    parts = [y, x[8:12], tau, x[0:2], x[4:6]] + ([k.reshape(-1)] if record_gains else [])
    return jnp.concatenate(parts)


def _finite(c: ControllerState) -> jax.Array:
    return _max_abs(c.k_i.reshape(-1)) < jnp.inf


#: A control period of at most this many steps has its plant steps unrolled (a ``lax.scan`` otherwise).
UNROLL_PERIOD = 8


class _Interface(NamedTuple):
    """How the loop meets the controller: what it measures, what the motors apply, what reaches the plant."""

    sense: Callable  # (state, x, y, jac, ν) -> (Measurement, buffer after the instant)
    command: Callable  # the controller's torque -> the torque the motors apply (and the rows record)
    at_plant: Callable  # (applied torque, disturbance draw) -> the torque at the plant


def _ideal_interface() -> _Interface:
    """The ideal loop: the exact output every step, the torque applied as commanded, no disturbance."""
    def sense(state, x, y, jac, nu):
        return Measurement(y, jac, x[2:4], x[6:8]), None

    return _Interface(sense, lambda tau: checkpoint_name(tau, TORQUE), lambda tau, d: tau)


def _sampled_interface(loop, dtype, slots: int, delay: jax.Array | None) -> _Interface:
    """The sampled loop (:mod:`fjsac_jax.loop`): noisy delayed measurements, clipped torques, a disturbance.

    The buffer keeps the last ``slots + 1`` instants' measurements, the oldest first; the controller
    reads the oldest, or with ``delay`` (a value, at most ``slots``) the one ``delay`` periods old.
    """
    scale = jnp.stack([loop.noise_pos, loop.noise_pos, loop.noise_vel, loop.noise_vel,
                       loop.noise_motor_vel, loop.noise_motor_vel]).astype(dtype)

    def sense(state, x, y, jac, nu):
        nu = nu.astype(dtype) * scale
        # What the controller keeps of an instant: the noisy output, J(q) of the exact link angles (kept
        # rather than q, so the delayed Jacobian costs no second sin/cos), q̇ and the noisy q̇_m.
        measured = jnp.concatenate([y + nu[:4], jnp.stack(jac), x[2:4], x[6:8] + nu[4:]])
        buffer = jnp.concatenate([state.buffer[1:], measured[None]])
        # The measurement `delay` control periods old.
        seen = buffer[0] if delay is None else jax.lax.dynamic_index_in_dim(buffer, slots - delay, keepdims=False)
        return Measurement(seen[0:4], tuple(seen[4:8]), seen[8:10], seen[10:12]), buffer

    def at_plant(tau, d):
        return checkpoint_name(tau + loop.disturbance * d.astype(dtype), TORQUE)

    return _Interface(sense, lambda tau: jnp.clip(tau, -loop.torque_limit, loop.torque_limit), at_plant)


def make_period(system: System, static: Static):
    """One control period of the loop around the controller: ``(state, inputs) -> (state, rows)``.

    ``inputs = (t, u_m, ν, d)``: the times (m,) and commands (m, 4) of the period's m plant steps;
    on the sampled loop (``static.realistic``, :mod:`fjsac_jax.loop`) also the standard-normal
    measurement draws ν (6,) of its control instant and the disturbance draws d (m, 2) of its steps
    (:func:`fjsac_jax.loop.measurement_draws`, :func:`fjsac_jax.loop.disturbance_draws`), None on the
    ideal loop. m is the control period in steps (1 on the ideal loop), or fewer for a horizon's
    last, partial period.

    At the period's first step the controller (:class:`fjsac_jax.controller.Controller`, Tustin step
    of the period) is given a measurement: on the ideal loop the exact output; on the sampled loop a
    noisy one taken into the buffer, read ``delay`` periods old, and the motors clip its torque at
    the limit. The torque is held over the m plant steps (:func:`plant_step`), each on the sampled
    loop with its own disturbance draw added at the plant. The rows (m, F) record the true output
    and the applied torque. With ``static.hold_command`` the reference model integrates the
    instant's command over the whole period (the controller on the arm is given the path at its own
    rate); otherwise each step's own. The ideal loop (SPEC §6) is the case m = 1, no delay, no noise.
    """
    dt, record_gains = system.dt, static.record_gains
    controller = make_controller(system.gains, static.controller, dt * static.control_every, system.reference)
    io = _sampled_interface(system.loop, dt.dtype, static.delay, system.delay) if static.realistic \
        else _ideal_interface()

    def held_step(x, y, t, u_m, tau, disturbance, status, extra_ok=True):
        return plant_step(system, x, y, t, u_m, io.at_plant(tau, disturbance), controller, status, extra_ok,
                          static.losses)

    def step_period(state: LoopState, inputs):
        t, u_m, nu, disturbance = inputs
        x = state.x
        y, jac = plant_output(system.plant, x)
        seen, buffer = io.sense(state, x, y, jac, nu)
        commanded, c_new, k = controller.step(state.controller, seen, u_m[0])
        tau = io.command(commanded)
        first = pack_row(x, y, tau, k, record_gains)
        x, diverged, diverged_time = held_step(x, y, t[0], u_m[0], tau, _first(disturbance),
                                               (state.diverged, state.diverged_time), _finite(c_new))
        # The controller's state is committed with the first step (frozen with it on divergence).
        new_state = state.with_controller(c_new, diverged)._replace(
            x=x, diverged=diverged, diverged_time=diverged_time,
            buffer=None if buffer is None else jnp.where(diverged, state.buffer, buffer))
        steps = t.shape[0]
        if steps == 1:
            return new_state, first[None]
        k_held = controller.gains_in_force(new_state.controller)  # the gains in force until the next instant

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


def _first(d):
    return None if d is None else d[0]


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
