"""The closed loop as one ``lax.scan`` over a jitted step (SPEC §6)."""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

from ._validate import is_traced
from .config import SimConfig
from .controller import adaptation_rows, control_law, control_step
from .dynamics import RK4_STAGE, inverse_kinematics, kinematic_terms, plant_derivative, rk4_step
from .gains import Gains, validate_gains
from .loop import LoopSettings, disturbance_draws, ideal_loop, is_ideal, measurement_draws, validate_loop
from .params import PlantParams, is_lossless, validate_plant
from .reference_model import ReferenceModel, reference_derivative, reference_from_config, validate_reference
from .scenario import Scenario, as_scenario
from .stability import check_step_size
from .trajectory import Trajectory, desired_state, is_batched, square_trajectory, validate_trajectory

#: A state entry above this magnitude counts as divergence (keeps frozen states finite).
STATE_BOUND = 1e6
#: ``checkpoint_name`` of the joint torque (kept by the single-run checkpoint policy).
TORQUE = "torque"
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
    buffer: jax.Array | None = None  # (delay + 1, 12) the measurements of the last instants (sampled loop only)


class _Static(NamedTuple):
    """The parts of :class:`SimConfig` that shape the compiled program."""

    controller: str
    num_rows: int
    save_every: int
    record_gains: bool
    dtype: str | None
    unroll: int
    remat: bool
    realistic: bool = False  # the loop of fjsac_jax.loop: noise, disturbance, limits, sampling, delay
    control_every: int = 1  # steps per control period
    delay: int = 0  # measurement delay in control periods
    hold_command: bool = False  # the reference model's command held over each control period
    losses: bool = True  # the §1b transmission terms in the plant (False only for a plant known to be lossless)


def static_config(config: SimConfig, remat: bool = False, realistic: bool = False,
                  plant: PlantParams | None = None) -> _Static:
    """The static (compile-shaping) part of ``config``; ``remat`` bounds the gradient's memory.

    ``realistic`` selects the step of the realistic loop (:mod:`fjsac_jax.loop`); it is
    implied by a control period longer than ``dt`` or a delay. ``plant`` (one or a batch):
    where it is concretely lossless (:func:`fjsac_jax.params.is_lossless`) the program leaves
    the §1b terms out; without it they stay in (exact zeros for a lossless arm).

    Raises:
        ValueError: for ``dtype="float64"`` while JAX runs in 32-bit mode (JAX would
            otherwise truncate every array to float32 with only a warning).
    """
    if config.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(
            "SimConfig(dtype='float64') needs 64-bit JAX: call jax.config.update('jax_enable_x64', True) "
            "before building arrays, or use dtype='float32' (or None for JAX's default float)"
        )
    return _Static(
        config.controller,
        config.num_rows,
        config.save_every,
        config.record_gains,
        config.dtype,
        config.unroll,
        remat,
        realistic or config.control_every > 1 or config.delay > 0,
        config.control_every,
        config.delay,
        config.hold_command,
        plant is None or not is_lossless(plant),
    )


def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=dtype), tree)


def _float_dtype(name: str | None):
    return jnp.dtype(name) if name else jnp.zeros(()).dtype


def initial_state(
    plant: PlantParams, trajectory: Trajectory, controller: str, dtype=None, delay: int | None = None
) -> LoopState:
    """At rest on the first waypoint (elbow q2 < 0), zero deflection, K_I = 0 (SPEC §1, §4).

    With ``delay`` (the realistic loop) also every earlier measurement the rest state's.
    """
    dtype = dtype or _float_dtype(None)
    q0 = inverse_kinematics(plant, trajectory.waypoints[0]).astype(dtype)
    zeros2 = jnp.zeros(2, dtype)
    p0 = trajectory.waypoints[0].astype(dtype)
    x = jnp.concatenate([q0, zeros2, q0, zeros2, p0, zeros2])
    rows = adaptation_rows(controller)
    state = LoopState(
        x=x,
        adapt=jnp.zeros((2, rows, 4), dtype),
        diverged=jnp.zeros((), bool),
        diverged_time=jnp.full((), jnp.inf, dtype),
    )
    if delay is None:
        return state
    jac0 = jnp.stack(kinematic_terms(plant, q0)[2:]).astype(dtype)
    at_rest = jnp.concatenate([p0, zeros2, jac0, zeros2, zeros2])  # measured y, J(q), q̇, q̇_m
    return state._replace(buffer=jnp.tile(at_rest, (delay + 1, 1)))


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


def plant_step(plant, reference, x, y, t, u_m, tau, dt, bound, diverged, diverged_time, extra_ok=True, losses=True):
    """One RK4 step of the plant (under the torque ``tau`` at the plant) and the reference model (under ``u_m``).

    Returns ``(x, diverged, diverged_time)``. The step counts as diverged when the new state
    is non-finite or beyond :data:`STATE_BOUND`, when the true error ``|x_m − y|`` exceeds
    ``bound``, or when ``extra_ok`` is false; a diverged run keeps its last good state, so a
    batch or a gradient never sees NaN. The maxima are elementwise chains, not reductions
    (a reduction is a kernel of its own on the CPU); NaN fails every comparison. ``losses``: as
    :func:`fjsac_jax.dynamics.plant_derivative`.
    """
    def f(xx):
        return jnp.concatenate([plant_derivative(plant, xx[:8], tau, losses),
                                reference_derivative(reference, xx[8:], u_m)])

    x_new = rk4_step(f, x, dt)
    ok = (_max_abs(x_new) < STATE_BOUND) & (_max_abs(x[8:12] - y) <= bound) & extra_ok
    now = diverged | ~ok
    return jnp.where(now, x, x_new), now, jnp.where(now & ~diverged, t, diverged_time)


def pack_row(x: jax.Array, y: jax.Array, tau: jax.Array, k: jax.Array, record_gains: bool) -> jax.Array:
    """One recorded row (the fields of :data:`ROW_FIELDS`, then K if recorded): one buffer update a step."""
    parts = [y, x[8:12], tau, x[0:2], x[4:6]] + ([k.reshape(-1)] if record_gains else [])
    return jnp.concatenate(parts)


def _finite(adapt: jax.Array) -> jax.Array:
    return _max_abs(adapt[0].reshape(-1)) < jnp.inf


def make_step(
    plant: PlantParams,
    gains: Gains,
    reference: ReferenceModel,
    dt: jax.Array,
    bound: jax.Array,
    controller: str,
    record_gains: bool = False,
    losses: bool = True,
):
    """The ideal loop's step ``(state, (t_n, u_m,n)) -> (state, row)`` of SPEC §6 (one RK4 step).

    The controller (:func:`fjsac_jax.controller.control_step`) sees the exact output every
    step; the time and the command ``u_m = [x_rd; ẋ_rd]`` come in precomputed (the same for
    every member of a batch, so they stay unbatched under vmap).
    """
    law = control_law(gains, controller, dt)

    def step(state: LoopState, inputs):
        t, u_m = inputs
        x, adapt = state.x, state.adapt
        y, jac = plant_output(plant, x)
        tau, adapt_new, k = control_step(law, adapt, y, jac, x[2:4], x[6:8], x[8:12], u_m)
        tau = checkpoint_name(tau, TORQUE)
        x_new, diverged, diverged_time = plant_step(plant, reference, x, y, t, u_m, tau, dt, bound, state.diverged,
                                                    state.diverged_time, _finite(adapt_new), losses)
        new_state = LoopState(x=x_new, adapt=jnp.where(diverged, adapt, adapt_new), diverged=diverged,
                              diverged_time=diverged_time)
        return new_state, pack_row(x, y, tau, k, record_gains)

    return step


#: Member-steps whose draws the realistic loop makes at once (float32, 32 bytes each): a chunk of
#: ``DRAW_BUDGET // members`` steps, so a batch's draws stay in the cache while the steps read them.
#: Measured with a batch of 256 over 60 s, beside the ideal loop in one run: chunks of 200 steps cost
#: 1.29–1.30× the ideal loop, 1 000 steps 1.36×, 400 steps 1.39× (the VM's run-to-run spread is ±0.05).
DRAW_BUDGET = 51_200
#: A control period of at most this many steps has its plant steps unrolled (a ``lax.scan`` otherwise).
UNROLL_PERIOD = 8


def make_realistic_period(
    plant: PlantParams,
    gains: Gains,
    reference: ReferenceModel,
    loop: LoopSettings,
    dt: jax.Array,
    bound: jax.Array,
    controller: str,
    record_gains: bool,
    delay: int,
    period: jax.Array,
    hold_command: bool = False,
    losses: bool = True,
):
    """One control period of the sampled loop (:mod:`fjsac_jax.loop`): ``(state, inputs) -> (state, rows)``.

    ``inputs = (t, u_m, ν, d)``: the times (m,) and commands (m, 4) of the period's m steps, the
    standard-normal measurement draws ν (6,) of its control instant and the disturbance draws d (m, 2)
    of its steps (:func:`fjsac_jax.loop.measurement_draws`, :func:`fjsac_jax.loop.disturbance_draws`).
    m is the control period in steps, or fewer for a horizon's last, partial period.

    A schedule around the ideal loop's pieces: at the period's first step the controller
    takes a noisy measurement into its buffer, reads the one ``delay`` periods old and runs
    :func:`fjsac_jax.controller.control_step` with the Tustin step ``period``; the motors
    clip its torque at the limit, and it is held over the m plant steps
    (:func:`plant_step`), each with its own disturbance draw added at the plant. The rows
    (m, F) record the true output and the clipped torque. With ``hold_command`` the reference
    model integrates the instant's command over the whole period (the controller on the arm
    is given the path at its own rate); otherwise each step's own.
    """
    law = control_law(gains, controller, period)
    dtype = dt.dtype
    scale = jnp.stack([loop.noise_pos, loop.noise_pos, loop.noise_vel, loop.noise_vel,
                       loop.noise_motor_vel, loop.noise_motor_vel]).astype(dtype)

    def held_step(x, y, t, u_m, tau, disturbance, diverged, diverged_time, extra_ok=True):
        tau_plant = checkpoint_name(tau + loop.disturbance * disturbance.astype(dtype), TORQUE)
        return plant_step(plant, reference, x, y, t, u_m, tau_plant, dt, bound, diverged, diverged_time, extra_ok,
                          losses)

    def step_period(state: LoopState, inputs):
        t, u_m, nu, disturbance = inputs
        x, adapt = state.x, state.adapt
        y, jac = plant_output(plant, x)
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
        x, diverged, diverged_time = held_step(x, y, t[0], u_m[0], tau, disturbance[0], state.diverged,
                                               state.diverged_time, _finite(adapt_new))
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
            y_, _ = plant_output(plant, x_)
            out = pack_row(x_, y_, tau, k_held, record_gains)
            return held_step(x_, y_, t_, u_m[0] if hold_command else u_m_, tau, d_, diverged_, diverged_time_), out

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


def _run_realistic(period_step, state, inputs, num_steps: int, se: int, ce: int, unroll: int, loop, key, dt,
                   batched: bool, remat: bool):
    """The realistic loop's scan over control periods, recording every ``se``-th step.

    ``inputs = (n, t, u_m)`` per step. The scan's unit is a block of ``lcm(se, ce)`` steps
    (whole periods, a whole number of rows); the draws are made a chunk of steps (:data:`DRAW_BUDGET`)
    at a time, outside the step. A horizon that ends inside a block ends with a shorter
    block, and one that ends inside a period with a partial period.
    """
    measure, disturb = measurement_draws, disturbance_draws
    if batched:  # every member's own draws, batch-last
        measure = jax.vmap(measure, in_axes=(-1, None), out_axes=-1)
        disturb = jax.vmap(disturb, in_axes=(-1, None, -1, None), out_axes=-1)
    block_steps = math.lcm(se, ce)

    def draws(n):
        """The measurement draws of the periods starting in steps ``n``, the disturbance draws of every step."""
        return measure(key, n[::ce] // ce), disturb(key, n, loop.disturbance_time, dt)

    if remat and not batched:  # as run_loop's step, a period: keep the RK4 stages and the torque
        period_step = jax.checkpoint(period_step,
                                     policy=jax.checkpoint_policies.save_only_these_names(RK4_STAGE, TORQUE))

    def periods(carry, part):
        """Run the whole periods (then a partial one) of ``part``, steps starting on a control instant."""
        t, u_m, nu, dist = part
        steps = t.shape[0]
        full = steps // ce
        out = []
        if full:
            def split(a):
                return a[: full * ce].reshape((full, ce) + a.shape[1:])

            if full == 1:
                carry, r = period_step(carry, (t[:ce], u_m[:ce], nu[0], dist[:ce]))
                out.append(r)
            else:
                carry, r = jax.lax.scan(period_step, carry, (split(t), split(u_m), nu[:full], split(dist)))
                out.append(r.reshape((full * ce,) + r.shape[2:]))
        if steps - full * ce:
            a = full * ce
            carry, r = period_step(carry, (t[a:], u_m[a:], nu[full], dist[a:]))
            out.append(r)
        rows = out[0] if len(out) == 1 else jnp.concatenate(out)
        return carry, rows[::se]

    def blocks(carry, part):
        """A segment of whole blocks: the draws made at once, one scan over its blocks."""
        n, t, u_m = part
        nu, dist = draws(n)
        count = t.shape[0] // block_steps
        block = jax.checkpoint(periods) if remat and batched else periods

        def split(a, size=block_steps):
            return a.reshape((count, size) + a.shape[1:])

        carry, rows = jax.lax.scan(block, carry, (split(t), split(u_m), split(nu, block_steps // ce), split(dist)),
                                   unroll=max(1, unroll // block_steps))
        return carry, rows.reshape((-1,) + rows.shape[2:])

    members = state.diverged.shape[-1] if batched else 1
    return _in_chunks(blocks, periods, draws, state, inputs, num_steps, block_steps, members)


def _in_chunks(blocks, periods, draws, state, inputs, num_steps: int, block_steps: int, members: int):
    """Run the horizon a chunk of whole blocks at a time (:data:`DRAW_BUDGET`), then a shorter tail."""
    per_chunk = max(1, DRAW_BUDGET // members // block_steps) * block_steps
    chunks, rest = divmod(num_steps, per_chunk)
    out = []
    if chunks:
        head = jax.tree_util.tree_map(lambda a: a[: chunks * per_chunk].reshape((chunks, per_chunk) + a.shape[1:]),
                                      inputs)
        state, rows = jax.lax.scan(blocks, state, head)
        out.append(rows.reshape((-1,) + rows.shape[2:]))
    if rest:
        tail = jax.tree_util.tree_map(lambda a: a[chunks * per_chunk:], inputs)
        whole = (rest // block_steps) * block_steps
        if whole:
            state, rows = blocks(state, jax.tree_util.tree_map(lambda a: a[:whole], tail))
            out.append(rows)
        if rest - whole:
            last = jax.tree_util.tree_map(lambda a: a[whole:], tail)
            state, rows = periods(state, last[1:] + draws(last[0]))
            out.append(rows)
    return state, out[0] if len(out) == 1 else jnp.concatenate(out)


#: Layout of the packed per-step row: name -> (first, last) feature index.
ROW_FIELDS = {"y": (0, 4), "y_m": (4, 8), "tau": (8, 10), "q": (10, 12), "q_m": (12, 14)}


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
    *,
    batched: bool = False,
    gains_batched: bool = False,
    paths_batched: bool = False,
    loop: LoopSettings | None = None,
    key: jax.Array | None = None,
):
    """Run ``num_rows * save_every`` steps from step index ``start``.

    With ``static.realistic`` the loop is :func:`make_realistic_period`'s, one scan step a
    control period, with ``loop`` and ``key`` (batch-last per member when ``batched``);
    ``start`` must then be a control instant.

    Returns ``(final_state, t, u_m, packed)``: the times (num_rows,) and
    commands (num_rows, 4) of the recorded rows, and the packed rows
    (num_rows, F) with the fields of :data:`ROW_FIELDS` (then K if recorded).
    With ``paths_batched`` (a batch whose members have their own paths, the
    trajectory batch-last) the commands are per member, (num_rows, 4, B).

    One row is recorded every ``save_every`` steps (the first of each block).
    ``static.remat`` applies ``jax.checkpoint``: per step with a policy that
    keeps only the RK4 stages and the torque for one run, per recorded block
    for a batch (whichever measured faster), so the backward pass stores a
    few numbers per step instead of every intermediate.

    With ``batched=True`` the plants (and the gains if ``gains_batched``) and
    the state carry the batch on their *last* axis, and the member step is
    vmapped over it inside the scan: every per-member scalar is then a
    contiguous (B,) vector, which XLA vectorizes (about 1.25× faster on the CPU
    than batch-first). ``packed`` is then (num_rows, F, B).
    """
    se = static.save_every
    # t_n = n·dt as a product (SPEC §6), and the desired state, for every step at once.
    t = (start + jnp.arange(num_rows * se)).astype(state.x.dtype) * dt
    desired = jax.vmap(desired_state, in_axes=(None, 0))
    if paths_batched:  # one path per member: commands (steps, 4, B)
        desired = jax.vmap(desired, in_axes=(-1, None), out_axes=-1)
    x_rd, xd_rd = desired(trajectory, t)
    u_m = jnp.concatenate([x_rd, xd_rd], axis=1)
    if static.realistic:
        final, packed = _realistic_loop(plant, gains, reference, dt, bound, state, static, num_rows, start, t, u_m,
                                        batched, gains_batched, paths_batched, loop, key)
        return final, t[::se], u_m[::se], packed

    final, packed, inputs = _ideal_loop(plant, gains, reference, dt, bound, state, static, num_rows, t, u_m,
                                        batched, gains_batched, paths_batched)
    # The time and the command of each row are inputs, not outputs of the scan.
    return final, inputs[0][:, 0], inputs[1][:, 0], packed


def _ideal_loop(plant, gains, reference, dt, bound, state, static: _Static, num_rows: int, t, u_m, batched: bool,
                gains_batched: bool, paths_batched: bool):
    """:func:`run_loop` on the ideal loop: :func:`make_step` vmapped over a batch, one scan step a recorded row.

    Returns ``(final, packed, inputs)``, ``inputs`` the per-row blocks of times and commands.
    """
    se = static.save_every

    def member(plant_, gains_):
        return make_step(plant_, gains_, reference, dt, bound, static.controller, static.record_gains, static.losses)

    if batched:
        def member_step(plant_, gains_, state_, inputs_):
            return member(plant_, gains_)(state_, inputs_)

        vstep = jax.vmap(member_step, in_axes=(-1, -1 if gains_batched else None, -1,
                                               (None, -1) if paths_batched else None), out_axes=(-1, -1))

        def step(carry, inputs_):
            return vstep(plant, gains, carry, inputs_)
    else:
        step = member(plant, gains)
    if static.remat and not batched:
        # One run: checkpoint each step, keeping only the RK4 stage derivatives and the
        # torque (about 50 numbers a step). JAX would otherwise stash some 80 separate
        # intermediates per step, each a kernel of its own: 2× slower backward on the CPU.
        step = jax.checkpoint(step, policy=jax.checkpoint_policies.save_only_these_names(RK4_STAGE, TORQUE))
    skip = se - 1
    inputs = (t.reshape(num_rows, se), u_m.reshape((num_rows, se) + u_m.shape[1:]))

    def block(carry, blk):
        carry, row = step(carry, tuple(b[0] for b in blk))
        if skip:
            carry = jax.lax.fori_loop(1, se, lambda i, c: step(c, tuple(b[i] for b in blk))[0], carry)
        return carry, row

    if static.remat and batched:
        # A batch: checkpoint each recorded block, so the backward keeps only the carry at
        # block boundaries (a per-step policy measured 1.3–2× slower from B = 8 up).
        block = jax.checkpoint(block)
    unroll = static.unroll if skip == 0 else 1
    final, packed = jax.lax.scan(block, state, inputs, length=num_rows, unroll=unroll)
    return final, packed, inputs


def _realistic_loop(plant, gains, reference, dt, bound, state, static: _Static, num_rows: int, start, t, u_m,
                    batched: bool, gains_batched: bool, paths_batched: bool, loop, key):
    """:func:`run_loop` on the realistic loop: its period step, vmapped over a batch, run by :func:`_run_realistic`."""
    ce = static.control_every
    if isinstance(start, int) and start % ce:
        raise ValueError(f"a realistic-loop segment must start on a control instant: step {start}, "
                         f"control every {ce} steps")
    period = dt * ce

    def member(plant_, gains_, loop_):
        return make_realistic_period(plant_, gains_, reference, loop_, dt, bound, static.controller,
                                     static.record_gains, static.delay, period, static.hold_command, static.losses)

    if batched:
        def member_period(plant_, gains_, loop_, state_, inputs_):
            return member(plant_, gains_, loop_)(state_, inputs_)

        # (t, u_m, ν, d): the draws are every member's own, the commands too when the paths are.
        input_axes = (None, -1 if paths_batched else None, -1, -1)
        vperiod = jax.vmap(member_period, in_axes=(-1, -1 if gains_batched else None, -1, -1, input_axes),
                           out_axes=(-1, -1))

        def period_step(carry, inputs_):
            return vperiod(plant, gains, loop, carry, inputs_)
    else:
        period_step = member(plant, gains, loop)
    n = start + jnp.arange(num_rows * static.save_every, dtype=jnp.int32)
    return _run_realistic(period_step, state, (n, t, u_m), num_rows * static.save_every, static.save_every, ce,
                          static.unroll, loop, key, dt, batched, static.remat)


def row_field(packed: jax.Array, name: str) -> jax.Array:
    """One field of packed rows: (N, n) unbatched; (N, n, B) batched (batch last)."""
    lo, hi = ROW_FIELDS[name]
    return jax.lax.slice_in_dim(packed, lo, hi, axis=1)


def _rows_to_rollout(final, t, u_m, packed, trajectory, static: _Static, batched: bool,
                     paths_batched: bool = False) -> Rollout:
    """A :class:`Rollout` from :func:`run_loop`'s output (batch-first if ``batched``)."""
    fields = {name: row_field(packed, name) for name in ROW_FIELDS}
    k = None
    if static.record_gains:
        k = jax.lax.slice_in_dim(packed, ROW_FIELDS["q_m"][1], packed.shape[1], axis=1)
    x_rd = u_m[:, :2]
    if batched:
        size = packed.shape[-1]
        fields = {name: jnp.moveaxis(v, -1, 0) for name, v in fields.items()}
        k = None if k is None else jnp.moveaxis(k, -1, 0)
        t = jnp.broadcast_to(t, (size,) + t.shape)
        final = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, -1, 0), final)
        # Every field leads with the batch, a shared trajectory too (as under jax.vmap).
        if paths_batched:
            x_rd = jnp.moveaxis(x_rd, -1, 0)
            trajectory = jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, -1, 0), trajectory)
        else:
            x_rd = jnp.broadcast_to(x_rd, (size,) + x_rd.shape)
            trajectory = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (size,) + a.shape), trajectory)
    if k is not None:
        k = k.reshape(k.shape[:-1] + (-1, 4))
    return Rollout(
        t=t,
        x_rd=x_rd,
        diverged=final.diverged,
        diverged_time=final.diverged_time,
        trajectory=trajectory,
        adaptive_gains=k,
        **fields,
    )


def prepare_member(plant, gains, reference, trajectory, dt, bound, static: _Static):
    """Cast one member's inputs to the run's dtype and build its initial state."""
    dtype = _float_dtype(static.dtype)
    plant, gains, reference, waypoints, times, dt, bound = _cast(
        (plant, gains, reference, trajectory.waypoints, trajectory.times, dt, bound), dtype
    )
    trajectory = trajectory._replace(waypoints=waypoints, times=times)
    gains = gains._replace(k_v=jnp.broadcast_to(gains.k_v, (2,)))
    state = initial_state(plant, trajectory, static.controller, dtype, static.delay if static.realistic else None)
    return plant, gains, reference, trajectory, dt, bound, state


def _loop_inputs(loop: LoopSettings | None, key: jax.Array | None, static: _Static, size: int | None = None):
    """The realistic loop's settings (cast) and key; the ideal loop's when none are given.

    With ``size`` (a batch) both come out batch-last, broadcast where they were shared.
    """
    if not static.realistic:
        return None, None
    dtype = _float_dtype(static.dtype)
    loop = _cast(loop if loop is not None else ideal_loop(), dtype)
    key = jnp.asarray(key if key is not None else jax.random.PRNGKey(0))
    if size is None:
        return loop._replace(torque_limit=jnp.broadcast_to(loop.torque_limit, (2,))), key
    shapes = LoopSettings((), (), (), (), (), (2,))
    loop = LoopSettings(*(jnp.broadcast_to(v, (size,) + shape) for v, shape in zip(loop, shapes, strict=True)))
    key = jnp.broadcast_to(key, (size, 2)) if key.ndim == 1 else key
    return batch_last(loop), batch_last(key)


def rollout(
    plant: PlantParams,
    gains: Gains,
    reference: ReferenceModel,
    trajectory: Trajectory,
    dt: jax.Array,
    bound: jax.Array,
    static: _Static,
    loop: LoopSettings | None = None,
    key: jax.Array | None = None,
) -> Rollout:
    """Unchecked, un-jitted single rollout (for use inside the caller's jit/vmap/grad).

    ``loop`` and ``key`` are used when ``static.realistic`` (see :mod:`fjsac_jax.loop`).
    """
    TRACE_COUNT[0] += 1
    plant, gains, reference, trajectory, dt, bound, state = prepare_member(
        plant, gains, reference, trajectory, dt, bound, static
    )
    loop, key = _loop_inputs(loop, key, static)
    out = run_loop(plant, gains, reference, trajectory, dt, bound, state, static, static.num_rows,
                   loop=loop, key=key)
    return _rows_to_rollout(*out, trajectory, static, batched=False)


def batch_last(tree):
    """Move the leading (batch) axis of every leaf to the end."""
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1), tree)


def prepare_batch(plants, gains, reference, trajectory, dt, bound, static: _Static, gains_batched: bool):
    """:func:`prepare_member` for a batch; plants, gains and paths (those batched) and states come out batch-last."""
    fn = functools.partial(prepare_member, reference=reference, dt=dt, bound=bound, static=static)
    g_axis = 0 if gains_batched else None
    p_axis = 0 if is_batched(trajectory) else None
    plants, gains, reference, trajectory, dt, bound, states = jax.vmap(
        lambda plant, gain, path: fn(plant, gain, trajectory=path), in_axes=(0, g_axis, p_axis),
        out_axes=(0, g_axis, None, p_axis, None, None, 0),
    )(plants, gains, trajectory)
    gains = batch_last(gains) if gains_batched else gains
    trajectory = batch_last(trajectory) if p_axis is not None else trajectory
    return batch_last(plants), gains, reference, trajectory, dt, bound, batch_last(states)


def rollout_batch(
    plants: PlantParams,
    gains: Gains,
    reference: ReferenceModel,
    trajectory: Trajectory,
    dt: jax.Array,
    bound: jax.Array,
    static: _Static,
    gains_batched: bool = False,
    loop: LoopSettings | None = None,
    key: jax.Array | None = None,
) -> Rollout:
    """Unchecked, un-jitted batched rollout; ``plants`` (and ``gains`` and ``trajectory`` if batched) lead with B.

    ``loop`` (shared, or every leaf leading with B) and ``key`` (one ``(2,)`` key shared, or ``(B, 2)``)
    are used when ``static.realistic``.

    The same closed loop as :func:`rollout`, vmapped over the members inside the
    scan with the batch on the last axis (see :func:`run_loop`); the returned
    :class:`Rollout` is batch-first, like ``jax.vmap(rollout)``.
    """
    paths_batched = is_batched(trajectory)
    size = np.shape(plants.stiffness)[0]
    loop, key = _loop_inputs(loop, key, static, size)
    if size == 1:  # one member: the unbatched loop is faster
        squeeze = functools.partial(jax.tree_util.tree_map, lambda a: a[0])
        last = functools.partial(jax.tree_util.tree_map, lambda a: a[..., 0])
        one = rollout(squeeze(plants), squeeze(gains) if gains_batched else gains, reference,
                      squeeze(trajectory) if paths_batched else trajectory, dt, bound, static,
                      None if loop is None else last(loop), None if key is None else key[..., 0])
        return jax.tree_util.tree_map(lambda a: a[None], one)
    TRACE_COUNT[0] += 1
    plants, gains, reference, trajectory, dt, bound, states = prepare_batch(
        plants, gains, reference, trajectory, dt, bound, static, gains_batched
    )
    out = run_loop(plants, gains, reference, trajectory, dt, bound, states, static, static.num_rows,
                   batched=True, gains_batched=gains_batched, paths_batched=paths_batched, loop=loop, key=key)
    return _rows_to_rollout(*out, trajectory, static, batched=True, paths_batched=paths_batched)


_rollout_jit = jax.jit(rollout, static_argnames=("static",))


_rollout_batch = jax.jit(rollout_batch, static_argnames=("static", "gains_batched"))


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
    reference = validate_reference(reference if reference is not None else reference_from_config(config))
    if batch and np.ndim(plant.stiffness) != 2:
        raise ValueError("simulate_batch needs plants with a leading batch axis (e.g. from plant_batch)")
    if is_batched(trajectory):
        size = np.shape(plant.stiffness)[0] if batch else None
        if size is None or np.shape(trajectory.waypoints)[0] != size:
            raise ValueError(f"a batched trajectory needs one path per batch member: {size} members, "
                             f"{np.shape(trajectory.waypoints)[0]} paths")
    # Checks that need values run on whatever is concrete; under a transformation they step aside.
    if not is_traced(plant, gains):
        check_step_size(plant, gains, config.dt)
    if not is_traced(plant.link_lengths, trajectory):
        l_sum = np.sum(np.asarray(plant.link_lengths), axis=-1)
        l_diff = np.abs(np.diff(np.asarray(plant.link_lengths), axis=-1))[..., 0]
        r0 = np.linalg.norm(np.asarray(trajectory.waypoints)[..., 0, :], axis=-1)
        bad = (r0 > l_sum) | (r0 < l_diff)
        if np.any(bad):
            raise ValueError(f"the first waypoint (radius {float(np.max(np.where(bad, r0, 0))):.3f} m) is out "
                             "of the arm's reach")
    return plant, gains, trajectory, reference


def simulate(
    plant: PlantParams,
    gains: Gains,
    config: SimConfig = SimConfig(),
    *,
    trajectory: Trajectory | None = None,
    reference: ReferenceModel | None = None,
    loop: LoopSettings | None = None,
    key: jax.Array | None = None,
) -> Rollout:
    """Simulate the closed loop (plant, reference model, DSAC/DMSAC) over the horizon.

    Args:
        plant: arm parameters (see :func:`default_plant`).
        gains: adaptation gains (see :func:`paper_gains`).
        config: static settings: step, horizon, controller, recording, control period and delay.
        trajectory: desired path; the paper's square by default.
        reference: traced reference-model numbers; by default taken from ``config``.
        loop: sensor noise, disturbance and torque limits (:func:`loop_settings`); the ideal loop if None.
        key: the ``jax.random`` key of the noise and disturbance draws (``PRNGKey(0)`` if None).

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
    loop = None if loop is None else validate_loop(loop)
    static = static_config(config, realistic=not is_ideal(loop), plant=plant)
    return _rollout_jit(plant, gains, reference, trajectory, config.dt, config.divergence_bound, static, loop, key)


def simulate_batch(
    plants: PlantParams | Scenario,
    gains: Gains,
    config: SimConfig = SimConfig(),
    *,
    trajectory: Trajectory | None = None,
    reference: ReferenceModel | None = None,
    gains_batched: bool = False,
    loop: LoopSettings | None = None,
    key: jax.Array | None = None,
) -> Rollout:
    """:func:`simulate` vmapped over a leading batch axis of ``plants``.

    Args:
        plants: batched plant parameters (see :func:`plant_batch`), or a :class:`Scenario`
            (a plant and a path per member).
        gains: one gain set for all members, or batched with ``gains_batched=True``.
        config: as for :func:`simulate`.
        trajectory: as for :func:`simulate` (shared by all members), or batched (one per member,
            see :func:`stack_trajectories`).
        reference: as for :func:`simulate` (shared by all members).
        gains_batched: whether ``gains`` carry the same leading batch axis.
        loop: as for :func:`simulate`, shared, or with every leaf leading with the batch axis.
        key: one key shared by every member, or one per member ``(B, 2)`` (a Monte-Carlo batch).

    Returns:
        A :class:`Rollout` whose every field has a leading batch axis.

    Example:
        >>> import fjsac_jax as fj
        >>> batch = fj.plant_batch(stiffness=[200.0, 500.0])
        >>> fj.simulate_batch(batch, fj.paper_gains()).y.shape[0]
        2
    """
    scenario = as_scenario(plants, trajectory)
    plants, trajectory = scenario.plant, scenario.trajectory
    if loop is None and key is None:  # a Scenario carries its members' loops and keys
        loop, key = scenario.loop, scenario.key
    plants, gains, trajectory, reference = prepare(
        plants, gains, config, trajectory, reference, batch=True, gains_batched=gains_batched
    )
    loop = None if loop is None else validate_loop(loop)
    return _rollout_batch(
        plants,
        gains,
        reference,
        trajectory,
        config.dt,
        config.divergence_bound,
        static_config(config, realistic=not is_ideal(loop), plant=plants),
        gains_batched,
        loop,
        key,
    )
