"""Values from command-line text that the library and the commands share: stiffness lists, the loop, the arm.

The commands (:mod:`fjsac_jax.commands`, ``fjsac-tune``) add the flags; what the flags' text means
lives here, so a library room (the tuning spec, a run) reads the same values without importing
the command layer.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from .loop import LoopSpec, loop_settings
from .params import PlantParams, default_plant, load_plant


def parse_sigmas(text: str, flag: str, names: tuple[str, ...]) -> dict[str, float]:
    """``"a=S,b=S"`` → ``{"a": S, "b": S}`` for a flag of standard deviations (each name at most ``names``).

    Raises:
        ValueError: naming the flag and the item, for an unknown name or a σ that is not a number >= 0.
    """
    out = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        name = name.strip()
        try:
            sigma = float(value)
        except ValueError:
            sigma = float("nan")
        if not sep or name not in names or not (math.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"{flag} item {item!r}: expected {', '.join(f'{n}=S' for n in names)} with S >= 0")
        out[name] = sigma
    return out


def _positive_numbers(text: str, flag: str, count: tuple[int, ...]) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in count or not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"{flag} {text!r}: expected {' or '.join(map(str, count))} numbers > 0")
    return values


def loop_from_args(args, dt: float) -> tuple[LoopSpec, jax.Array]:
    """The flags of :func:`add_loop_options` as ``(loop, key)`` (a control rate of one step per dt: the ideal rate).

    Raises:
        ValueError: naming the flag, for a malformed or out-of-range value.
    """
    kwargs: dict = {}
    if args.noise:
        for name, sigma in parse_sigmas(args.noise, "--noise", ("pos", "vel", "motor_vel")).items():
            kwargs[f"noise_{name}"] = sigma
    if args.disturbance:
        sigma, sep, hold = args.disturbance.partition(":")
        try:
            s, tc = float(sigma), float(hold)
        except ValueError:
            s = tc = float("nan")
        if not sep or not (math.isfinite(s) and s >= 0 and math.isfinite(tc) and tc > 0):
            raise ValueError(f"--disturbance {args.disturbance!r}: expected S:TAU with σ S >= 0 N·m and TAU > 0 s")
        kwargs.update(disturbance=s, disturbance_time=tc)
    if args.torque_limit:
        kwargs["torque_limit"] = _positive_numbers(args.torque_limit, "--torque-limit", (1, 2))
        if len(kwargs["torque_limit"]) == 1:
            kwargs["torque_limit"] = kwargs["torque_limit"][0]
    period = None
    if args.control_rate is not None:
        if not (math.isfinite(args.control_rate) and args.control_rate > 0):
            raise ValueError(f"--control-rate must be a rate > 0 Hz, got {args.control_rate}")
        ratio = 1.0 / args.control_rate / dt
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise ValueError(f"--control-rate {args.control_rate:g} Hz: 1/HZ must be a whole multiple of dt = {dt:g} s "
                             f"(allowed: {1 / dt:g} Hz divided by a whole number)")
        period = round(ratio) * dt if round(ratio) > 1 else None
    if args.delay < 0:
        raise ValueError(f"--delay must be a whole number of control periods >= 0, got {args.delay}")
    loop = LoopSpec(period, args.delay, bool(getattr(args, "hold_command", False)),
                    loop_settings(**kwargs) if kwargs else None)
    return loop, jax.random.PRNGKey(args.seed)


def plant_from_option(path: str | None) -> PlantParams:
    """The ``--plant`` file's arm, or the SPEC §1 arm without one."""
    return load_plant(path) if path else default_plant()


def parse_k_list(text: str) -> list[float]:
    """``"A:B:N"`` (N values geometrically spaced in [A, B]) or ``"k1,k2,..."``.

    Raises:
        ValueError: on malformed text or non-positive values.
    """
    text = text.strip()
    try:
        if ":" in text:
            a, b, n = text.split(":")
            a, b, n = float(a), float(b), int(n)
            if n < 1 or not 0 < a <= b:
                raise ValueError
            values = np.geomspace(a, b, n).tolist() if n > 1 else [a]
        else:
            values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise ValueError(f"stiffness list {text!r}: use 'A:B:N' (N log-spaced values) or 'k1,k2,...'") from None
    if not values or min(values) <= 0 or not all(np.isfinite(values)):
        raise ValueError(f"stiffness values must be finite and > 0, got {text!r}")
    return values


def parse_k_range(text: str) -> tuple[float, float]:
    """``"LO:HI"`` with 0 < LO < HI.

    Raises:
        ValueError: on malformed text or a bad range.
    """
    lo_text, sep, hi_text = text.partition(":")
    try:
        lo, hi = float(lo_text), float(hi_text)
    except ValueError:
        lo = hi = float("nan")
    if not sep or not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"--k-range takes LO:HI with 0 < LO < HI [N·m/rad], got {text!r}")
    return lo, hi
