"""Which of the transmission's terms (SPEC §1b) a log supports: backward selection by a robust Wald test.

Every candidate term (a stiffening spring, joint damping, bearing friction; each may be 0) is
fitted beside the parameters that are always fitted; a term stays where its estimate is
``z = value / SE ≥`` :data:`Z_KEEP` standard errors above 0, the standard error being the
fit's: the larger of the cluster-robust one (it holds when the residuals are coloured, as they
are on a real loop's log) and the noise model's, which carries the motor encoders' noise in
through the drive (``docs/identification.md``). The terms that fall short are dropped together
and the rest refitted, until every kept term passes. The test is one-sided, since a loss is ≥ 0:
under a lossless arm a term's z is about standard normal or narrower (its spread was 0.51 over
120 link-side tests on disturbed-loop logs, none above 2.5), so a term passes by chance with
probability at most 1.3e-3 at 3 SE. The motors' Coulomb friction, tested from the motor
equation with errors of its own (their null spread 1.17), keeps the stricter
:data:`Z_KEEP_MOTOR` (``docs/transmission.md``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

#: A link-side candidate term is kept when its estimate is at least this many standard errors above 0.
Z_KEEP = 3.0
#: The same for the motors' Coulomb friction (instrumental variables on the motor equation).
Z_KEEP_MOTOR = 4.0


def wald_z(value: float, std_error: float) -> float:
    """The one-sided Wald statistic ``value / SE`` of a term that may be 0 (0 where the SE is not finite)."""
    return float(value / std_error) if np.isfinite(std_error) and std_error > 0 else 0.0


def select_terms(fit: Callable[[list[str], dict[str, float]], Any], names: list[str], candidates: list[str],
                 threshold: float = Z_KEEP, progress: Callable[[str], None] | None = None):
    """Backward selection of ``candidates`` beside ``names``.

    Args:
        fit: ``fit(names, start) -> result`` with ``result.values`` and ``result.std_errors`` in the
            order of ``names``; ``start`` maps a name to a starting value (from the last fit).
        names: the parameters always fitted.
        candidates: the terms to test (each may be 0).
        threshold: the z a kept term needs.
        progress: called with a line per fit.

    Returns:
        ``(kept, tests, result)``: the kept candidates, one dict per candidate (``value``,
        ``std_error``, ``z`` of the last fit that had it, ``kept``) and the last fit's result
        (on ``names + kept``; None when nothing is left to fit).
    """
    current, start, tests = list(candidates), {}, {}
    while True:
        result = fit(names + current, start)
        values = dict(zip(names + current, np.asarray(result.values, float).tolist(), strict=True))
        errors = dict(zip(names + current, np.asarray(result.std_errors, float).tolist(), strict=True))
        for name in current:
            tests[name] = {"value": values[name], "std_error": errors[name], "z": wald_z(values[name], errors[name])}
        passed = [n for n in current if tests[n]["z"] >= threshold]
        if progress is not None and current:
            progress("terms tested (z = estimate / standard error, kept from " + f"{threshold:g}): " + ", ".join(
                f"{n} z {tests[n]['z']:.1f}" for n in current))
        if passed == current:
            break
        if not names and not passed:
            current, result = [], None
            break
        current, start = passed, {n: v for n, v in values.items() if n in names or n in passed}
    for name in candidates:
        tests[name]["kept"] = name in current
    return current, [dict(name=n, **tests[n]) for n in candidates], result
