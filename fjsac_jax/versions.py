"""The versions of the packages and the machine that every saved result records."""

from __future__ import annotations

import platform

import numpy as np


def versions() -> dict[str, str]:
    """Versions of the packages and the machine, for the saved results."""
    import jax
    import matplotlib
    import optax

    import fjsac_jax

    return {
        "fjsac_jax": fjsac_jax.__version__, "jax": jax.__version__, "optax": optax.__version__,
        "numpy": np.__version__, "matplotlib": matplotlib.__version__,
        "python": platform.python_version(), "platform": platform.platform(),
        "devices": [str(d) for d in jax.devices()],
        **_optional_versions(),
    }


def _optional_versions() -> dict[str, str]:
    """Versions of the optional packages that are installed (pycma, Optuna)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("cma", "optuna"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out
