"""A population of Adam chains, vmapped in one compiled update, with exploit/explore.

Why a population: the tuning loss is rugged. Its optimum lies against the
stability boundary of the low-stiffness guard, which gives no smooth warning
(a 3 % change of one gain turns a benign run into a blow-up), and basins of
different quality are separated by barriers. One deterministic Adam chain
ends in whichever basin its step size leads it to (final losses from 0.54 to
1.03 for peak learning rates 0.5–1.2 on the default objective); several chains
with a ladder of step sizes, where a stuck or poor chain is replaced by a copy
of the best with a perturbed step size (population-based training), land
reliably in the good ones. All moves are gradient steps: selection only
decides which chains continue.

The chains are ``jax.vmap``-ped inside one jitted update, so four chains cost
about twice one gradient on the CPU, not four times (small batches are
launch-bound).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .objective import Objective

#: Ratio between neighbouring chains' step sizes; chains start at lr · SPREAD^(k − (K−1)//2).
SPREAD = 1.5
#: A chain that evaluates at an invalid (diverged) point this many times running is replaced.
PATIENCE = 2
#: Every this many steps the worst chain is replaced by a copy of the best one.
EXPLOIT_EVERY = 8
#: Factors by which a copied chain's step size is perturbed (explore).
PERTURB = (2.0 / 3.0, 1.5)
#: Log-normal jitter of the starting step sizes, per seed (the ladder itself is fixed).
LR_JITTER = 0.1


class PopulationState(NamedTuple):
    """State of the chains between steps (host NumPy arrays, leading axis = chain)."""

    thetas: np.ndarray  # (K, P) next points to evaluate
    opt_state: object  # Adam state of every chain, leaves (K, ...)
    lrs: np.ndarray  # (K,) peak step size of each chain
    stale: np.ndarray  # (K,) consecutive invalid evaluations


def make_optimizer() -> optax.GradientTransformation:
    """Clip → Adam scaling (the step size is applied per chain by the update)."""
    return optax.chain(optax.clip_by_global_norm(1.0), optax.scale_by_adam())


def make_population_update(objective: Objective, optimizer: optax.GradientTransformation):
    """Jitted ``(thetas, opt_state, weights, step_sizes, draw, data) -> (thetas', opt_state', loss, aux, |g|)``.

    Evaluates the loss and gradient of every chain at ``thetas`` (vmapped; every chain on the same
    ``draw`` of a task pool, None without one) and takes one projected Adam step per chain with its
    own step size. ``data`` is the objective's :attr:`~tuning.objective.Objective.data` (an argument,
    so the program compiles on its shapes alone: :func:`tuning.optimizer.compile_ahead`).
    """
    param = objective.parametrization
    value_and_grad = jax.value_and_grad(objective.loss_with, has_aux=True)

    def population_update(thetas, opt_state, weights, step_sizes, draw, data):
        (loss, aux), grads = jax.vmap(value_and_grad, in_axes=(0, None, None, None))(thetas, weights, draw, data)
        grads = jnp.where(jnp.isfinite(grads), grads, 0.0)
        updates, new_state = jax.vmap(optimizer.update)(grads, opt_state, thetas)
        new = jax.vmap(param.project)(thetas - step_sizes[:, None] * updates)
        return new, new_state, loss, aux, jnp.sqrt(jnp.sum(grads**2, axis=-1))

    return jax.jit(population_update)


def initial_state(theta0: np.ndarray, optimizer, lr: float, chains: int, seed: int) -> PopulationState:
    """Every chain at ``theta0``, step sizes on a ladder around ``lr`` (jittered by ``seed``)."""
    rng = np.random.default_rng([seed, 0xC4A1])
    exponent = np.arange(chains) - (chains - 1) // 2
    lrs = lr * SPREAD**exponent * np.exp(LR_JITTER * rng.standard_normal(chains))
    thetas = np.repeat(np.asarray(theta0)[None], chains, axis=0)
    opt_state = jax.tree_util.tree_map(np.asarray, jax.vmap(optimizer.init)(jnp.asarray(thetas)))
    return PopulationState(thetas, opt_state, lrs, np.zeros(chains, np.int64))


def select(losses: np.ndarray, bad: np.ndarray, stale: np.ndarray, iteration: int) -> tuple[int | None, list[int]]:
    """The best valid chain and the chains to replace by copies of it this step.

    Replaced: chains invalid :data:`PATIENCE` times running, and every
    :data:`EXPLOIT_EVERY` steps the worst chain. ``(None, [])`` if no chain is valid.
    """
    score = np.where(bad, np.inf, losses)
    if not np.isfinite(score).any():
        return None, []
    best = int(np.argmin(score))
    replace = {int(k) for k in np.flatnonzero(stale >= PATIENCE)}
    if (iteration + 1) % EXPLOIT_EVERY == 0 and len(losses) > 1:
        replace.add(int(np.argmax(np.where(np.isfinite(score), score, np.inf))))
    replace.discard(best)
    return best, sorted(replace)


def exploit(state: PopulationState, best: int, replace: list[int], seed: int, iteration: int) -> PopulationState:
    """Copy chain ``best`` (point and Adam moments) into ``replace``, perturbing their step sizes."""
    if not replace:
        return state
    rng = np.random.default_rng([seed, iteration])
    lrs, stale = state.lrs.copy(), state.stale.copy()
    index = np.arange(len(lrs))
    index[replace] = best
    opt_state = jax.tree_util.tree_map(lambda a: np.asarray(a)[index], state.opt_state)
    thetas = state.thetas[index]
    for k in replace:
        lrs[k] = lrs[best] * rng.choice(PERTURB)
        stale[k] = 0
    return PopulationState(thetas, opt_state, lrs, stale)
