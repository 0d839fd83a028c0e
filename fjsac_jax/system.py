"""The closed loop as values: the :class:`System` pytree, the batch layout, the static config, the scan carry."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .config import SimConfig
from .controller import ControllerState, adaptation_rows
from .dynamics import inverse_kinematics, kinematic_terms
from .gains import Gains
from .loop import LoopSettings
from .params import PlantParams, is_lossless
from .reference_model import ReferenceModel
from .trajectory import Trajectory


class System(NamedTuple):
    """One closed loop as values, every leaf of which may be traced (a pytree).

    The arm, its gains, the reference model, the desired path, the integration step, the
    divergence bound, and the sampled loop's noise, disturbance and limits (``loop``, None on
    the ideal loop). Inside a batch the batched parts carry the batch on their last axis.

    ``delay`` (the sampled loop's, in control periods; shared by a batch) is the measurement
    delay as a value: one program then runs every delay up to the static one, which sizes the
    measurement buffer (:class:`Static`). None: the static delay.
    """

    plant: PlantParams
    gains: Gains
    reference: ReferenceModel
    trajectory: Trajectory
    dt: jax.Array
    bound: jax.Array
    loop: LoopSettings | None = None
    delay: jax.Array | None = None


class Layout(NamedTuple):
    """Which parts of a :class:`System` carry a batch (on their last axis): none, the plants, the gains, the paths."""

    batched: bool = False
    gains_batched: bool = False
    paths_batched: bool = False


class LoopState(NamedTuple):
    """The scan carry, packed into a few arrays (grad-through-scan is faster so).

    The controller's state (:class:`fjsac_jax.controller.ControllerState`) travels packed: its
    reference model with the plant in ``x`` (one RK4 step integrates both), its adaptation in
    ``adapt``; :attr:`controller` and :meth:`with_controller` are the views the steps use.
    """

    x: jax.Array  # (12,) the continuous state: the plant [q, q̇, q_m, q̇_m], then the controller's x_m
    adapt: jax.Array  # (2, rows, 4) the controller's K_I and g
    diverged: jax.Array  # () bool
    diverged_time: jax.Array  # () first divergence time, inf if none
    buffer: jax.Array | None = None  # (delay + 1, 12) the measurements of the last instants (sampled loop only)

    @property
    def controller(self) -> ControllerState:
        """The controller's state: its reference model ``x[8:12]``, its K_I and g."""
        return ControllerState(self.x[8:12], self.adapt[0], self.adapt[1])

    def with_controller(self, c: ControllerState, keep: jax.Array) -> LoopState:
        """This state with the controller's K_I and g from ``c`` (the old ones where ``keep``); x_m moves with ``x``."""
        return self._replace(adapt=jnp.where(keep, self.adapt, jnp.stack([c.k_i, c.g_prev])))


class Static(NamedTuple):
    """The parts of :class:`SimConfig` that shape the compiled program."""

    controller: str
    num_rows: int
    save_every: int
    record_gains: bool
    dtype: str | None
    unroll: int
    remat: bool
    realistic: bool = False  # the loop of fjsac_jax.loop: noise, disturbance, limits, sampling, delay
    control_every: int = 1  # steps per control period
    delay: int = 0  # measurement delay in control periods
    hold_command: bool = False  # the reference model's command held over each control period
    losses: bool = True  # the §1b transmission terms in the plant (False only for a plant known to be lossless)


def static_config(config: SimConfig, remat: bool = False, realistic: bool = False,
                  plant: PlantParams | None = None) -> Static:
    """The static (compile-shaping) part of ``config``; ``remat`` bounds the gradient's memory.

    ``realistic`` selects the step of the realistic loop (:mod:`fjsac_jax.loop`); it is
    implied by a control period longer than ``dt`` or a delay. ``plant`` (one or a batch):
    where it is concretely lossless (:func:`fjsac_jax.params.is_lossless`) the program leaves
    the §1b terms out; without it they stay in (exact zeros for a lossless arm).

    Raises:
        ValueError: for ``dtype="float64"`` while JAX runs in 32-bit mode (JAX would
            otherwise truncate every array to float32 with only a warning).
    """
    if config.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(
            "SimConfig(dtype='float64') needs 64-bit JAX: call jax.config.update('jax_enable_x64', True) "
            "before building arrays, or use dtype='float32' (or None for JAX's default float)"
        )
    return Static(
        config.controller,
        config.num_rows,
        config.save_every,
        config.record_gains,
        config.dtype,
        config.unroll,
        remat,
        realistic or config.control_every > 1 or config.delay > 0,
        config.control_every,
        config.delay,
        config.hold_command,
        plant is None or not is_lossless(plant),
    )


def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=dtype), tree)


def _float_dtype(name: str | None):
    return jnp.dtype(name) if name else jnp.zeros(()).dtype


def initial_state(
    plant: PlantParams, trajectory: Trajectory, controller: str, dtype=None, delay: int | None = None
) -> LoopState:
    """At rest on the first waypoint (elbow q2 < 0), zero deflection, K_I = 0 (SPEC §1, §4).

    With ``delay`` (the realistic loop) also every earlier measurement the rest state's.
    """
    dtype = dtype or _float_dtype(None)
    q0 = inverse_kinematics(plant, trajectory.waypoints[0]).astype(dtype)
    zeros2 = jnp.zeros(2, dtype)
    p0 = trajectory.waypoints[0].astype(dtype)
    x = jnp.concatenate([q0, zeros2, q0, zeros2, p0, zeros2])
    state = LoopState(
        x=x,
        adapt=jnp.zeros((2, adaptation_rows(controller), 4), dtype),
        diverged=jnp.zeros((), bool),
        diverged_time=jnp.full((), jnp.inf, dtype),
    )
    if delay is None:
        return state
    jac0 = jnp.stack(kinematic_terms(plant, q0)[2:]).astype(dtype)
    at_rest = jnp.concatenate([p0, zeros2, jac0, zeros2, zeros2])  # measured y, J(q), q̇, q̇_m
    return state._replace(buffer=jnp.tile(at_rest, (delay + 1, 1)))


def batch_last(tree):
    """Move the leading (batch) axis of every leaf to the end."""
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1), tree)
