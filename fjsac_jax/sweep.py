"""Robustness sweeps: metrics of many closed-loop runs without keeping trajectories.

Each member's SPEC §7 metrics are reduced inside the scan, one time chunk at a
time (:mod:`fjsac_jax.metrics` statistics merge associatively), so memory is
``O(batch · time_chunk)``. The batch is processed in fixed-size chunks (the
last one padded, so one compilation serves all) and each chunk is sharded
over a ``jax.sharding.Mesh`` of the devices: one CPU, several GPUs, or the
global devices of several hosts after ``jax.distributed.initialize()``.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .config import SimConfig
from .gains import Gains
from .metrics import Metrics, empty_stats, finalize_stats, merge_stats, metric_stats
from .params import PlantParams
from .reference_model import ReferenceModel
from .simulate import prepare, prepare_member, run_loop, static_config
from .trajectory import Trajectory


class SweepResult(NamedTuple):
    """Per-member metrics of a sweep (NumPy, leading axis = batch)."""

    metrics: Metrics  # every field (B, ...)
    diverged_time: np.ndarray  # (B,) first divergence time, inf if none
    seconds: float  # wall time of the sweep
    devices: int  # number of devices the batch was sharded over


def _time_chunk(num_steps: int, requested: int) -> int:
    """Largest divisor of ``num_steps`` not above ``requested``."""
    for size in range(min(requested, num_steps), 0, -1):
        if num_steps % size == 0:
            return size
    return 1


def sweep_member(
    plant: PlantParams,
    gains: Gains,
    reference: ReferenceModel,
    trajectory: Trajectory,
    dt: jax.Array,
    bound: jax.Array,
    static,
    time_chunk: int,
    num_chunks: int,
):
    """Metrics of one closed-loop run, reduced chunk by chunk inside the scan."""
    plant, gains, reference, trajectory, dt, bound, state = prepare_member(
        plant, gains, reference, trajectory, dt, bound, static
    )

    def chunk(carry, index):
        state, stats = carry
        state, rows = run_loop(
            plant, gains, reference, trajectory, dt, bound, state, static, time_chunk, index * time_chunk
        )
        t, y, y_m, x_rd, tau, q, q_m, _k = rows
        block = metric_stats(t, y[:, :2], y_m[:, :2], x_rd, tau, q - q_m, trajectory)
        return (state, merge_stats(stats, block)), None

    stats0 = empty_stats(trajectory, state.x.dtype)
    (final, stats), _ = jax.lax.scan(chunk, (state, stats0), jnp.arange(num_chunks))
    return finalize_stats(stats, final.diverged), final.diverged_time


@functools.partial(jax.jit, static_argnames=("static", "time_chunk", "num_chunks", "gains_batched"))
def _sweep_chunk(plants, gains, reference, trajectory, dt, bound, static, time_chunk, num_chunks, gains_batched):
    fn = functools.partial(sweep_member, static=static, time_chunk=time_chunk, num_chunks=num_chunks)
    in_axes = (0, 0 if gains_batched else None, None, None, None, None)
    return jax.vmap(fn, in_axes=in_axes)(plants, gains, reference, trajectory, dt, bound)


def device_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over ``devices`` (all global devices by default)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("batch",))


def _take(tree, index):
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[index], tree)


def _gather(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree_util.tree_map(np.asarray, tree)


def sweep(
    plants: PlantParams,
    gains: Gains,
    config: SimConfig = SimConfig(),
    *,
    trajectory: Trajectory | None = None,
    reference: ReferenceModel | None = None,
    gains_batched: bool = False,
    chunk_size: int = 256,
    time_chunk: int = 1000,
    mesh: Mesh | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> SweepResult:
    """SPEC §7 metrics and divergence of every member of a plant batch.

    Args:
        plants: batched plants (leading axis B; see :func:`plant_batch`).
        gains: one gain set, or batched (B, ...) with ``gains_batched=True``.
        config: simulation settings (``save_every`` is ignored: metrics use every step).
        trajectory: desired path (the square by default).
        reference: traced reference model (default from ``config``).
        gains_batched: whether gains carry the batch axis.
        chunk_size: members per compiled call (rounded up to a multiple of the devices).
        time_chunk: steps per metric reduction inside the scan (memory ∝ chunk_size · time_chunk).
        mesh: device mesh with a ``"batch"`` axis; all devices by default.
        progress: ``callback(done, total, seconds)`` after each chunk.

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
    config = config.replace(save_every=1, record_gains=False)
    plants, gains, trajectory, reference = prepare(
        plants, gains, config, trajectory, reference, batch=True, gains_batched=gains_batched
    )
    mesh = mesh if mesh is not None else device_mesh()
    n_dev = mesh.devices.size
    chunk_size = -(-chunk_size // n_dev) * n_dev
    total = int(np.shape(plants.stiffness)[0])
    chunk_size = min(chunk_size, -(-total // n_dev) * n_dev)
    tc = _time_chunk(config.num_steps, time_chunk)
    static = static_config(config)
    shard = NamedSharding(mesh, PartitionSpec("batch"))
    metrics_parts, time_parts = [], []
    t0 = time.perf_counter()
    for start in range(0, total, chunk_size):
        idx = np.minimum(np.arange(start, start + chunk_size), total - 1)  # pad with the last member
        chunk_plants = jax.device_put(_take(plants, idx), shard)
        chunk_gains = jax.device_put(_take(gains, idx), shard) if gains_batched else gains
        m, dtime = _sweep_chunk(chunk_plants, chunk_gains, reference, trajectory, config.dt,
                                config.divergence_bound, static, tc, config.num_steps // tc, gains_batched)
        m, dtime = _gather((m, dtime))
        keep = min(chunk_size, total - start)
        metrics_parts.append(_take(m, slice(0, keep)))
        time_parts.append(dtime[:keep])
        if progress is not None:
            progress(start + keep, total, time.perf_counter() - t0)
    metrics = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *metrics_parts)
    return SweepResult(metrics, np.concatenate(time_parts), time.perf_counter() - t0, n_dev)
