import os
import tempfile

# One persistent XLA compilation cache for the whole run, shared by the pytest-xdist workers
# and the subprocesses the tests start (they inherit the environment): a test that builds a
# program another test already compiled (a new closure over the same simulator) loads it
# instead of compiling it again. Set FJSAC_TEST_CACHE to choose the folder.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ.get("FJSAC_TEST_CACHE") or os.path.join(
    tempfile.gettempdir(), f"fjsac-jax-test-xla-cache-{os.getuid()}"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402  (after the cache settings, which JAX reads at import)
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

#: Agreement of the JAX rollout with the NumPy reference on the paper cases [m].
REFERENCE_TOL = 1e-6
#: Round-off level for float64 identities.
EXACT_TOL = 1e-10


def assert_tree_allclose(a, b, atol=EXACT_TOL, rtol=0.0):
    """Assert two pytrees have the same structure and close leaves."""
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb, f"tree structures differ: {ta} vs {tb}"
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=rtol)


@pytest.fixture
def tree_allclose():
    return assert_tree_allclose
