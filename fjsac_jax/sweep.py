"""Robustness sweeps: metrics of many closed-loop runs without keeping trajectories.

Each member's SPEC §7 metrics are reduced inside the scan, one time chunk at a
time (:mod:`fjsac_jax.metrics` statistics merge associatively), so memory is
``O(batch · time_chunk)``. The batch is processed in fixed-size chunks (the
last one padded, so one compilation serves all) and each chunk is sharded
over a ``jax.sharding.Mesh`` of the devices: one CPU, several GPUs, or the
global devices of several hosts after ``jax.distributed.initialize()``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .config import SimConfig
from .gains import Gains
from .loop import LoopSettings, as_loop, settings_or_ideal
from .metrics import Metrics, empty_stats, finalize_stats, merge_stats, metric_stats
from .params import PlantParams
from .reference_model import ReferenceModel
from .scan import run_loop
from .scenario import Scenario, as_scenario
from .simulate import _loop_inputs, prepare, prepare_batch
from .steps import row_field
from .system import Layout, System, static_config
from .trajectory import Trajectory, is_batched


class SweepResult(NamedTuple):
    """Per-member metrics of a sweep (NumPy, leading axis = batch)."""

    metrics: Metrics  # every field (B, ...)
    diverged_time: np.ndarray  # (B,) first divergence time, inf if none
    seconds: float  # wall time of the sweep
    devices: int  # number of devices the batch was sharded over


def _time_chunk(num_steps: int, requested: int, multiple: int = 1) -> int:
    """Largest divisor of ``num_steps`` that is a multiple of ``multiple`` and not above ``requested``.

    ``multiple`` is the control period in steps: every chunk then starts on a control
    instant. With no such divisor (a horizon that ends inside a period) the horizon is one chunk.
    """
    if num_steps % multiple:
        return num_steps
    largest = max(multiple, min(requested, num_steps) // multiple * multiple)
    return next(size for size in range(largest, 0, -multiple) if num_steps % size == 0)  # ends at `multiple`


def sweep_batch(system: System, static, time_chunk: int, num_chunks: int, gains_batched: bool = False, key=None):
    """Metrics of a batch of closed-loop runs, reduced chunk by chunk inside the scan.

    The batch (``system``'s plants leading with B, and its gains, path and loop where batched)
    runs batch-last inside the scan (see :func:`fjsac_jax.simulate.run_loop`); the metrics of
    each time chunk are vmapped over the members and merged.
    """
    paths = -1 if is_batched(system.trajectory) else None
    system, states = prepare_batch(system, static, gains_batched)
    trajectory = system.trajectory
    stats_of = jax.vmap(metric_stats, in_axes=(None, -1, -1, paths, -1, -1, paths), out_axes=-1)
    loop, key = _loop_inputs(system.loop, key, static, states.diverged.shape[-1])
    system = system._replace(loop=loop)
    layout = Layout(True, gains_batched, paths is not None)

    def chunk(carry, index):
        states, stats = carry
        states, t, u_m, packed = run_loop(system, states, static, time_chunk, index * time_chunk, layout, key)
        y, y_m = row_field(packed, "y")[:, :2], row_field(packed, "y_m")[:, :2]
        deflection = row_field(packed, "q") - row_field(packed, "q_m")
        block = stats_of(t, y, y_m, u_m[:, :2], row_field(packed, "tau"), deflection, trajectory)
        return (states, merge_stats(stats, block)), None

    size = states.diverged.shape[-1]
    stats0 = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a[..., None], a.shape + (size,)), empty_stats(trajectory, states.x.dtype)
    )
    (final, stats), _ = jax.lax.scan(chunk, (states, stats0), jnp.arange(num_chunks))
    metrics = jax.vmap(finalize_stats, in_axes=(-1, -1))(stats, final.diverged)
    return metrics, final.diverged_time


_sweep_chunk = jax.jit(sweep_batch, static_argnames=("static", "time_chunk", "num_chunks", "gains_batched"))


def device_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over ``devices`` (all global devices by default)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("batch",))


class ChunkInfo(NamedTuple):
    """One chunk of a sweep: members ``start:stop`` of the batch."""

    index: int
    start: int
    stop: int


def sweep_chunks(total: int, chunk_size: int, devices: int) -> list[ChunkInfo]:
    """How :func:`sweep` splits ``total`` members: chunks of ``chunk_size`` rounded up to the devices.

    Raises:
        ValueError: for non-positive sizes.
    """
    size = _padded_chunk(total, chunk_size, devices)
    return [ChunkInfo(i, start, min(start + size, total)) for i, start in enumerate(range(0, total, size))]


def _padded_chunk(total: int, chunk_size: int, devices: int) -> int:
    """Members per compiled call: ``chunk_size`` rounded up to the devices, at most the (rounded) total."""
    if total < 1 or chunk_size < 1 or devices < 1:
        raise ValueError(f"total, chunk_size and devices must be >= 1, got {total}, {chunk_size}, {devices}")
    return min(-(-chunk_size // devices) * devices, -(-total // devices) * devices)


def _take(tree, index):
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[index], tree)


def _gather(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree_util.tree_map(np.asarray, tree)


class SweepHooks(NamedTuple):
    """How a sweep meets the outside: chunks already done, and whom it tells of each new one.

    Attributes:
        done: results of chunks finished earlier, by chunk index (see :func:`sweep_chunks`):
            they are not run again (how ``fjsac-sweep --resume`` continues).
        on_chunk: ``callback(chunk, metrics, diverged_time)`` with each newly finished
            chunk's NumPy results (how ``fjsac-sweep`` saves them as it goes).
        progress: ``callback(done, total, seconds)`` after each chunk.
    """

    done: Mapping[int, tuple[Metrics, np.ndarray]] | None = None
    on_chunk: Callable[[ChunkInfo, Metrics, np.ndarray], None] | None = None
    progress: Callable[[int, int, float], None] | None = None


def sweep(
    plants: PlantParams | Scenario,
    gains: Gains,
    config: SimConfig = SimConfig(),
    *,
    trajectory: Trajectory | None = None,
    reference: ReferenceModel | None = None,
    gains_batched: bool = False,
    chunk_size: int = 256,
    time_chunk: int = 1000,
    mesh: Mesh | None = None,
    hooks: SweepHooks = SweepHooks(),
) -> SweepResult:
    """SPEC §7 metrics and divergence of every member of a plant batch.

    Args:
        plants: batched plants (leading axis B; see :func:`plant_batch`), or a :class:`Scenario`
            (plants and paths, one per member).
        gains: one gain set, or batched (B, ...) with ``gains_batched=True``.
        config: simulation settings (``save_every`` is ignored: metrics use every step).
        trajectory: desired path (the square by default), or one per member (a batched
            :class:`Trajectory`, see :func:`stack_trajectories`).
        reference: traced reference model (default from ``config``).
        gains_batched: whether gains carry the batch axis.
        chunk_size: members per compiled call (rounded up to a multiple of the devices).
        time_chunk: steps per metric reduction inside the scan (memory ∝ chunk_size · time_chunk).
        mesh: device mesh with a ``"batch"`` axis; all devices by default.
        hooks: chunks done before, and the callbacks of each new chunk and of the progress
            (:class:`SweepHooks`).

    Returns:
        A :class:`SweepResult` of NumPy arrays; diverged members report inf metrics.

    Raises:
        ValueError: on invalid inputs (as :func:`simulate_batch`) or a bad chunk size.

    Example:
        >>> import fjsac_jax as fj
        >>> res = fj.sweep(fj.plant_batch(stiffness=[100.0, 500.0]), fj.paper_gains())
        >>> res.metrics.corner_overshoots.shape
        (2, 3)
    """
    if not isinstance(chunk_size, int) or chunk_size < 1 or not isinstance(time_chunk, int) or time_chunk < 1:
        raise ValueError(f"chunk_size and time_chunk must be integers >= 1, got {chunk_size}, {time_chunk}")
    whole, key, config, static = _whole_system(plants, gains, config, trajectory, reference, gains_batched)
    mesh = mesh if mesh is not None else device_mesh()
    n_dev = mesh.devices.size
    total = int(np.shape(whole.plant.stiffness)[0])
    chunks = sweep_chunks(total, chunk_size, n_dev)
    size = _padded_chunk(total, chunk_size, n_dev)
    tc = _time_chunk(config.num_steps, time_chunk, config.control_every)
    shard = NamedSharding(mesh, PartitionSpec("batch"))
    plan = _Plan(static, gains_batched, total, size, tc, config.num_steps // tc, shard)
    t0 = time.perf_counter()
    metrics, dtime = _run_chunks(whole, key, plan, chunks, hooks)
    return SweepResult(metrics, dtime, time.perf_counter() - t0, n_dev)


class _Plan(NamedTuple):
    """How a sweep's members run: the program, the batch layout, the padded chunk, the time chunks, the devices."""

    static: object
    gains_batched: bool
    total: int  # members
    size: int  # members per compiled call (padded)
    time_chunk: int  # steps per metric reduction
    time_chunks: int
    shard: NamedSharding


def _run_chunks(whole: System, key, plan: _Plan, chunks, hooks: SweepHooks):
    """The metrics and divergence times of every member, chunk by chunk (those in ``hooks.done`` not run again)."""
    done, on_chunk, progress = dict(hooks.done or {}), hooks.on_chunk, hooks.progress
    metrics_parts, time_parts = [], []
    t0 = time.perf_counter()
    for chunk in chunks:
        if chunk.index in done:
            m, dtime = done[chunk.index]
        else:
            idx = np.minimum(np.arange(chunk.start, chunk.start + plan.size), plan.total - 1)  # pad: the last member
            system, chunk_key = _chunk_system(whole, key, plan.static, plan.gains_batched, plan.total, idx, plan.shard)
            m, dtime = _gather(_sweep_chunk(system, plan.static, plan.time_chunk, plan.time_chunks, plan.gains_batched,
                                            chunk_key))
            keep = chunk.stop - chunk.start
            m, dtime = _take(m, slice(0, keep)), np.asarray(dtime[:keep])
            if on_chunk is not None:
                on_chunk(chunk, m, dtime)
        metrics_parts.append(m)
        time_parts.append(dtime)
        if progress is not None:
            progress(chunk.stop, plan.total, time.perf_counter() - t0)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *metrics_parts), np.concatenate(time_parts)


def _whole_system(plants, gains, config: SimConfig, trajectory, reference, gains_batched: bool):
    """``(system, key, config, static)`` of every member: the scenario read, its loop resolved, its inputs checked."""
    config = config.replace(save_every=1, record_gains=False)
    scenario = as_scenario(plants, trajectory)
    config, loop, realistic = as_loop(scenario.loop, config).resolve(config)
    plants, gains, trajectory, reference = prepare(
        scenario.plant, gains, config, scenario.trajectory, reference, batch=True, gains_batched=gains_batched
    )
    static = static_config(config, realistic=realistic, plant=plants)
    whole = System(plants, gains, reference, trajectory, config.dt, config.divergence_bound, loop)
    return whole, scenario.key, config, static


def _chunk_system(whole: System, key, static, gains_batched: bool, total: int, idx: np.ndarray, shard):
    """The members ``idx`` of the sweep's system (and their keys), placed on the devices by ``shard``."""
    plants = jax.device_put(_take(whole.plant, idx), shard)
    gains = jax.device_put(_take(whole.gains, idx), shard) if gains_batched else whole.gains
    paths = jax.device_put(_take(whole.trajectory, idx), shard) if is_batched(whole.trajectory) else whole.trajectory
    loop = chunk_key = None
    if static.realistic:  # per-member loops and keys (a Scenario's), or the ideal loop's
        loop, chunk_key = _chunk_loop(whole.loop, key, total, idx, shard)
    return whole._replace(plant=plants, gains=gains, trajectory=paths, loop=loop), chunk_key


def _chunk_loop(loop: LoopSettings | None, key, total: int, idx: np.ndarray, shard):
    """The loops and keys of a chunk's members (each its own, or the shared loop, or the ideal loop), placed."""
    loop_all = settings_or_ideal(loop)
    if np.ndim(loop_all.noise_pos) == 0:
        loop_all = LoopSettings(*(np.broadcast_to(np.asarray(v), (total,) + np.shape(v)) for v in loop_all))
    key_all = np.zeros((total, 2), np.uint32) if key is None else np.asarray(key)
    return jax.device_put(_take(loop_all, idx), shard), jax.device_put(_take(key_all, idx), shard)
