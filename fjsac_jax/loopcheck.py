"""Does the stated loop explain the log? Sample times against the control rate, and the closed-loop replay.

Two checks an identification runs beside its fit:

* :func:`rate_warnings`: a real-time logger samples at a fixed rate; and where
  the log samples a whole number of times a control period, the held torque
  must stay put between the instants (the change of the logged torque inside a
  period is compared with its change at the instants).
* :func:`replay_check`: the closed loop (gains, path, reference model, control
  period, delay, torque limits) replayed on the fitted plant, without noise,
  from rest, and its residual per logged column. A loop that ran with noise and
  disturbances leaves a residual the replay cannot remove, but a wrong delay,
  path or gain set leaves a larger one. ``delays`` compares candidates: the
  score of each is the mean of ``log`` RMS residual over the columns (unit-free,
  so no column dominates for its units), and the smallest wins.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .identify import LoggedRun, replay_at_delays, to_internal
from .logs import RunLog
from .loop import LoopSpec
from .params import PlantParams

#: The replay explains a log when it leaves at most this many times the sensor noise in the positions.
EXPLAINED = 1.5
#: The candidate delays ``--delay auto`` tries, in control periods.
AUTO_DELAYS = (0, 1, 2, 3, 4)


def rate_warnings(log: RunLog, loop: LoopSpec, dt: float) -> list[str]:
    """Plain warnings where the log's sample times or torque steps contradict the stated control period."""
    steps = np.diff(log.t)
    h = float(np.median(steps))
    out = []
    if not np.allclose(steps, h, rtol=1e-6, atol=1e-9):
        out.append(f"the log's samples are not evenly spaced ({steps.min() * 1e3:g} to {steps.max() * 1e3:g} ms "
                   "apart): a real-time logger samples at a fixed rate; check the log's time column")
    per_period = loop.steps_per_period(dt)
    control_period = per_period * dt
    ratio = h / control_period
    if per_period > 1 and "tau1" in log.columns and "tau2" in log.columns and ratio < 0.75 and \
            _whole(1.0 / ratio):
        per = round(1.0 / ratio)
        tau = np.stack([log.columns["tau1"], log.columns["tau2"]], axis=1)
        change = np.abs(np.diff(tau, axis=0))
        # The phase of the log's first sample within a period is unknown: take the phase at which the
        # torque steps most as the instants.
        index = np.arange(1, len(tau))
        best = max(range(per), key=lambda k: float(np.mean(change[(index - k) % per == 0])))
        at_instant = (index - best) % per == 0
        step, floor = float(np.median(change[at_instant])), float(np.median(change[~at_instant]))
        # Only where the controller's steps stand out of the logged torque's noise can one tell.
        if step > 3.0 * floor:
            stepping = float(np.mean(change[~at_instant] > 0.5 * step))
            if stepping > 0.05:
                out.append(f"the logged torque steps between the control instants of --control-rate "
                           f"{1 / control_period:g} Hz ({100 * stepping:.0f} % of the samples inside a period step "
                           "as much as at an instant): the controller seems to run faster than stated")
    return out


def _whole(x: float) -> bool:
    return x >= 1 - 1e-6 and abs(x - round(x)) < 1e-6 * max(1.0, x)


def replay_check(base: PlantParams, names: list[str], values: np.ndarray, run: LoggedRun,
                 delays: tuple[int, ...] | None = None) -> dict[str, Any]:
    """The closed-loop replay's residual per column on the plant ``values``, for ``run``'s delay or each of ``delays``.

    Returns:
        ``{"candidates": [{"delay", "score", "residual_rms": {column: rms}, "diverged"}], "best": delay}``.
    """
    candidates = []
    u = to_internal(names, np.asarray(values, float))
    delays = delays if delays is not None else (run.loop.delay,)
    # One program for every candidate: the buffer sized for the longest delay, the delay a value.
    replay, columns = replay_at_delays(base, names, run, max(delays))
    for delay in delays:
        sim, diverged = (np.asarray(a) for a in columns(u, np.int32(delay)))
        res = sim - replay.measured
        rms = np.sqrt(np.mean(res**2, axis=0))
        score = math.inf if bool(diverged) else float(np.mean(np.log(np.maximum(rms, 1e-300))))
        candidates.append({"delay": delay, "score": score, "diverged": bool(diverged),
                           "residual_rms": dict(zip(replay.columns, rms.tolist(), strict=True))})
    best = min(candidates, key=lambda c: c["score"])
    return {"candidates": candidates, "best": best["delay"]}


def replay_explains(check: dict[str, Any], delay: int, noise: dict[str, float]) -> bool:
    """Whether the replay with ``delay`` leaves at most :data:`EXPLAINED` times the sensor ``noise`` in its columns.

    ``noise``: the noise level per column a fit estimated (the positions, for the link side).
    A first screen: where it passes, the loop may have run without noise or disturbances that
    matter, and the closed-loop replay (consistent for such a log, and using every column)
    would be the more precise fit; its own residuals and estimate then decide.
    """
    stated = [c for c in check["candidates"] if c["delay"] == delay][0]
    cols = [c for c in noise if c in stated["residual_rms"]]
    return not stated["diverged"] and bool(cols) and all(
        stated["residual_rms"][c] <= EXPLAINED * noise[c] for c in cols)


def replay_rejected(names: list[str], shooting: tuple[np.ndarray, np.ndarray], replay_values: np.ndarray,
                    residuals: np.ndarray, columns: list[str]) -> str | None:
    """Why the replay's fit is not to be kept over the shooting fit, or None.

    The replay is consistent only where the loop ran without noise that matters. Then its
    residuals in the positions are white, and its estimate agrees with the shooting one
    (which is consistent either way) within 3 of the shooting's standard errors: a
    Hausman-type test, the replay's own errors being far smaller.

    Args:
        names: the fitted parameters.
        shooting: the shooting fit's values and standard errors.
        replay_values: the replay's estimate.
        residuals: (N, C) the replay's residuals at its estimate, for ``columns``.
        columns: the logged columns.
    """
    from .residuals import correlation_analysis

    positions = [i for i, c in enumerate(columns) if c in ("x", "y", "q1", "q2")]
    if positions:
        analysis = correlation_analysis(residuals[None][..., positions], np.ones((1, residuals.shape[0])),
                                        [columns[i] for i in positions], np.zeros((1, residuals.shape[0], 0)), [])
        if analysis["flags"]:
            return "the replay's residual has structure (" + analysis["flags"][0] + ")"
    values, errors = shooting
    for name, a, b, se in zip(names, values, replay_values, errors, strict=True):
        if abs(b - a) > 3.0 * se:
            return (f"the replay's {name} {b:.5g} is {abs(b - a) / se:.1f} standard errors from the shooting "
                    f"estimate {a:.5g}: the loop had noise the replay cannot reproduce")
    return None
