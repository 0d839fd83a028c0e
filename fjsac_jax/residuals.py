"""Residual analysis of an identification, as system-identification tools report it (MATLAB's ``resid``).

For each predicted column, the residual's autocorrelation ``ρ_ee(k)`` for lags
``k = 0 … L`` and its cross-correlation ``ρ_eu(k)`` with each input ``u`` (the
logged torques) for lags ``−L … L`` (``k > 0``: the input leads). Correlations are
taken inside the fit's windows only (a window's residual does not continue into the
next one) and with each window's mean removed.

A model that has captured the dynamics leaves a residual that is white and not
correlated with past inputs. The bounds are the 99 % intervals: ``2.58 / √N`` for
the autocorrelation; for the cross-correlation Bartlett's
``2.58 √(Σ_j ρ_ee(j) ρ_uu(j) / N)``, which stays honest when the residual is coloured
(a slowly varying torque would otherwise make any small residual drift look
significant). In closed loop the residual leads the input through the controller,
so only lags ``k > 0`` (input before residual) indicate unmodelled dynamics.
A flag is raised where a correlation is outside its bound *and* above
:data:`PRACTICAL` in size: with thousands of samples a statistically significant
correlation of 0.05 explains a quarter of a per cent of the residual's variance and
changes no estimate.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: The 99 % two-sided normal quantile of the bounds.
Z99 = 2.576
#: A correlation smaller than this is reported but not warned about.
PRACTICAL = 0.2


def _demeaned(a: np.ndarray, mask: np.ndarray) -> np.ndarray:
    count = np.maximum(np.sum(mask, axis=1, keepdims=True), 1)
    mean = np.sum(a * mask, axis=1, keepdims=True) / count
    return (a - mean) * mask


def _lagged(a: np.ndarray, b: np.ndarray, mask: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """Σ_w Σ_i a[w, i] b[w, i + k] over the pairs inside a window, per lag k (either sign)."""
    out = []
    size = a.shape[1]
    for k in lags:
        if k >= 0:
            out.append(np.sum(a[:, : size - k] * b[:, k:] * mask[:, : size - k] * mask[:, k:]))
        else:
            out.append(np.sum(a[:, -k:] * b[:, : size + k] * mask[:, -k:] * mask[:, : size + k]))
    return np.asarray(out)


def correlation_analysis(residuals: np.ndarray, mask: np.ndarray, columns: list[str], inputs: np.ndarray,
                         input_names: list[str], max_lag: int = 25) -> dict[str, Any]:
    """Auto- and cross-correlations of windowed residuals, their bounds and flags.

    Args:
        residuals: (G, S, C) residuals of G windows of S samples.
        mask: (G, S) 1 where a sample is real.
        columns: the C column names.
        inputs: (G, S, I) the inputs at the same samples.
        input_names: the I input names.
        max_lag: the largest lag, in samples.

    Returns:
        A dict per column with the lags, ``autocorrelation``, ``cross_correlation`` (per input),
        their bounds, and ``flags``: plain sentences where a correlation is both significant and large.
    """
    mask = np.asarray(mask, float)
    n = float(np.sum(mask))
    max_lag = int(max(1, min(max_lag, residuals.shape[1] // 4)))
    auto_lags, cross_lags = np.arange(max_lag + 1), np.arange(-max_lag, max_lag + 1)
    out: dict[str, Any] = {"lags": auto_lags.tolist(), "cross_lags": cross_lags.tolist(), "samples": int(n),
                           "columns": {}}
    us = [_demeaned(inputs[..., j], mask) for j in range(inputs.shape[-1])]
    rho_uu = [_lagged(u, u, mask, auto_lags) / max(_lagged(u, u, mask, [0])[0], 1e-300) for u in us]
    for c, name in enumerate(columns):
        e = _demeaned(residuals[..., c], mask)
        ee0 = max(_lagged(e, e, mask, [0])[0], 1e-300)
        rho_ee = _lagged(e, e, mask, auto_lags) / ee0
        auto_bound = Z99 / np.sqrt(n)
        entry = {"autocorrelation": rho_ee.tolist(), "autocorrelation_bound": auto_bound, "cross": {},
                 "flags": []}
        beyond = np.abs(rho_ee[1:]) > auto_bound
        worst = int(np.argmax(np.abs(rho_ee[1:]))) + 1
        entry["autocorrelation_outside"] = int(np.sum(beyond))
        if beyond.any() and abs(rho_ee[worst]) > PRACTICAL:
            entry["flags"].append(f"{name}: the residual is not white (autocorrelation {rho_ee[worst]:+.2f} at lag "
                                  f"{worst}; bound ±{auto_bound:.3f}): the model leaves structure in it")
        for u, rho_u, uname in zip(us, rho_uu, input_names, strict=True):
            uu0 = max(_lagged(u, u, mask, [0])[0], 1e-300)
            rho_eu = _lagged(u, e, mask, cross_lags) / np.sqrt(ee0 * uu0)  # Σ u(t) e(t + k): u leads by k
            # Bartlett: var ρ_eu(k) ≈ (1/N) Σ_j ρ_ee(j) ρ_uu(j), both sides of j.
            bound = Z99 * np.sqrt(max(1.0 + 2.0 * float(np.sum(rho_ee[1:] * rho_u[1:])), 1.0) / n)
            entry["cross"][uname] = {"correlation": rho_eu.tolist(), "bound": bound}
            leading = cross_lags > 0
            values = np.where(leading, np.abs(rho_eu), 0.0)
            k = int(np.argmax(values))
            if values[k] > bound and values[k] > PRACTICAL:
                entry["flags"].append(f"{name}: the residual follows the torque {uname} {cross_lags[k]} samples "
                                      f"earlier (correlation {rho_eu[k]:+.2f}; bound ±{bound:.3f}): dynamics the "
                                      "model lacks (friction, a wrong inertia)")
        out["columns"][name] = entry
    out["flags"] = [f for entry in out["columns"].values() for f in entry["flags"]]
    return out


def window_series(values: np.ndarray, size: int, count: int) -> np.ndarray:
    """A (N, I) series cut like the fit's windows: (count, size, I), padded with its last value."""
    need = count * size
    if values.shape[0] < need:
        values = np.concatenate([values, np.repeat(values[-1:], need - values.shape[0], axis=0)])
    return values[:need].reshape((count, size) + values.shape[1:])
