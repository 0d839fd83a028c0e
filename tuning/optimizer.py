"""The Optax loop: one jitted update, divergence-safe, checkpointed and resumable."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .losses import LossTerms, LossWeights
from .objective import Objective

CHECKPOINT_NAME = "checkpoint.npz"
#: An iterate whose loss exceeds this multiple of the best so far is treated like a diverged
#: one: it has gone unstable (torques blowing up) without yet crossing the divergence bound.
REJECT_FACTOR = 10.0


def make_schedule(lr: float, iterations: int) -> optax.Schedule:
    """Warmup (10 % of the run, at most 10 steps) then cosine decay to lr / 20."""
    warmup = max(1, min(10, iterations // 10))
    return optax.warmup_cosine_decay_schedule(
        init_value=lr / 10, peak_value=lr, warmup_steps=warmup,
        decay_steps=max(iterations, warmup + 1), end_value=lr / 20,
    )


def make_optimizer(clip: float = 1.0) -> optax.GradientTransformation:
    """Clip → Adam (learning rate injected per step), skipping non-finite updates."""
    tx = optax.chain(optax.clip_by_global_norm(clip), optax.inject_hyperparams(optax.adam)(learning_rate=0.0))
    return optax.apply_if_finite(tx, max_consecutive_errors=20)


def _with_lr(opt_state, lr):
    """Set the injected learning rate inside the (apply_if_finite ∘ chain) state."""
    inner = opt_state.inner_state
    hyper = inner[1]
    hyper.hyperparams["learning_rate"] = jnp.asarray(lr, hyper.hyperparams["learning_rate"].dtype)
    return opt_state


@dataclasses.dataclass
class TuneResult:
    """Outcome of :func:`run_tuning`.

    Attributes:
        best_theta: θ of the lowest train loss among iterates with no diverged member.
        best_loss: that loss.
        history: one dict per evaluated iterate (loss, terms, gradient norm, time).
        theta: the last iterate.
        interrupted: the loop stopped on Ctrl-C (everything so far is saved).
    """

    best_theta: np.ndarray
    best_loss: float
    history: list[dict[str, Any]]
    theta: np.ndarray
    interrupted: bool = False


def make_update(objective: Objective, optimizer: optax.GradientTransformation) -> Callable:
    """The jitted step ``(theta, opt_state, weights, scale) -> (theta', state', loss, aux, |g|)``."""
    param = objective.parametrization

    @jax.jit
    def update(theta, opt_state, weights, scale, lr):
        opt_state = _with_lr(opt_state, lr)
        (loss, aux), grad = jax.value_and_grad(objective.loss, has_aux=True)(theta, weights)
        updates, new_state = optimizer.update(grad, opt_state, theta)
        new_theta = param.project(theta + scale * updates)
        return new_theta, new_state, loss, aux, optax.tree.norm(grad)

    return update


def _record(it, loss, aux, gnorm, elapsed, scale) -> dict[str, Any]:
    terms: LossTerms = aux[0]
    row = {"iteration": it, "loss": float(loss), "grad_norm": float(gnorm), "time": elapsed,
           "step_scale": scale, "member_loss": np.asarray(aux[1]).tolist()}
    for name in LossTerms._fields:
        row[name] = np.asarray(getattr(terms, name)).tolist()
    return row


def save_checkpoint(path: Path, state: dict[str, Any], opt_state) -> None:
    """Atomically write the loop state and the flattened optimiser state."""
    leaves = jax.tree_util.tree_leaves(opt_state)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(
        tmp,
        theta=state["theta"], best_theta=state["best_theta"],
        good_theta=state["good_theta"],
        meta=np.array(json.dumps({k: state[k] for k in ("iteration", "best_loss", "scale")})),
        history=np.array(json.dumps(state["history"])),
        **{f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)},
    )
    os.replace(tmp, path)


def load_checkpoint(path: Path, opt_template) -> tuple[dict[str, Any], Any]:
    """Inverse of :func:`save_checkpoint`; ``opt_template`` gives the tree structure."""
    data = np.load(path)
    treedef = jax.tree_util.tree_structure(opt_template)
    n = treedef.num_leaves
    opt = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(data[f"opt_{i}"]) for i in range(n)])
    meta = json.loads(str(data["meta"]))
    state = {
        "theta": data["theta"], "best_theta": data["best_theta"], "good_theta": data["good_theta"],
        "history": json.loads(str(data["history"])), **meta,
    }
    return state, opt


def _progress(it: int, total: int, loss: float, best: float, gnorm: float, rate: float) -> None:
    width = 24
    filled = int(width * it / max(total, 1))
    bar = "#" * filled + "." * (width - filled)
    msg = f"\r[{bar}] {it:4d}/{total} loss {loss:8.4f} best {best:8.4f} |g| {gnorm:7.3f} {rate:5.2f} s/it"
    print(msg, end="", file=sys.stderr, flush=True)


def _backtrack(objective, weights, state, theta, opt_state, optimizer):
    """After a diverged iterate: the largest fraction of the last step that stays stable."""
    good = jnp.asarray(state["good_theta"])
    delta = theta - good
    for fraction in (0.5, 0.25, 0.125):
        candidate = objective.parametrization.project(good + fraction * delta)
        loss, aux = objective.loss_jit(candidate, weights)
        stable = not bool(np.any(np.asarray(aux[0].diverged) > 0))
        if math.isfinite(float(loss)) and stable and float(loss) <= REJECT_FACTOR * state["best_loss"]:
            return candidate, opt_state
    state["scale"] *= 0.5
    return good, optimizer.init(good)


def run_tuning(
    objective: Objective,
    *,
    iterations: int,
    lr: float = 0.05,
    weights: LossWeights = LossWeights(),
    checkpoint_dir: str | os.PathLike[str] | None = None,
    checkpoint_every: int = 5,
    resume: bool = False,
    on_checkpoint: Callable[[TuneResult], None] | None = None,
    progress: bool = True,
    time_budget: float | None = None,
    on_iteration: Callable[[dict[str, Any]], None] | None = None,
) -> TuneResult:
    """Minimise the objective with Optax from the parametrisation's starting θ.

    An iterate at which any member diverges (or whose loss exceeds
    ``REJECT_FACTOR`` times the best so far) is rejected: the loop backtracks
    from the last good iterate along the same step (½, ¼, ⅛ of it, checked with
    forward runs only); if all of those diverge too it returns to the good
    iterate, resets Adam's moments and halves the step scale. Each accepted
    step grows the scale back by 1.5× up to 1. Every
    ``checkpoint_every`` iterations (and on Ctrl-C) the state is saved and
    ``on_checkpoint`` is called with the best result so far.

    ``time_budget`` (seconds, compilation included) stops the loop early;
    ``on_iteration`` receives each history row as it is made.

    Raises:
        ValueError: for a non-positive iteration count or learning rate, or a
            missing checkpoint with ``resume=True``.
    """
    if iterations < 1 or not lr > 0 or checkpoint_every < 1:
        raise ValueError("iterations and checkpoint_every must be >= 1 and lr > 0")
    optimizer = make_optimizer()
    schedule = make_schedule(lr, iterations)
    # The learning rate is injected, so one compiled update serves every run of this objective.
    update = objective.cache.get("update")
    if update is None:
        update = objective.cache["update"] = make_update(objective, optimizer)
    theta = objective.parametrization.init()
    opt_state = optimizer.init(theta)
    ckpt = Path(checkpoint_dir) / CHECKPOINT_NAME if checkpoint_dir is not None else None
    state = {"iteration": 0, "best_loss": math.inf, "scale": 1.0, "history": [],
             "theta": np.asarray(theta), "best_theta": np.asarray(theta),
             "good_theta": np.asarray(theta)}
    if resume:
        if ckpt is None or not ckpt.exists():
            raise ValueError(f"--resume: no checkpoint at {ckpt}")
        state, opt_state = load_checkpoint(ckpt, opt_state)
        theta = jnp.asarray(state["theta"])
    weights = LossWeights(*(jnp.asarray(w, theta.dtype) for w in weights))
    t_start = time.perf_counter() - (state["history"][-1]["time"] if state["history"] else 0.0)

    def result(interrupted=False) -> TuneResult:
        return TuneResult(np.asarray(state["best_theta"]), state["best_loss"], state["history"],
                          np.asarray(theta), interrupted)

    def checkpoint(interrupted=False) -> None:
        state["theta"] = np.asarray(theta)
        if ckpt is not None:
            save_checkpoint(ckpt, state, opt_state)
        if on_checkpoint is not None:
            on_checkpoint(result(interrupted))

    it = state["iteration"]
    try:
        while it < iterations:
            t0 = time.perf_counter()
            new_theta, new_opt, loss, aux, gnorm = update(
                theta, opt_state, weights, state["scale"], schedule(it)
            )
            loss = float(loss)
            row = _record(it, loss, aux, gnorm, time.perf_counter() - t_start, state["scale"])
            bad = (
                not math.isfinite(loss)
                or bool(np.any(np.asarray(aux[0].diverged) > 0))
                or loss > REJECT_FACTOR * state["best_loss"]
            )
            row["rejected"] = bad
            state["history"].append(row)
            if on_iteration is not None:
                on_iteration(row)
            if bad:
                theta, opt_state = _backtrack(objective, weights, state, theta, opt_state, optimizer)
            else:
                if loss < state["best_loss"]:
                    state["best_loss"], state["best_theta"] = loss, np.asarray(theta)
                state["good_theta"] = np.asarray(theta)
                theta, opt_state = new_theta, new_opt
                state["scale"] = min(1.0, 1.5 * state["scale"])
            it += 1
            state["iteration"] = it
            if progress:
                _progress(it, iterations, loss, state["best_loss"], float(gnorm), time.perf_counter() - t0)
            if it % checkpoint_every == 0 or it == iterations:
                checkpoint()
            if time_budget is not None and time.perf_counter() - t_start > time_budget:
                break
        # The last update's output has not been evaluated yet: do it (forward only).
        loss, aux = objective.loss_jit(theta, weights)
        if math.isfinite(float(loss)) and not bool(np.any(np.asarray(aux[0].diverged) > 0)):
            if float(loss) < state["best_loss"]:
                state["best_loss"], state["best_theta"] = float(loss), np.asarray(theta)
        checkpoint()
    except KeyboardInterrupt:
        # Drop a half-done iteration so that the checkpoint is consistent.
        del state["history"][it:]
        state["iteration"] = it
        checkpoint(interrupted=True)
        if progress:
            print("\ninterrupted: state saved; continue with --resume", file=sys.stderr)
        return result(interrupted=True)
    finally:
        if progress:
            print(file=sys.stderr)
    return result()
