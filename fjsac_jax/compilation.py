"""XLA compilations: a persistent cache for repeat runs, and a counter to check a loop compiles once."""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import re
import warnings
from collections.abc import Iterator
from pathlib import Path

import jax

#: Environment variable that moves the command-line tools' compilation cache; ``off`` turns it off.
CACHE_ENV = "FJSAC_CACHE_DIR"
#: Values of :data:`CACHE_ENV` that turn the cache off.
CACHE_OFF = ("off", "0", "none", "false", "no")


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/fjsac_jax/xla`` (``~/.cache/fjsac_jax/xla`` without it)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "fjsac_jax" / "xla"


def use_compilation_cache(path: str | os.PathLike[str] | None = None) -> Path | None:
    """Keep compiled XLA programs on disk, so a repeat run with the same shapes skips compiling.

    Every command-line tool calls this first. A second ``fjsac-tune`` with the
    same settings then loads its programs (simulator, gradient, sweeps) instead
    of compiling them; only tracing remains.

    Args:
        path: the cache folder. By default ``$FJSAC_CACHE_DIR``; else the folder JAX was
            already given (``JAX_COMPILATION_CACHE_DIR``); else :func:`default_cache_dir`.
            ``FJSAC_CACHE_DIR=off`` turns the cache off.

    Returns:
        The folder in use, or None when the cache is off (or the folder cannot be created:
        a warning says so and the run goes on without it).
    """
    if path is None:
        env = os.environ.get(CACHE_ENV)
        if env is not None and env.strip().lower() in CACHE_OFF + ("",):
            return None
        path = env or jax.config.jax_compilation_cache_dir or default_cache_dir()
    folder = Path(path).expanduser()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        warnings.warn(f"compilation cache off: cannot create {folder} ({exc}); set {CACHE_ENV} to move it",
                      stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Cache every program that takes noticeable time to compile (JAX's default is 1 s).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    return folder

_COMPILING = re.compile(r"^Compiling (?:jit|pmap)\(([^)]*)\)")


class _Counter(logging.Handler):
    def __init__(self, counts: collections.Counter):
        super().__init__(level=logging.DEBUG)
        self.counts = counts

    def emit(self, record: logging.LogRecord) -> None:
        match = _COMPILING.match(record.getMessage())
        if match:
            self.counts[match.group(1)] += 1


@contextlib.contextmanager
def count_compilations() -> Iterator[collections.Counter]:
    """Count the XLA compilations started inside the block, by jitted function name.

    Uses JAX's ``jax_log_compiles`` messages, which it keeps out of the log
    while counting (the previous setting is restored afterwards).

    Example:
        >>> with count_compilations() as counts:  # doctest: +SKIP
        ...     f = jax.jit(lambda x: x + 1); f(1.0); f(2.0)
        >>> counts["<lambda>"]  # doctest: +SKIP
        1
    """
    counts: collections.Counter = collections.Counter()
    logger = logging.getLogger("jax._src.interpreters.pxla")
    handler = _Counter(counts)
    previous = (jax.config.jax_log_compiles, logger.propagate, logger.level)
    jax.config.update("jax_log_compiles", True)
    logger.addHandler(handler)
    logger.propagate = False
    logger.setLevel(logging.DEBUG)
    try:
        yield counts
    finally:
        logger.removeHandler(handler)
        jax.config.update("jax_log_compiles", previous[0])
        logger.propagate, _ = previous[1], logger.setLevel(previous[2])
