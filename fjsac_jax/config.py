"""Static simulation configuration (SPEC §4, §6)."""

from __future__ import annotations

import dataclasses
import math

from .gains import check_controller
from .loop import steps_per_period


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """How to simulate; hashable, so jit treats it as static.

    The numeric reference-model values (``omega_n``, ``zeta``, ``beta``) and
    ``dt`` enter the compiled loop as traced arrays, so changing them does not
    recompile; only the step count, the controller variant and the recording
    options do.

    Attributes:
        dt: integration step in s (SPEC §6: 1 ms).
        duration: simulated horizon in s (the square takes 60 s).
        omega_n: reference-model natural frequency in rad/s.
        zeta: reference-model damping ratio.
        beta: velocity feed-in of the reference model (SPEC §4; 0 or 1 usually).
        controller: ``"DSAC"`` or ``"DMSAC"``.
        save_every: record every n-th step (decimation); must divide the step count.
        record_gains: also record the adaptive gains ``K = K_P + K_I`` per row.
        divergence_bound: a rollout counts as diverged once any |e| exceeds this.
        dtype: ``None`` for JAX's default float, or ``"float32"`` / ``"float64"`` (which needs
            ``jax_enable_x64``; a run raises ``ValueError`` otherwise).
        unroll: ``lax.scan`` unroll factor of the inner loop (speed only). 1 by default: unrolling 4
            steps ran a single 10 s forward 1.25× faster but compiled 3× longer, and its gradients and
            batches were no faster (``docs/speed.md``).
        control_period: the controller's sampling period in s, a whole multiple of ``dt``
            (``None``: every step, SPEC §6); see :mod:`fjsac_jax.loop`.
        delay: measurement delay in whole control periods (0: none).
        hold_command: on a sampled loop, the reference model sees the command ``[x_rd; ẋ_rd]`` only at
            the control instants, held in between, as a controller on the arm that is given the desired
            path at its own rate does (the exported controller, ``fjsac-export``); ``False``: at every
            step ``dt``, as a path generator running at the plant's rate would give it.
    """

    dt: float = 1e-3
    duration: float = 60.0
    omega_n: float = 10.0
    zeta: float = 0.9
    beta: float = 0.0
    controller: str = "DSAC"
    save_every: int = 1
    record_gains: bool = False
    divergence_bound: float = 50.0
    dtype: str | None = None
    unroll: int = 1
    control_period: float | None = None
    delay: int = 0
    hold_command: bool = False

    def __post_init__(self) -> None:
        """Validate every field; raise ``ValueError`` naming the bad one."""
        check_controller(self.controller)
        for name in ("dt", "duration", "omega_n", "zeta", "divergence_bound"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not isinstance(self.beta, int | float) or not math.isfinite(self.beta):
            raise ValueError(f"beta must be a finite number, got {self.beta!r}")
        if self.dt > self.duration:
            raise ValueError(f"dt ({self.dt}) must not exceed duration ({self.duration})")
        ratio = self.duration / self.dt
        if abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise ValueError(
                f"duration ({self.duration}) must be a whole number of steps dt ({self.dt})"
            )
        for name in ("save_every", "unroll"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.num_steps % self.save_every:
            raise ValueError(
                f"save_every ({self.save_every}) must divide the step count ({self.num_steps})"
            )
        if self.control_period is not None:
            cp = self.control_period
            if isinstance(cp, bool) or not isinstance(cp, int | float) or not math.isfinite(cp) or cp <= 0:
                raise ValueError(f"control_period must be a time > 0 s, got {cp!r}")
            ratio = cp / self.dt
            if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6 * ratio:
                raise ValueError(f"control_period ({cp}) must be a positive whole multiple of dt ({self.dt})")
        if isinstance(self.delay, bool) or not isinstance(self.delay, int) or self.delay < 0:
            raise ValueError(f"delay must be a whole number of control periods >= 0, got {self.delay!r}")
        if not isinstance(self.hold_command, bool):
            raise ValueError(f"hold_command must be True or False, got {self.hold_command!r}")
        if self.dtype not in (None, "float32", "float64"):
            raise ValueError(f"dtype must be None, 'float32' or 'float64', got {self.dtype!r}")

    @property
    def num_steps(self) -> int:
        """Number of integration steps, ``duration / dt``."""
        return round(self.duration / self.dt)

    @property
    def control_every(self) -> int:
        """Steps per control period (1: the controller runs every step)."""
        return steps_per_period(self.control_period, self.dt)

    @property
    def num_rows(self) -> int:
        """Number of recorded rows, ``num_steps / save_every``."""
        return self.num_steps // self.save_every

    def replace(self, **changes: object) -> SimConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)
