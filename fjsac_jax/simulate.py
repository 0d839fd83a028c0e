"""The closed loop as one ``lax.scan`` over a jitted step (SPEC §6): the public entry points and the rollouts."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._validate import is_traced
from .config import SimConfig
from .gains import Gains, validate_gains
from .loop import LoopSettings, LoopSpec, as_loop, settings_or_ideal
from .params import PlantParams, validate_plant
from .reference_model import ReferenceModel, reference_from_config, validate_reference
from .scan import run_loop
from .scenario import Scenario, as_scenario
from .stability import check_step_size
from .steps import ROW_FIELDS, row_field
from .system import Layout, LoopState, Static, System, _cast, _float_dtype, batch_last, initial_state, static_config
from .trajectory import Trajectory, is_batched, square_trajectory, validate_trajectory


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


def _rows_to_rollout(final, t, u_m, packed, trajectory, static: Static, batched: bool,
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


def prepare_member(system: System, static: Static) -> tuple[System, LoopState]:
    """One member's system cast to the run's dtype (its ``loop`` left to :func:`_loop_inputs`); its initial state."""
    dtype = _float_dtype(static.dtype)
    plant, gains, reference, trajectory = system.plant, system.gains, system.reference, system.trajectory
    plant, gains, reference, waypoints, times, dt, bound = _cast(
        (plant, gains, reference, trajectory.waypoints, trajectory.times, system.dt, system.bound), dtype
    )
    trajectory = trajectory._replace(waypoints=waypoints, times=times)
    gains = gains._replace(k_v=jnp.broadcast_to(gains.k_v, (2,)))
    state = initial_state(plant, trajectory, static.controller, dtype, static.delay if static.realistic else None)
    delay = None if system.delay is None else _checked_delay(system.delay, static)
    return System(plant, gains, reference, trajectory, dt, bound, system.loop, delay), state


def _checked_delay(delay, static: Static) -> jax.Array:
    """A delay given as a value (int32), checked where concrete: 0…the static delay, on the sampled loop."""
    if not is_traced(delay):
        d = np.asarray(delay)
        most = static.delay if static.realistic else 0
        if d.shape != () or not np.issubdtype(d.dtype, np.integer) or not 0 <= int(d) <= most:
            raise ValueError(f"System.delay must be a whole number of periods from 0 to the static delay "
                             f"({most}, which sizes the measurement buffer), got {d.tolist()}")
    return jnp.asarray(delay, jnp.int32)


def _loop_inputs(loop: LoopSettings | None, key: jax.Array | None, static: Static, size: int | None = None):
    """The realistic loop's settings (cast) and key; the ideal loop's when none are given.

    With ``size`` (a batch) both come out batch-last, broadcast where they were shared.
    """
    if not static.realistic:
        return None, None
    dtype = _float_dtype(static.dtype)
    loop = _cast(settings_or_ideal(loop), dtype)
    key = jnp.asarray(key if key is not None else jax.random.PRNGKey(0))
    if size is None:
        return loop._replace(torque_limit=jnp.broadcast_to(loop.torque_limit, (2,))), key
    shapes = LoopSettings((), (), (), (), (), (2,))
    loop = LoopSettings(*(jnp.broadcast_to(v, (size,) + shape) for v, shape in zip(loop, shapes, strict=True)))
    key = jnp.broadcast_to(key, (size, 2)) if key.ndim == 1 else key
    return batch_last(loop), batch_last(key)


def rollout(system: System, static: Static, key: jax.Array | None = None) -> Rollout:
    """Unchecked, un-jitted single rollout of ``system`` (for use inside the caller's jit/vmap/grad).

    ``system.loop`` and ``key`` are used when ``static.realistic`` (see :mod:`fjsac_jax.loop`).
    """
    system, state = prepare_member(system, static)
    loop, key = _loop_inputs(system.loop, key, static)
    out = run_loop(system._replace(loop=loop), state, static, static.num_rows, key=key)
    return _rows_to_rollout(*out, system.trajectory, static, batched=False)


def prepare_batch(system: System, static: Static, gains_batched: bool) -> tuple[System, LoopState]:
    """:func:`prepare_member` for a batch; plants, gains and paths (those batched) and states come out batch-last.

    The batch's ``loop`` is left as it is (see :func:`_loop_inputs`).
    """
    g_axis = 0 if gains_batched else None
    p_axis = 0 if is_batched(system.trajectory) else None

    def member(plant, gain, path):
        return prepare_member(system._replace(plant=plant, gains=gain, trajectory=path, loop=None), static)

    prepared, states = jax.vmap(
        member, in_axes=(0, g_axis, p_axis), out_axes=(System(0, g_axis, None, p_axis, None, None, None, None), 0),
    )(system.plant, system.gains, system.trajectory)
    gains = batch_last(prepared.gains) if gains_batched else prepared.gains
    trajectory = batch_last(prepared.trajectory) if p_axis is not None else prepared.trajectory
    return prepared._replace(plant=batch_last(prepared.plant), gains=gains, trajectory=trajectory,
                             loop=system.loop), batch_last(states)


def rollout_batch(system: System, static: Static, gains_batched: bool = False,
                  key: jax.Array | None = None) -> Rollout:
    """Unchecked, un-jitted batched rollout; ``system.plant`` (and its gains and path if batched) lead with B.

    ``system.loop`` (shared, or every leaf leading with B) and ``key`` (one ``(2,)`` key shared, or
    ``(B, 2)``) are used when ``static.realistic``.

    The same closed loop as :func:`rollout`, vmapped over the members inside the
    scan with the batch on the last axis (see :func:`run_loop`); the returned
    :class:`Rollout` is batch-first, like ``jax.vmap(rollout)``.
    """
    paths_batched = is_batched(system.trajectory)
    size = np.shape(system.plant.stiffness)[0]
    loop, key = _loop_inputs(system.loop, key, static, size)
    if size == 1:  # one member: the unbatched loop is faster
        squeeze = functools.partial(jax.tree_util.tree_map, lambda a: a[0])
        last = functools.partial(jax.tree_util.tree_map, lambda a: a[..., 0])
        one = system._replace(plant=squeeze(system.plant), gains=squeeze(system.gains) if gains_batched else
                              system.gains, trajectory=squeeze(system.trajectory) if paths_batched else
                              system.trajectory, loop=last(loop))  # None stays None
        out = rollout(one, static, None if key is None else key[..., 0])
        return jax.tree_util.tree_map(lambda a: a[None], out)
    system, states = prepare_batch(system, static, gains_batched)
    out = run_loop(system._replace(loop=loop), states, static, static.num_rows,
                   layout=Layout(True, gains_batched, paths_batched), key=key)
    return _rows_to_rollout(*out, system.trajectory, static, batched=True, paths_batched=paths_batched)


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


def _checked(config) -> SimConfig:
    if not isinstance(config, SimConfig):
        raise ValueError(f"config must be a SimConfig, got {type(config).__name__}")
    return config


def simulate(
    plant: PlantParams,
    gains: Gains,
    config: SimConfig = SimConfig(),
    *,
    trajectory: Trajectory | None = None,
    reference: ReferenceModel | None = None,
    loop: LoopSettings | LoopSpec | None = None,
    key: jax.Array | None = None,
) -> Rollout:
    """Simulate the closed loop (plant, reference model, DSAC/DMSAC) over the horizon.

    Args:
        plant: arm parameters (see :func:`default_plant`).
        gains: adaptation gains (see :func:`paper_gains`).
        config: static settings: step, horizon, controller, recording, control period and delay.
        trajectory: desired path; the paper's square by default.
        reference: traced reference-model numbers; by default taken from ``config``.
        loop: sensor noise, disturbance and torque limits (:func:`loop_settings`), or the whole loop as a
            :class:`LoopSpec` (its control period, delay and held command then replace ``config``'s);
            the ideal loop if None.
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
    config, loop, realistic = as_loop(loop, _checked(config)).resolve(config)
    plant, gains, trajectory, reference = prepare(plant, gains, config, trajectory, reference)
    static = static_config(config, realistic=realistic, plant=plant)
    system = System(plant, gains, reference, trajectory, config.dt, config.divergence_bound, loop)
    return _rollout_jit(system, static, key)


def simulate_batch(
    plants: PlantParams | Scenario,
    gains: Gains,
    config: SimConfig = SimConfig(),
    *,
    trajectory: Trajectory | None = None,
    reference: ReferenceModel | None = None,
    gains_batched: bool = False,
    loop: LoopSettings | LoopSpec | None = None,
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
    config, loop, realistic = as_loop(loop, _checked(config)).resolve(config)
    plants, gains, trajectory, reference = prepare(
        plants, gains, config, trajectory, reference, batch=True, gains_batched=gains_batched
    )
    system = System(plants, gains, reference, trajectory, config.dt, config.divergence_bound, loop)
    return _rollout_batch(system, static_config(config, realistic=realistic, plant=plants), gains_batched, key)
