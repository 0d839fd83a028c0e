"""Use every CPU core: one JAX CPU device per core, so batches shard across them.

XLA runs one program on one CPU device mostly on one core. :func:`fjsac_jax.sweep`
splits its batch over ``jax.devices()``, so exposing one CPU device per core
turns the idle cores into throughput (on the 2-core benchmark machine a
256-member sweep runs about 1.8× faster). It has to happen before JAX runs
anything.
"""

from __future__ import annotations

import os

import jax


def use_cpu_cores(count: int | None = None) -> int:
    """Expose ``count`` CPU devices (default: one per core); call right after ``import jax``.

    Has no effect on where GPU or TPU work runs; on such a machine the CPU
    devices are only used when asked for.

    Args:
        count: number of CPU devices, ``None`` for ``os.cpu_count()``.

    Returns:
        The number of CPU devices requested; with ``count=None`` after JAX has
        started, the number it already has (the call is then a no-op).

    Raises:
        ValueError: if ``count`` is not a positive integer, or is given after
            JAX has run a computation (the device count is fixed from then on).

    Example:
        >>> import jax, fjsac_jax as fj  # doctest: +SKIP
        >>> fj.use_cpu_cores()  # doctest: +SKIP
        2
    """
    n = (os.cpu_count() or 1) if count is None else count
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"count must be a positive integer or None, got {count!r}")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError as exc:
        have = len(jax.devices("cpu"))
        if count is None or count == have:  # nothing to change: keep what JAX already has
            return have
        raise ValueError(
            "use_cpu_cores() must be called before JAX runs any computation "
            "(call it right after importing jax and fjsac_jax)"
        ) from exc
    return n
