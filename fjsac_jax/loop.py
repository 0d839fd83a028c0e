"""The loop's non-idealities: sensor noise, an input disturbance, torque limits, sampled control with delay.

SPEC §6 simulates a perfect loop: the controller sees the exact state every
step and the motors give any torque asked for. :class:`LoopSettings` holds the
traced numbers of a realistic loop (zero noise and an infinite limit are off);
the control period and the measurement delay shape the program, so they live
in :class:`fjsac_jax.SimConfig` (``control_period``, ``delay``). What each one
does, as implemented (``docs/loop.md`` has the equations):

* **Measurement noise.** At every control instant ``c`` the controller
  measures ``ỹ = y + [σ_p ν_p; σ_v ν_v]`` (end-effector position and velocity)
  and ``q̇̃_m = q̇_m + σ_m ν_m`` (motor velocities, used by K_v), with ν white,
  standard normal; the link angles and rates it needs for ``J(q)`` and
  ``K_v (q̇ − q̇_m)`` are exact.
* **Input disturbance.** A joint torque ``d = σ_d ν_d``, drawn afresh every
  ``disturbance_time`` seconds and held in between, added at the plant.
* **Torque limits.** The motors apply ``clip(τ, −τ_max, τ_max)``; the
  adaptation is not told (it sees only its own tracking error, as a real SAC
  loop would), so σ's leakage is what keeps its gains bounded while a motor
  saturates.
* **Sampled control.** The controller runs every ``control_period = N dt``:
  it reads the measurement taken ``delay`` periods earlier, updates its
  integrals by the Tustin rule at step ``N dt`` and its torque is held
  (zero-order) until the next instant. The reference model is the
  controller's own, exact at the sampling instants.

The random draws come from a ``jax.random`` key, an input of the rollout:
``vmap`` over keys is a Monte-Carlo run, and a fixed key gives the same
numbers on every run and device count. :func:`loop_draws` returns the very
draws a rollout uses, for checking against an independent implementation.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry_2x32
from jax.typing import ArrayLike

from ._validate import is_traced

#: How long a disturbance draw is held unless said otherwise [s].
DISTURBANCE_TIME = 0.05


class LoopSettings(NamedTuple):
    """The traced part of a realistic loop (a pytree; all zero and an infinite limit is the ideal loop)."""

    noise_pos: jax.Array  # () σ of the measured end-effector position [m]
    noise_vel: jax.Array  # () σ of the measured end-effector velocity [m/s]
    noise_motor_vel: jax.Array  # () σ of the measured motor velocities [rad/s]
    disturbance: jax.Array  # () σ of each joint's input disturbance torque [N·m]
    disturbance_time: jax.Array  # () how long each disturbance draw is held [s]
    torque_limit: jax.Array  # (2,) |τ_i| at the plant at most this [N·m]; inf: no limit


def loop_settings(
    noise_pos: ArrayLike = 0.0,
    noise_vel: ArrayLike = 0.0,
    noise_motor_vel: ArrayLike = 0.0,
    disturbance: ArrayLike = 0.0,
    disturbance_time: ArrayLike = DISTURBANCE_TIME,
    torque_limit: ArrayLike = math.inf,
) -> LoopSettings:
    """Loop settings, checked when concrete (the defaults are the ideal loop).

    Example:
        >>> s = loop_settings(noise_pos=1e-3, torque_limit=30.0)
        >>> float(s.torque_limit[1])
        30.0
    """
    return validate_loop(LoopSettings(
        jnp.asarray(noise_pos), jnp.asarray(noise_vel), jnp.asarray(noise_motor_vel), jnp.asarray(disturbance),
        jnp.asarray(disturbance_time), jnp.broadcast_to(jnp.asarray(torque_limit), (2,)),
    ))


def validate_loop(loop: LoopSettings) -> LoopSettings:
    """``loop`` with its checks run where its values are concrete.

    Raises:
        ValueError: for a negative or non-finite σ, a disturbance time ≤ 0, or a torque limit ≤ 0.
    """
    if not isinstance(loop, LoopSettings):
        raise ValueError(f"loop must be LoopSettings (see fjsac_jax.loop_settings), got {type(loop).__name__}")
    if is_traced(loop):
        return loop
    for name in ("noise_pos", "noise_vel", "noise_motor_vel", "disturbance"):
        v = np.asarray(getattr(loop, name), float)
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError(f"{name} must be a finite standard deviation >= 0, got {v.tolist()}")
    tc = np.asarray(loop.disturbance_time, float)
    if not np.all(np.isfinite(tc)) or np.any(tc <= 0):
        raise ValueError(f"disturbance_time must be a finite time > 0 s, got {tc.tolist()}")
    lim = np.asarray(loop.torque_limit, float)
    if lim.shape[-1:] != (2,) or np.any(np.isnan(lim)) or np.any(lim <= 0):
        raise ValueError(f"torque_limit must be > 0 for each joint (inf: none), got {lim.tolist()}")
    return loop


def is_ideal(loop: LoopSettings) -> bool:
    """Whether ``loop`` is concretely the ideal loop's settings (no noise, no disturbance, no limit)."""
    if is_traced(loop):
        return False
    return bool(all(np.all(np.asarray(getattr(loop, n)) == 0)
                    for n in ("noise_pos", "noise_vel", "noise_motor_vel", "disturbance"))
                and np.all(np.isinf(np.asarray(loop.torque_limit))))


@dataclasses.dataclass(frozen=True, eq=False)
class LoopSpec:
    """The loop around the controller, whole: the ideal loop of SPEC §6 is ``LoopSpec()``.

    The control period, the delay and the held command shape the compiled program and go into
    :class:`fjsac_jax.SimConfig` (:meth:`config`); the noise, disturbance and limits are traced
    and go to ``simulate(..., loop=spec.settings)``.

    Attributes:
        control_period: the controller's period [s], a whole number of integration steps longer
            than one; None: every step.
        delay: measurement delay in control periods.
        hold_command: the reference model given the path at the control instants only.
        settings: noise, disturbance and torque limits (None reads as the ideal loop's: none).
    """

    control_period: float | None = None
    delay: int = 0
    hold_command: bool = False
    settings: LoopSettings = None  # type: ignore[assignment]  (filled in by __post_init__)

    def __post_init__(self) -> None:
        """Absent settings (None) are the ideal loop's; given ones are checked when the loop is resolved.

        The ideal loop's are host (NumPy) arrays, so that a ``LoopSpec()`` made at import time (a
        default argument) does not start JAX's backend; a rollout casts them to its float type.
        """
        if self.settings is None:
            object.__setattr__(self, "settings", _IDEAL_ON_HOST)

    def __eq__(self, other: object) -> bool:
        """Equal loops: the same rate, delay, command and settings' values (concrete ones)."""
        return isinstance(other, LoopSpec) and self.to_json() == other.to_json()

    __hash__ = None

    @property
    def ideal(self) -> bool:
        """Whether this is the ideal loop: the controller every step on the exact output, the motors unlimited."""
        return self.control_period is None and not self.delay and is_ideal(self.settings)

    def steps_per_period(self, dt: float) -> int:
        """Integration steps of ``dt`` per control period (1: the controller runs every step)."""
        return steps_per_period(self.control_period, dt)

    def control_rate_hz(self, dt: float) -> float:
        """The controller's rate [Hz] with integration step ``dt`` (``1 / dt`` where it runs every step)."""
        return 1.0 / (self.steps_per_period(dt) * dt)

    @property
    def torque_limit(self) -> tuple[float, float] | None:
        """The motors' limits [N·m], None where they have none."""
        limit = np.asarray(self.settings.torque_limit, float)
        return None if np.all(np.isinf(limit)) else tuple(float(v) for v in limit)

    def resolve(self, config):
        """``(config, settings, realistic)`` of a rollout on this loop.

        ``config`` (a :class:`fjsac_jax.SimConfig`) with the loop's period, delay and held command,
        the checked settings, and whether the program is the sampled loop's (a period longer than
        one step, a delay, noise, a disturbance or a limit) or the ideal loop's (settings None).
        """
        config = self.config(config)
        settings = validate_loop(self.settings)
        realistic = config.control_every > 1 or config.delay > 0 or not is_ideal(settings)
        return config, settings if realistic else None, realistic

    def config(self, config):
        """``config`` (a :class:`fjsac_jax.SimConfig`) with this loop's control period, delay and held command."""
        return config.replace(control_period=self.control_period, delay=self.delay, hold_command=self.hold_command)

    def replace(self, **changes: Any) -> LoopSpec:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def describe(self, dt: float) -> str:
        """One line for a summary: the loop's rate, delay, noise and limits, or "ideal"."""
        if self.ideal:
            return "ideal loop (SPEC §6)"
        s, limit = self.settings, self.torque_limit
        noise = [float(s.noise_pos), float(s.noise_vel), float(s.noise_motor_vel)]
        return ", ".join([
            f"control every {self.steps_per_period(dt) * dt * 1e3:g} ms ({self.control_rate_hz(dt):.6g} Hz)",
            f"delay {self.delay} period(s)",
            *([f"noise pos {noise[0]:g} m, vel {noise[1]:g} m/s, motor vel {noise[2]:g} rad/s"] if any(noise) else []),
            *([f"disturbance {float(s.disturbance):g} N·m held {float(s.disturbance_time):g} s"]
              if float(s.disturbance) else []),
            "no torque limit" if limit is None else f"torque limit {list(limit)} N·m"])

    def to_json(self) -> dict[str, Any]:
        """JSON-ready: ``settings`` (the :class:`LoopSettings` fields, null for none), ``control_period``, ``delay``."""
        settings = None if is_ideal(self.settings) else {k: np.asarray(v).tolist()
                                                         for k, v in self.settings._asdict().items()}
        out = {"settings": settings, "control_period": self.control_period, "delay": self.delay}
        return {**out, "hold_command": True} if self.hold_command else out

    @classmethod
    def from_json(cls, data: dict[str, Any] | None) -> LoopSpec:
        """The loop of :meth:`to_json`'s form (other keys ignored; None: the ideal loop)."""
        if not data:
            return cls()
        settings = data.get("settings")
        return cls(data.get("control_period"), int(data.get("delay", 0)), bool(data.get("hold_command", False)),
                   None if settings is None else loop_settings(**settings))


def _read_only(value) -> np.ndarray:
    out = np.array(value, float)
    out.flags.writeable = False
    return out


#: The ideal loop's settings as read-only NumPy arrays (what :func:`ideal_loop` holds, on the host).
_IDEAL_ON_HOST = LoopSettings(*(_read_only(v) for v in (0.0, 0.0, 0.0, 0.0, DISTURBANCE_TIME, [math.inf, math.inf])))


def steps_per_period(control_period: float | None, dt: float) -> int:
    """Integration steps of ``dt`` per control period ``control_period`` (None: every step, 1)."""
    return 1 if control_period is None else round(control_period / dt)


def split_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The measurement-noise and disturbance streams of one rollout's key."""
    return jax.random.fold_in(key, 0), jax.random.fold_in(key, 1)


def standard_normals(stream: jax.Array, first: jax.Array, count: int) -> jax.Array:
    """``count`` (even) standard-normal numbers, float32, numbered ``first, first + 1, ...`` in ``stream``.

    Counter-based: number j is the Threefry-2x32 hash of j under the stream's key
    (``jax.extend.random.threefry_2x32``, the hash behind ``jax.random``'s default
    generator), taken as a 24-bit uniform in (0, 1), and pairs of uniforms become
    normals by the Box–Muller transform. Number j depends on the stream and on j
    alone: chunking, batching, device count and the run's float type do not change it.
    One hash per two numbers, half what ``jax.random.normal(jax.random.fold_in(...))``
    costs per draw, which made the draws the largest cost of a batched realistic run.
    """
    counts = first.astype(jnp.uint32)[..., None] + jnp.arange(count, dtype=jnp.uint32)
    # Threefry hashes the pair (count[i], count[i + size/2]) of its input: laid out so that each hash
    # takes the pair (2m, 2m + 1) (what number j is must not depend on how many are drawn at once).
    even, odd = counts[..., 0::2].reshape(-1), counts[..., 1::2].reshape(-1)
    keypair = jax.random.key_data(stream) if jnp.issubdtype(stream.dtype, jax.dtypes.prng_key) else stream
    bits = threefry_2x32(keypair, jnp.concatenate([even, odd]))
    shape = counts.shape[:-1] + (count // 2,)
    u = ((bits >> 8).astype(jnp.float32) + 0.5) * (1.0 / 16777216.0)
    u1, u2 = u[: even.size].reshape(shape), u[even.size:].reshape(shape)
    radius = jnp.sqrt(-2.0 * jnp.log(u1))
    angle = (2.0 * math.pi) * u2
    pairs = jnp.stack([radius * jnp.cos(angle), radius * jnp.sin(angle)], axis=-1)
    return pairs.reshape(counts.shape)


def disturbance_index(step: jax.Array, dt: jax.Array, hold: jax.Array) -> jax.Array:
    """Which disturbance draw applies at step ``n``: ``⌊n dt / hold⌋`` (a draw starts at t = i·hold)."""
    return jnp.floor(step * dt / hold * (1.0 + 1e-12)).astype(jnp.int32)


def measurement_draws(key: jax.Array, instants: jax.Array) -> jax.Array:
    """The standard-normal measurement draws ``instants.shape + (6,)`` (float32) of control instants ``c``.

    Instant c takes numbers 6c … 6c + 5 of the key's noise stream (:func:`standard_normals`):
    position (2), velocity (2), motor velocity (2). Made a chunk of steps at a time,
    outside the step: drawn inside it, the generator cost 5× the rest of the step on the CPU.
    """
    return standard_normals(split_key(key)[0], instants * 6, 6)


def disturbance_draws(key: jax.Array, steps: jax.Array, hold: jax.Array, dt: jax.Array) -> jax.Array:
    """The standard-normal disturbance draws ``steps.shape + (2,)`` (float32) held over steps ``n``.

    Step n takes numbers 2i and 2i + 1 of the key's disturbance stream, i = :func:`disturbance_index`.
    """
    index = disturbance_index(steps.astype(dt.dtype), dt, hold)
    return standard_normals(split_key(key)[1], index * 2, 2)


def loop_draws(key: jax.Array, num_steps: int, control_every: int, dt: float, disturbance_time: float,
               dtype=None) -> tuple[np.ndarray, np.ndarray]:
    """The standard-normal draws a rollout with this key uses: ``(noise (C, 6), disturbance (num_steps, 2))``.

    ``noise[c]`` perturbs the measurement of control instant c (step ``c · control_every``);
    ``disturbance[n]`` is the draw held over step n. Multiply by the σ of
    :class:`LoopSettings` to get the physical values.
    """
    dtype = dtype or jnp.zeros(()).dtype
    loop_settings(disturbance_time=disturbance_time)  # checks it
    key = jnp.asarray(key)
    instants = jnp.arange(-(-num_steps // control_every), dtype=jnp.int32)
    steps = jnp.arange(num_steps, dtype=jnp.int32)
    return (np.asarray(measurement_draws(key, instants), dtype),
            np.asarray(disturbance_draws(key, steps, jnp.asarray(disturbance_time, dtype),
                                         jnp.asarray(dt, dtype)), dtype))


def ideal_loop() -> LoopSettings:
    """The ideal loop's settings: no noise, no disturbance, no torque limit."""
    return loop_settings()


def settings_or_ideal(loop: LoopSettings | None) -> LoopSettings:
    """``loop``, or the ideal loop's settings where it is None (how None reads wherever settings are needed)."""
    return ideal_loop() if loop is None else loop


def as_loop(loop: LoopSpec | LoopSettings | None, config) -> LoopSpec:
    """A rollout's ``loop`` argument as a :class:`LoopSpec`.

    A spec as it is; settings (or None, the ideal loop's) on the control period, delay and held
    command of ``config``.
    """
    if isinstance(loop, LoopSpec):
        return loop
    return LoopSpec(config.control_period, config.delay, config.hold_command, loop)


def member_keys(seed: int, count: int, stream: int = 0) -> np.ndarray:
    """``count`` keys (count, 2) of one seed: member i gets ``fold_in(fold_in(PRNGKey(seed), stream), i)``.

    Different ``stream`` values give independent key sets of the same seed (train vs held-out draws).
    """
    base = jax.random.fold_in(jax.random.PRNGKey(seed), stream)
    return np.asarray(jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(count)))
