"""The scan over a horizon: the steps of :mod:`fjsac_jax.steps` run over time, one member or a batch."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .dynamics import RK4_STAGE
from .loop import disturbance_draws, measurement_draws
from .steps import TORQUE, make_period
from .system import Layout, LoopState, Static, System
from .trajectory import desired_state

#: Member-steps whose draws the realistic loop makes at once (float32, 32 bytes each): a chunk of
#: ``DRAW_BUDGET // members`` steps, so a batch's draws stay in the cache while the steps read them.
#: Measured with a batch of 256 over 60 s, beside the ideal loop in one run: chunks of 200 steps cost
#: 1.29–1.30× the ideal loop, 1 000 steps 1.36×, 400 steps 1.39× (the VM's run-to-run spread is ±0.05).
DRAW_BUDGET = 51_200


def _drive(period_step, state, inputs, num_steps: int, static: Static, system: System, key, batched: bool):
    """The scan over control periods, recording every ``save_every``-th step: the one driver of every loop.

    ``inputs = (n, t, u_m)`` per step. The scan's unit is a block of ``lcm(se, ce)`` steps
    (whole periods, a whole number of rows). On the sampled loop the draws are made a chunk of
    steps (:data:`DRAW_BUDGET`) at a time, outside the step; a horizon that ends inside a block ends
    with a shorter block, and one that ends inside a period with a partial period. On the ideal loop
    (one step a period, no draws) the steps a block does not record run in a ``fori_loop``.

    ``static.remat`` applies ``jax.checkpoint``: per period with a policy that keeps only the RK4
    stages and the torque for one run, per block for a batch (whichever measured faster), so the
    backward pass stores a few numbers per step instead of every intermediate.
    """
    se, ce, remat = static.save_every, static.control_every, static.remat
    block_steps = math.lcm(se, ce)
    draws = _loop_draws(system, static, key, batched)

    if remat and not batched:
        # One run: checkpoint each period, keeping only the RK4 stage derivatives and the torque
        # (about 50 numbers a step). JAX would otherwise stash some 80 separate intermediates per
        # step, each a kernel of its own: 2× slower backward on the CPU.
        period_step = jax.checkpoint(period_step,
                                     policy=jax.checkpoint_policies.save_only_these_names(RK4_STAGE, TORQUE))

    periods = _periods(period_step, se, ce, skip_unrecorded=draws is None)

    def blocks(carry, part):
        """A segment of whole blocks: the draws made at once, one scan over its blocks."""
        n, t, u_m = part
        nu, dist = _draw(draws, n)
        count = t.shape[0] // block_steps
        block = jax.checkpoint(periods) if remat and batched else periods

        def split(a, size=block_steps):
            return None if a is None else a.reshape((count, size) + a.shape[1:])

        carry, rows = jax.lax.scan(block, carry, (split(t), split(u_m), split(nu, block_steps // ce), split(dist)),
                                   unroll=1 if draws is None and se > 1 else max(1, static.unroll // block_steps))
        return carry, rows.reshape((-1,) + rows.shape[2:])

    members = state.diverged.shape[-1] if batched else 1
    return _in_chunks(blocks, periods, draws, state, inputs, num_steps, block_steps, members)


def _periods(period_step, se: int, ce: int, skip_unrecorded: bool):
    """``(carry, (t, u_m, ν, d)) -> (carry, rows)``: the periods of a run of steps, every ``se``-th row kept.

    With ``skip_unrecorded`` (the ideal loop: one step a period, no draws) a block of ``se`` steps
    runs in one ``fori_loop`` that keeps only its first step's row.
    """
    def skipping(carry, part):
        """The ideal loop's block: its ``se`` steps in one ``fori_loop`` that keeps the first step's row.

        The step is traced once (not once for the recorded step and once for the others): half the
        kernels XLA compiles for it, and for its transpose in a gradient.
        """
        t, u_m, _, _ = part
        first = (t[:1], u_m[:1], None, None)
        if se == 1:
            return period_step(carry, first)

        def one(i, state_row):
            c, row = state_row
            pick = (jax.lax.dynamic_slice_in_dim(t, i, 1), jax.lax.dynamic_slice_in_dim(u_m, i, 1))
            c, new = period_step(c, pick + (None, None))
            return c, jax.tree_util.tree_map(lambda a, b: jnp.where(i == 0, a, b), new, row)

        shape = jax.eval_shape(lambda c: period_step(c, first)[1], carry)
        empty = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shape)
        return jax.lax.fori_loop(0, se, one, (carry, empty))

    def periods(carry, part):
        """Run the whole periods (then a partial one) of ``part``, steps starting on a control instant."""
        t, u_m, nu, dist = part
        if skip_unrecorded and t.shape[0] == se:
            return skipping(carry, part)
        steps = t.shape[0]
        full = steps // ce
        out = []
        if full:
            def split(a):
                return None if a is None else a[: full * ce].reshape((full, ce) + a.shape[1:])

            if full == 1:
                carry, r = period_step(carry, (t[:ce], u_m[:ce], _at(nu, 0), _upto(dist, ce)))
                out.append(r)
            else:
                carry, r = jax.lax.scan(period_step, carry, (split(t), split(u_m), _upto(nu, full), split(dist)))
                out.append(r.reshape((full * ce,) + r.shape[2:]))
        if steps - full * ce:
            a = full * ce
            carry, r = period_step(carry, (t[a:], u_m[a:], _at(nu, full), _after(dist, a)))
            out.append(r)
        rows = out[0] if len(out) == 1 else jnp.concatenate(out)
        return carry, rows[::se]

    return periods


def _loop_draws(system: System, static: Static, key, batched: bool):
    """The loop's draws ``n -> (ν, d)``, or None on the ideal loop, which draws nothing.

    ν: the measurement draws of the periods starting in steps ``n``; d: the disturbance draws of
    every step (batch-last per member when ``batched``).
    """
    if not static.realistic:
        return None
    ce, loop, dt = static.control_every, system.loop, system.dt
    measure, disturb = measurement_draws, disturbance_draws
    if batched:  # every member's own draws, batch-last
        measure = jax.vmap(measure, in_axes=(-1, None), out_axes=-1)
        disturb = jax.vmap(disturb, in_axes=(-1, None, -1, None), out_axes=-1)
    return lambda n: (measure(key, n[::ce] // ce), disturb(key, n, loop.disturbance_time, dt))


def _draw(draws, n):
    return (None, None) if draws is None else draws(n)


def _at(a, i):
    return None if a is None else a[i]


def _upto(a, i):
    return None if a is None else a[:i]


def _after(a, i):
    return None if a is None else a[i:]


def _in_chunks(blocks, periods, draws, state, inputs, num_steps: int, block_steps: int, members: int):
    """Run the horizon a chunk of whole blocks at a time (:data:`DRAW_BUDGET`; one chunk without draws), then a tail."""
    per_chunk = num_steps + 1 if draws is None else max(1, DRAW_BUDGET // members // block_steps) * block_steps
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
            state, rows = periods(state, last[1:] + _draw(draws, last[0]))
            out.append(rows)
    return state, out[0] if len(out) == 1 else jnp.concatenate(out)


def run_loop(system: System, state: LoopState, static: Static, num_rows: int, start: jax.Array | int = 0,
             layout: Layout = Layout(), key: jax.Array | None = None):
    """Run ``num_rows * save_every`` steps of ``system`` from step index ``start``.

    Every loop is :func:`make_period`'s, run by :func:`_drive`: the ideal loop a period a step, the
    sampled loop (``static.realistic``) a control period at a time with ``system.loop`` and ``key``
    (batch-last per member when batched); ``start`` must be a control instant.

    Returns ``(final_state, t, u_m, packed)``: the times (num_rows,) and
    commands (num_rows, 4) of the recorded rows, and the packed rows
    (num_rows, F) with the fields of :data:`ROW_FIELDS` (then K if recorded).
    With ``layout.paths_batched`` (a batch whose members have their own paths, the
    trajectory batch-last) the commands are per member, (num_rows, 4, B).

    One row is recorded every ``save_every`` steps (the first of each block); ``static.remat``
    bounds the gradient's memory (see :func:`_drive`).

    With ``layout.batched`` the plants (and the gains if ``layout.gains_batched``) and
    the state carry the batch on their *last* axis, and the member step is
    vmapped over it inside the scan: every per-member scalar is then a
    contiguous (B,) vector, which XLA vectorizes (about 1.25× faster on the CPU
    than batch-first). ``packed`` is then (num_rows, F, B).
    """
    se = static.save_every
    # t_n = n·dt as a product (SPEC §6), and the desired state, for every step at once.
    t = (start + jnp.arange(num_rows * se)).astype(state.x.dtype) * system.dt
    desired = jax.vmap(desired_state, in_axes=(None, 0))
    if layout.paths_batched:  # one path per member: commands (steps, 4, B)
        desired = jax.vmap(desired, in_axes=(-1, None), out_axes=-1)
    x_rd, xd_rd = desired(system.trajectory, t)
    u_m = jnp.concatenate([x_rd, xd_rd], axis=1)
    ce = static.control_every
    if isinstance(start, int) and start % ce:
        raise ValueError(f"a sampled-loop segment must start on a control instant: step {start}, "
                         f"control every {ce} steps")
    if layout.batched:
        def member_period(plant_, gains_, loop_, state_, inputs_):
            return make_period(system._replace(plant=plant_, gains=gains_, loop=loop_), static)(state_, inputs_)

        # (t, u_m, ν, d): the draws are every member's own, the commands too when the paths are.
        input_axes = (None, -1 if layout.paths_batched else None, -1, -1)
        vperiod = jax.vmap(member_period, in_axes=(-1, -1 if layout.gains_batched else None, -1, -1, input_axes),
                           out_axes=(-1, -1))

        def period_step(carry, inputs_):
            return vperiod(system.plant, system.gains, system.loop, carry, inputs_)
    else:
        period_step = make_period(system, static)
    n = start + jnp.arange(num_rows * se, dtype=jnp.int32)
    final, packed = _drive(period_step, state, (n, t, u_m), num_rows * se, static, system, key, layout.batched)
    return final, t[::se], u_m[::se], packed
