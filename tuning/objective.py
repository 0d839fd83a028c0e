"""The tuning objective: robust, normalised loss over a batch of train plants."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from fjsac_jax.config import SimConfig
from fjsac_jax.params import PlantParams, validate_plant
from fjsac_jax.reference_model import reference_from_config
from fjsac_jax.simulate import rollout_batch, static_config
from fjsac_jax.trajectory import Trajectory, square_trajectory

from .aggregate import aggregate
from .losses import LossTerms, LossWeights, constraint_penalty, loss_terms, performance_loss
from .parametrization import GainParametrization


@dataclasses.dataclass
class Objective:
    """Jitted loss of θ for a fixed train batch.

    Attributes:
        loss: ``(theta, weights) -> (loss, (terms, member_losses))``.
        value_and_grad: jitted ``jax.value_and_grad(loss, has_aux=True)``.
        reference: per-member :class:`LossTerms` of the starting gains (normalisers).
    """

    loss: Callable
    value_and_grad: Callable
    loss_jit: Callable
    reference: LossTerms
    torque_scale: jax.Array
    num_train: int
    parametrization: GainParametrization
    config: SimConfig
    cache: dict = dataclasses.field(default_factory=dict)  # compiled functions built on this objective


def make_objective(
    parametrization: GainParametrization,
    plants: PlantParams,
    config: SimConfig,
    *,
    aggregate_method: str = "cvar",
    temperature: float = 10.0,
    alpha: float = 0.6,
    trajectory: Trajectory | None = None,
    remat: bool = True,
    guards: PlantParams | None = None,
) -> Objective:
    """Build the objective over the batch ``plants`` (leading axis = train stiffnesses).

    Args:
        parametrization: what is tuned and how.
        plants: batched train plants.
        config: simulation settings (``save_every`` sets the loss's sampling).
        aggregate_method: ``"mean"``, ``"softmax"`` or ``"cvar"`` (see :func:`tuning.aggregate`).
        temperature: soft-max temperature of the aggregate.
        alpha: CVaR level of the aggregate.
        trajectory: desired path (the square by default).
        remat: wrap each recorded block in ``jax.checkpoint`` (bounded memory).
        guards: optional batched "guard" plants (e.g. stiffness beyond the train range)
            that enter only the constraint penalties (peak torque, divergence), not the
            performance aggregate: a stability margin outside the train set.

    The loss is ``aggregate(performance of train members) + Σ_all members penalty``:
    the constraints bind on every member, not only on the aggregate's tail.
    """
    plants = validate_plant(plants, batch=True)
    n_train = np.shape(plants.stiffness)[0]
    if guards is not None:
        guards = validate_plant(guards, batch=True)
        plants = PlantParams(*(np.concatenate([a, b]) for a, b in zip(plants, guards, strict=True)))
    traj = trajectory if trajectory is not None else square_trajectory()
    static = static_config(config, remat=remat)
    ref_model = reference_from_config(config)
    aggregate(jnp.zeros(n_train), aggregate_method, alpha=alpha)  # validates

    def batch_terms(theta, plants, torque_scale):
        gains = parametrization.to_gains(theta)
        r = rollout_batch(plants, gains, ref_model, traj, config.dt, config.divergence_bound, static)
        return jax.vmap(loss_terms)(r, torque_scale)

    theta0 = parametrization.init()
    ones = jnp.ones(np.shape(plants.stiffness)[0])
    terms_jit = jax.jit(batch_terms)  # one compilation serves both calls below
    first = terms_jit(theta0, plants, ones)
    torque_scale = first.peak_torque  # soft peak ≈ hard peak: a fine relative scale
    reference = terms_jit(theta0, plants, torque_scale)
    if bool(jnp.any(reference.diverged > 0)):
        raise ValueError("the starting gains diverge on a train or guard stiffness; start from stable gains")

    def loss(theta, weights: LossWeights):
        terms = batch_terms(theta, plants, torque_scale)
        perf = jax.vmap(performance_loss, in_axes=(0, 0, None))(terms, reference, weights)
        penalty = jax.vmap(constraint_penalty, in_axes=(0, 0, None))(terms, reference, weights)
        robust = aggregate(perf[:n_train], aggregate_method, temperature=temperature, alpha=alpha)
        member = perf.at[n_train:].set(0.0) + penalty
        return robust + jnp.sum(penalty), (terms, member)

    return Objective(
        loss=loss,
        value_and_grad=jax.jit(jax.value_and_grad(loss, has_aux=True)),
        loss_jit=jax.jit(loss),
        reference=reference,
        torque_scale=torque_scale,
        num_train=n_train,
        parametrization=parametrization,
        config=config,
    )
