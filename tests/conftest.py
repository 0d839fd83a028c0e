import jax
import numpy as np
import pytest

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
