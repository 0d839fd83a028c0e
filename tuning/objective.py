"""The tuning objective: robust, normalised loss over a batch of train plants."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from fjsac_jax.config import SimConfig
from fjsac_jax.loop import is_ideal
from fjsac_jax.params import PlantParams, validate_plant
from fjsac_jax.reference_model import reference_from_config
from fjsac_jax.scenario import Scenario, as_scenario, concat_scenarios, scenario_size, take_members
from fjsac_jax.simulate import rollout_batch, static_config
from fjsac_jax.sweep import device_mesh
from fjsac_jax.trajectory import Trajectory, is_batched, validate_trajectory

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
    plants: PlantParams | Scenario,
    config: SimConfig,
    *,
    aggregate_method: str = "cvar",
    temperature: float = 10.0,
    alpha: float = 0.6,
    trajectory: Trajectory | None = None,
    remat: bool = True,
    guards: PlantParams | Scenario | None = None,
    devices=None,
) -> Objective:
    """Build the objective over the train members ``plants`` (a plant batch, or a :class:`Scenario`).

    Args:
        parametrization: what is tuned and how.
        plants: batched train plants on ``trajectory``, or a :class:`Scenario` (a plant and
            a path per member: several paths in one tune).
        config: simulation settings (``save_every`` sets the loss's sampling).
        aggregate_method: ``"mean"``, ``"softmax"`` or ``"cvar"`` (see :func:`tuning.aggregate`).
        temperature: soft-max temperature of the aggregate.
        alpha: CVaR level of the aggregate.
        trajectory: desired path of plant batches (the square by default).
        remat: wrap each recorded block in ``jax.checkpoint`` (bounded memory).
        guards: optional "guard" members, plants (on ``trajectory``) or a :class:`Scenario`
            (e.g. stiffness beyond the train range), that enter only the constraint
            penalties (peak torque, divergence), not the performance aggregate: a
            stability margin outside the train set.
        devices: devices the members are split over (all of ``jax.devices()`` by
            default; see :func:`fjsac_jax.use_cpu_cores` for one CPU device per core).

    The loss is ``aggregate(performance of train members) + Σ_all members penalty``:
    the constraints bind on every member, not only on the aggregate's tail.
    """
    def members(batch):
        batch = as_scenario(batch, None if isinstance(batch, Scenario) else trajectory)
        return batch._replace(plant=validate_plant(batch.plant, batch=True),
                              trajectory=validate_trajectory(batch.trajectory))

    train = members(plants)
    n_train = scenario_size(train)
    every = concat_scenarios([train] + ([members(guards)] if guards is not None else []))
    static = static_config(config, remat=remat, realistic=every.loop is not None and not is_ideal(every.loop))
    ref_model = reference_from_config(config)
    aggregate(jnp.zeros(n_train), aggregate_method, alpha=alpha)  # validates

    n_members = scenario_size(every)
    mesh = device_mesh(jax.local_devices() if devices is None else devices)
    batch_terms = _batch_terms(parametrization, every, static, ref_model, config, mesh)
    every = _pad_members(every, mesh.devices.size)

    theta0 = np.asarray(parametrization.init())
    terms_jit = jax.jit(batch_terms)
    # Host arrays in both calls: a device output (sharded by shard_map) as the second call's
    # input would compile the function again.
    first = terms_jit(theta0, every, np.ones(n_members, theta0.dtype))
    torque_scale = np.asarray(first.peak_torque)  # soft peak ≈ hard peak: a fine relative scale
    reference = jax.tree_util.tree_map(np.asarray, terms_jit(theta0, every, torque_scale))
    if bool(jnp.any(reference.diverged > 0)):
        raise ValueError("the starting gains diverge on a train or guard member; start from stable gains")

    def loss(theta, weights: LossWeights):
        terms = batch_terms(theta, every, torque_scale)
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


def _pad_members(every: Scenario, n_dev: int) -> Scenario:
    """The members padded to a multiple of the device count (the last one repeated; its terms are dropped)."""
    n_members = scenario_size(every)
    padded = -(-n_members // n_dev) * n_dev
    if padded != n_members:
        every = take_members(every, np.minimum(np.arange(padded), n_members - 1))
    return every


def _batch_terms(parametrization: GainParametrization, every: Scenario, static, ref_model, config: SimConfig, mesh):
    """``batch_terms(theta, members, torque_scale)``: every member's loss terms, the members split over ``mesh``."""
    n_members = scenario_size(every)
    n_dev = mesh.devices.size
    padded = -(-n_members // n_dev) * n_dev
    paths_batched = is_batched(every.trajectory)

    def local_terms(gains, members_, torque_scale_):
        r = rollout_batch(members_.plant, gains, ref_model, members_.trajectory, config.dt,
                          config.divergence_bound, static, loop=members_.loop, key=members_.key)
        return jax.vmap(loss_terms)(r, torque_scale_)

    if n_dev > 1:
        # Members are independent: each device runs its share (one CPU device per core, or
        # GPUs); 2 CPU devices make a B = 7 gradient about 1.7× faster on 2 cores. check_vma
        # is off because the loop's constant initial carry (zero gains, no divergence) is
        # typed replicated while the scan makes it per-device; the terms and the gradient
        # equal the one-device ones (tests/test_tuning.py checks it).
        spec = PartitionSpec("batch")
        member_spec = Scenario(spec, spec if paths_batched else PartitionSpec(),
                               None if every.loop is None else spec, None if every.key is None else spec)
        local_terms = jax.shard_map(local_terms, mesh=mesh, in_specs=(PartitionSpec(), member_spec, spec),
                                    out_specs=spec, check_vma=False)

    def batch_terms(theta, members_, torque_scale):
        ts = jnp.broadcast_to(torque_scale, (n_members,))
        ts = jnp.concatenate([ts, jnp.repeat(ts[-1:], padded - n_members)])
        terms = local_terms(parametrization.to_gains(theta), members_, ts)
        return jax.tree_util.tree_map(lambda a: a[:n_members], terms)

    return batch_terms
