"""Count XLA compilations, to check that a loop compiles its step once."""

from __future__ import annotations

import collections
import contextlib
import logging
import re
from collections.abc import Iterator

import jax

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
