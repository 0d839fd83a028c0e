"""The tuning objective: robust, normalised loss over a batch of train plants."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from fjsac_jax.config import SimConfig
from fjsac_jax.loop import as_loop
from fjsac_jax.params import PlantParams, validate_plant
from fjsac_jax.reference_model import reference_from_config
from fjsac_jax.scenario import Scenario, as_scenario, concat_scenarios, scenario_size, take_members
from fjsac_jax.simulate import rollout_batch
from fjsac_jax.sweep import device_mesh
from fjsac_jax.system import System, static_config
from fjsac_jax.trajectory import Trajectory, is_batched, validate_trajectory

from .aggregate import Aggregation
from .losses import LossTerms, LossWeights, constraint_penalty, loss_terms, performance_loss
from .parametrization import GainParametrization


@dataclasses.dataclass
class Objective:
    """Jitted loss of θ for a fixed train batch.

    Attributes:
        loss: ``(theta, weights, draw=None) -> (loss, (terms, member_losses))``.
        value_and_grad: jitted ``jax.value_and_grad(loss, has_aux=True)``.
        reference: per-member :class:`LossTerms` of the starting gains (normalisers).
        loss_with: ``(theta, weights, draw, data) -> loss`` as :attr:`loss`, with the members and their
            normalisers as an argument (``data``), not constants: a program of it compiles on their
            shapes alone (the population update does, and can start before the normalisers are known).
        data: ``(members, reference, torque_scale)`` of :attr:`loss` (host arrays); without the
            normalisers (``normalise=False``) the last two are their shapes (``jax.ShapeDtypeStruct``).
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
    pool: TaskPool | None = None  # tasks drawn afresh every step, or None (a fixed member set)
    loss_with: Callable | None = None
    data: tuple | None = None
    static: object = None  # the rollout's static config (what shapes its program besides the data's shapes)

    def draw(self, step: int) -> np.ndarray | None:
        """Step ``step``'s draw from the task pool (the ``draw`` argument of :attr:`loss`), None without one."""
        return None if self.pool is None else self.pool.draw(step)


class StartDiverges(ValueError):
    """The starting gains diverge on a member of the loss (its normalisers would be meaningless)."""


#: Stream of the task pool's draws (see :meth:`TaskPool.draw`).
POOL_STREAM = 0x5EED


@dataclasses.dataclass(frozen=True)
class TaskPool:
    """Train tasks drawn afresh each step: ``per_step`` of the pool's ``tasks``, each with its guard.

    Task ``i`` of a draw enters the performance aggregate and guard ``i`` (when ``guards`` is given, one
    per task) the constraints, as a fixed task and its guard do. Every task's normaliser (the start's
    terms on it) is computed once for the whole pool, so a task scores the same in every draw it is in.
    """

    tasks: Scenario
    guards: Scenario | None
    per_step: int
    seed: int = 0

    def __post_init__(self):
        size = scenario_size(self.tasks)
        if not 1 <= self.per_step <= size:
            raise ValueError(f"a task pool of {size} tasks draws 1 to {size} per step, got {self.per_step}")
        if self.guards is not None and scenario_size(self.guards) != size:
            raise ValueError("a task pool's guards are one per task")

    def draw(self, step: int) -> np.ndarray:
        """The tasks of step ``step`` (sorted indices into the pool; a function of the seed and the step)."""
        rng = np.random.default_rng([int(self.seed), POOL_STREAM, int(step)])
        return np.sort(rng.choice(scenario_size(self.tasks), self.per_step, replace=False))


def make_objective(
    parametrization: GainParametrization,
    plants: PlantParams | Scenario,
    config: SimConfig,
    *,
    aggregation: Aggregation = Aggregation(),
    trajectory: Trajectory | None = None,
    remat: bool = True,
    guards: PlantParams | Scenario | None = None,
    pool: TaskPool | None = None,
    devices=None,
    normalise: bool = True,
) -> Objective:
    """Build the objective over the train members ``plants`` (a plant batch, or a :class:`Scenario`).

    Args:
        parametrization: what is tuned and how.
        plants: batched train plants on ``trajectory``, or a :class:`Scenario` (a plant and
            a path per member: several paths in one tune).
        config: simulation settings (``save_every`` sets the loss's sampling).
        aggregation: how the train members' performance losses combine (CVaR at 0.6 by default;
            see :func:`tuning.aggregate`).
        trajectory: desired path of plant batches (the square by default).
        remat: wrap each recorded block in ``jax.checkpoint`` (bounded memory).
        guards: optional "guard" members, plants (on ``trajectory``) or a :class:`Scenario`
            (e.g. stiffness beyond the train range), that enter only the constraint
            penalties (peak torque, divergence), not the performance aggregate: a
            stability margin outside the train set.
        pool: train tasks drawn afresh every step (a stochastic loss: ``loss(theta, weights, draw)``
            with ``draw`` from :meth:`Objective.draw`; without ``draw`` the pool's first ``per_step``
            tasks), or None.
        devices: devices the members are split over (all of ``jax.devices()`` by
            default; see :func:`fjsac_jax.use_cpu_cores` for one CPU device per core).
        normalise: False skips running the starting gains (the normalisers): the objective then has
            only :attr:`Objective.loss_with` and the shapes of its data, enough to compile a program
            of it ahead (its ``loss`` and ``reference`` are None).

    The loss is ``aggregate(performance of train members) + Σ_all members penalty``:
    the constraints bind on every member, not only on the aggregate's tail.
    """
    every, sizes = _all_members(plants, trajectory, guards, pool)
    n_train = sizes[0] + (pool.per_step if pool is not None else 0)
    _, _, realistic = as_loop(every.loop, config).resolve(config)
    static = static_config(config, remat=remat, realistic=realistic, plant=every.plant)
    ref_model = reference_from_config(config)
    aggregation(jnp.zeros(n_train))  # validates

    mesh = device_mesh(jax.local_devices() if devices is None else devices)
    select = _selection(sizes, pool, guards is not None)
    # The members of one loss evaluation, and the batch they are run as (padded to the devices).
    loss_members = every if select is None else take_members(every, select(None))
    batch_terms = _batch_terms(parametrization, loss_members, static, ref_model, config, mesh)
    padded_every = _pad_members(every, mesh.devices.size)
    members = padded_every if select is None else every
    loss_with = _loss(batch_terms, _drawer(select, mesh.devices.size), aggregation, n_train)
    if not normalise:  # every loss term is one value a member, of the simulation's float type
        term = jax.ShapeDtypeStruct((sum(sizes),), jnp.zeros((), config.dtype).dtype)
        data = (members, LossTerms(*(term for _ in LossTerms._fields)), term)
        return Objective(loss=None, value_and_grad=None, loss_jit=None, reference=None, torque_scale=None,
                         num_train=n_train, parametrization=parametrization, config=config, pool=pool,
                         loss_with=loss_with, data=data, static=static)
    start_terms = _batch_terms(parametrization, every, static, ref_model, config, mesh, own_scale=True)
    reference, torque_scale = _normalisers(start_terms, np.asarray(parametrization.init()), padded_every, sum(sizes))
    data = (members, reference, torque_scale)

    def loss(theta, weights, draw=None):
        return loss_with(theta, weights, draw, data)

    return Objective(loss=loss, value_and_grad=jax.jit(jax.value_and_grad(loss, has_aux=True)),
                     loss_jit=jax.jit(loss), reference=reference, torque_scale=torque_scale, num_train=n_train,
                     parametrization=parametrization, config=config, pool=pool, loss_with=loss_with, data=data,
                     static=static)


def _loss(batch_terms, drawn, aggregation: Aggregation, n_train: int):
    """``loss(theta, weights, draw, data)``: the train members' aggregate plus every member's penalty.

    Its aux is the members' loss terms and each member's share (performance for the train members,
    then the penalty of each).
    """
    def loss(theta, weights: LossWeights, draw, data):
        members_, ref, scale = drawn(draw, data)
        terms = batch_terms(theta, members_, scale)
        perf = jax.vmap(performance_loss, in_axes=(0, 0, None))(terms, ref, weights)
        penalty = jax.vmap(constraint_penalty, in_axes=(0, 0, None))(terms, ref, weights)
        robust = aggregation(perf[:n_train])
        member = perf.at[n_train:].set(0.0) + penalty
        return robust + jnp.sum(penalty), (terms, member)

    return loss


def _all_members(plants, trajectory, guards, pool: TaskPool | None) -> tuple[Scenario, list[int]]:
    """Every member, ordered fixed train, pool tasks, fixed guards, pool guards, and each part's size."""
    def members(batch):
        batch = as_scenario(batch, None if isinstance(batch, Scenario) else trajectory)
        return batch._replace(plant=validate_plant(batch.plant, batch=True),
                              trajectory=validate_trajectory(batch.trajectory))

    parts = [members(plants)] + ([members(pool.tasks)] if pool is not None else [])
    parts += ([members(guards)] if guards is not None else []) + (
        [members(pool.guards)] if pool is not None and pool.guards is not None else [])
    return concat_scenarios(parts), [scenario_size(p) for p in parts]


def _normalisers(start_terms, theta0: np.ndarray, every: Scenario, n_members: int):
    """Every member's terms at the start (the normalisers) and its peak torque there (the torque scale).

    ``start_terms`` runs each member once and scores its soft peak torque on the scale of that
    run's own peak (:func:`_batch_terms` with ``own_scale``).
    """
    # Host arrays in: a device output (sharded by shard_map) as an input would compile it again.
    terms, torque_scale = jax.jit(start_terms)(theta0, every, np.ones(n_members, theta0.dtype))
    reference, torque_scale = jax.tree_util.tree_map(np.asarray, terms), np.asarray(torque_scale)
    if bool(np.any(reference.diverged > 0)):
        raise StartDiverges("the starting gains diverge on a train or guard member; start from stable gains")
    return reference, torque_scale


def _drawer(select, n_dev: int):
    """``drawn(draw, data)``: the members (padded to the devices), normalisers and torque scales of one evaluation.

    ``data`` is :attr:`Objective.data`: without a pool the members are already padded and all of them
    evaluate; with one, every member is in it and ``select`` picks the evaluation's (``draw=None``:
    the first tasks).
    """
    if select is None:
        return lambda draw, data: data
    n_loss = len(select(None))
    padded = -(-n_loss // n_dev) * n_dev

    def drawn(draw, data):
        every, reference, torque_scale = data
        index = select(None) if draw is None else select(jnp.asarray(draw))
        batch = jnp.concatenate([index, jnp.repeat(index[-1:], padded - n_loss)])
        take = functools.partial(jnp.take, axis=0)
        return _gather(every, batch), jax.tree_util.tree_map(lambda a: take(a, index), reference), take(
            torque_scale, index)

    return drawn


def _selection(sizes: list[int], pool: TaskPool | None, guarded: bool):
    """``select(draw)``: the indices (into every member) of one evaluation's members, None without a pool.

    The members are ordered fixed train, pool tasks, fixed guards, pool guards; an evaluation takes the
    fixed ones and the drawn tasks with their guards, train members first. ``draw=None``: the first
    ``per_step`` tasks.
    """
    if pool is None:
        return None
    n_train, n_pool = sizes[0], sizes[1]
    n_guard = sizes[2] if guarded else 0
    pool_guards = pool.guards is not None

    def select(draw):
        xp = np if draw is None else jnp
        draw = np.arange(pool.per_step) if draw is None else draw
        parts = [xp.arange(n_train), n_train + draw, n_train + n_pool + xp.arange(n_guard)]
        if pool_guards:
            parts.append(n_train + n_pool + n_guard + draw)
        return xp.concatenate(parts)

    return select


def _gather(scenario: Scenario, index) -> Scenario:
    """The members ``index`` (a traced integer array) of a scenario, inside a transformation."""
    def take(tree):
        return jax.tree_util.tree_map(lambda a: jnp.take(a, index, axis=0), tree)

    paths = take(scenario.trajectory) if is_batched(scenario.trajectory) else scenario.trajectory
    return Scenario(take(scenario.plant), paths, take(scenario.loop), take(scenario.key))


def _pad_members(every: Scenario, n_dev: int) -> Scenario:
    """The members padded to a multiple of the device count (the last one repeated; its terms are dropped)."""
    n_members = scenario_size(every)
    padded = -(-n_members // n_dev) * n_dev
    if padded != n_members:
        every = take_members(every, np.minimum(np.arange(padded), n_members - 1))
    return every


def _batch_terms(parametrization: GainParametrization, every: Scenario, static, ref_model, config: SimConfig, mesh,
                 own_scale: bool = False):
    """``batch_terms(theta, members, torque_scale)``: every member's loss terms, the members split over ``mesh``.

    ``own_scale``: the terms with each member's soft peak torque scored on the scale of its own soft
    peak at ``torque_scale`` (the start's normalisers: one run, not one to find the scale and another
    to score it), and that peak: ``(terms, peak)``.
    """
    n_members = scenario_size(every)
    n_dev = mesh.devices.size
    padded = -(-n_members // n_dev) * n_dev
    paths_batched = is_batched(every.trajectory)

    def local_terms(gains, members_, torque_scale_):
        system = System(members_.plant, gains, ref_model, members_.trajectory, config.dt, config.divergence_bound,
                        members_.loop)
        r = rollout_batch(system, static, key=members_.key)
        terms = jax.vmap(loss_terms)(r, torque_scale_)
        if own_scale:
            return jax.vmap(loss_terms)(r, terms.peak_torque), terms.peak_torque
        return terms

    if n_dev > 1:
        # Members are independent: each device runs its share (one CPU device per core, or
        # GPUs); 2 CPU devices make a B = 7 gradient about 1.7× faster on 2 cores. check_vma
        # is off because the loop's constant initial carry (zero gains, no divergence) is
        # typed replicated while the scan makes it per-device; the terms and the gradient
        # equal the one-device ones (tests/test_tuning.py checks it).
        spec = PartitionSpec("batch")
        per_member = functools.partial(jax.tree_util.tree_map, lambda _: spec)  # None (the ideal loop) stays None
        member_spec = Scenario(spec, spec if paths_batched else PartitionSpec(), per_member(every.loop),
                               per_member(every.key))
        local_terms = jax.shard_map(local_terms, mesh=mesh, in_specs=(PartitionSpec(), member_spec, spec),
                                    out_specs=spec, check_vma=False)

    def batch_terms(theta, members_, torque_scale):
        ts = jnp.broadcast_to(torque_scale, (n_members,))
        ts = jnp.concatenate([ts, jnp.repeat(ts[-1:], padded - n_members)])
        out = local_terms(parametrization.to_gains(theta), members_, ts)
        return jax.tree_util.tree_map(lambda a: a[:n_members], out)

    return batch_terms
