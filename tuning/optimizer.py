"""The tuning loops: a population of Adam chains, one Adam chain, or CMA-ES.

The gradient methods evaluate the loss and its gradient through the simulator
in one jitted update that is compiled once per run (its inputs are host arrays
of fixed type, so neither a changed step size nor a sharded output triggers a
recompilation); CMA-ES (pycma) evaluates each generation as one vmapped batch
of forward runs. All three checkpoint every few steps and on Ctrl-C, and can
resume.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fjsac_jax.progress import Progress

from . import population as pop
from .checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from .losses import LossTerms, LossWeights
from .objective import Objective
from .spec import DEFAULT_LR, OptimiserSpec

#: An iterate whose loss exceeds this multiple of the best so far is treated like a diverged
#: one: it has gone unstable (torques blowing up) without yet crossing the divergence bound.
REJECT_FACTOR = 10.0
#: Tuning methods: ``"population"`` (Adam chains), ``"adam"`` (one chain) and ``"cmaes"`` (pycma).
METHODS = ("population", "adam", "cmaes")


def schedule_factor(fraction: float, warmup: float) -> float:
    """Step-size factor at ``fraction`` ∈ [0, 1] of the run: linear warmup from 0.1, then cosine to 0.05."""
    fraction = min(max(fraction, 0.0), 1.0)
    if fraction < warmup:
        return 0.1 + 0.9 * fraction / warmup
    phase = (fraction - warmup) / max(1.0 - warmup, 1e-12)
    return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * phase))


def make_schedule(lr: float, iterations: int) -> optax.Schedule:
    """Warmup (10 % of the run, at most 10 steps) then cosine decay to lr / 20."""
    warmup = max(1, min(10, iterations // 10))
    return optax.warmup_cosine_decay_schedule(
        init_value=lr / 10, peak_value=lr, warmup_steps=warmup,
        decay_steps=max(iterations, warmup + 1), end_value=lr / 20,
    )


@dataclasses.dataclass
class TuneResult:
    """Outcome of :func:`run_tuning`.

    Attributes:
        best_theta: θ of the lowest train loss among evaluated points with no diverged member.
        best_loss: that loss.
        history: one dict per step (losses, terms of the best chain, gradient norm, time).
        theta: the point the run would evaluate next (best chain's, for a population).
        interrupted: the loop stopped on Ctrl-C (everything so far is saved).
        validation: with validation tasks, one row per check (the step, the train loss of the best point
            then, its validation loss); ``best_theta`` is then the checked point of the lowest
            validation loss and ``best_loss`` its train loss.
        stopped_early: the validation loss had not improved for ``patience`` checks.
    """

    best_theta: np.ndarray
    best_loss: float
    history: list[dict[str, Any]]
    theta: np.ndarray
    interrupted: bool = False
    validation: list[dict[str, Any]] | None = None
    stopped_early: bool = False


class Validation:
    """The validation tasks' verdict: which checked point is returned, and when to stop.

    Every check scores the run's best point so far (lowest train loss) on the validation tasks; the
    point of the lowest score is kept. ``patience`` checks without a lower score stop the run (0: never).
    """

    def __init__(self, score: Callable[[np.ndarray], float], patience: int = 0):
        self.score, self.patience = score, int(patience)
        self.best, self.theta, self.train_loss, self.since = math.inf, None, math.inf, 0
        self.history: list[dict[str, Any]] = []
        self._last: tuple[np.ndarray, float] | None = None  # the point scored last, and its score

    def check(self, iteration: int, theta: np.ndarray, train_loss: float) -> None:
        """Score ``theta`` (the best point after ``iteration`` steps) unless it was the last one scored."""
        theta = np.asarray(theta)
        if self._last is not None and np.array_equal(self._last[0], theta):
            value = self._last[1]  # the same point: no new information
        else:
            value = float(self.score(theta))
            self._last = (theta.copy(), value)
        self.history.append({"iteration": int(iteration),
                             "train_loss": float(train_loss) if math.isfinite(train_loss) else None,
                             "validation_loss": value if math.isfinite(value) else None})
        if math.isfinite(value) and value < self.best:
            self.best, self.theta, self.train_loss, self.since = value, np.asarray(theta).copy(), float(train_loss), 0
        else:
            self.since += 1

    def stop(self) -> bool:
        """Whether ``patience`` checks in a row found no lower validation loss."""
        return bool(self.patience) and self.since >= self.patience

    def meta(self) -> dict[str, Any]:
        """The checkpoint's record of the checks (the chosen point itself goes with the arrays)."""
        return {"best": self.best, "train_loss": self.train_loss, "since": self.since, "history": self.history}

    def restore(self, meta: dict[str, Any], theta) -> None:
        """Continue from :meth:`meta` and the chosen point ``theta`` of a checkpoint."""
        self.best, self.train_loss = float(meta["best"]), float(meta["train_loss"])
        self.since, self.history = int(meta["since"]), list(meta["history"])
        self.theta = None if theta is None else np.asarray(theta)


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def _terms_row(aux, index: int | None = None) -> dict[str, Any]:
    terms: LossTerms = aux[0]
    member = np.asarray(aux[1])
    pick = (lambda a: np.asarray(a)) if index is None else (lambda a: np.asarray(a)[index])
    row = {"member_loss": pick(member).tolist()}
    for name in LossTerms._fields:
        row[name] = pick(getattr(terms, name)).tolist()
    return row


def _invalid(losses: np.ndarray, diverged: np.ndarray, best: float) -> np.ndarray:
    """Diverged, non-finite, or above ``REJECT_FACTOR`` × the best loss so far."""
    return diverged | ~np.isfinite(losses) | (losses > REJECT_FACTOR * best)


def _any_diverged(aux) -> bool:
    """Whether any member of one evaluation (the loss's ``aux``) diverged."""
    return bool(np.any(np.asarray(aux[0].diverged) > 0))


def _invalid_one(loss: float, aux, best: float) -> bool:
    """:func:`_invalid` of a single chain's evaluation."""
    return bool(_invalid(np.asarray([float(loss)]), np.asarray([_any_diverged(aux)]), best)[0])


class RunIO(NamedTuple):
    """How a tuning run meets the outside: where it checkpoints, whether it resumes, whom it tells.

    Attributes:
        checkpoint_dir: the folder of the run's checkpoint (None: none is written).
        resume: continue from the checkpoint in ``checkpoint_dir``.
        on_checkpoint: called with the best result so far at every checkpoint (and on Ctrl-C).
        on_iteration: called with each history row as it is made.
        progress: print a progress bar.
    """

    checkpoint_dir: str | os.PathLike[str] | None = None
    resume: bool = False
    on_checkpoint: Callable[[TuneResult], None] | None = None
    on_iteration: Callable[[dict[str, Any]], None] | None = None
    progress: bool = True


#: A run that writes nothing and prints nothing (the tests' and the studies' runs).
QUIET = RunIO(progress=False)


def run_tuning(
    objective: Objective,
    optimiser: OptimiserSpec = OptimiserSpec(),
    *,
    seed: int = 0,
    weights: LossWeights = LossWeights(),
    validation: Validation | None = None,
    io: RunIO = RunIO(),
    timed_schedule: bool = False,
) -> TuneResult:
    """Minimise the objective from the parametrisation's starting θ, as ``optimiser`` says.

    ``method="population"`` runs ``chains`` Adam chains from the start, with
    peak step sizes on a ladder around ``lr`` (see :mod:`tuning.population`),
    all evaluated in one vmapped update per step. ``method="adam"`` runs one
    chain and, when an iterate diverges, backtracks along the last step (½, ¼,
    ⅛, forward runs only) or returns to the last good point with reset moments
    and half the step. ``method="cmaes"`` runs pycma's CMA-ES (initial step
    size ``lr``, its default population size, ``seed``), one vmapped batch of
    forward runs per generation; ``iterations`` counts generations.
    (:meth:`OptimiserSpec.of` gives each method its own default steps and ``lr``.)

    The gradient methods follow a warmup-cosine step-size schedule over
    ``iterations`` steps; ``time_budget`` (seconds, compilation included) stops
    any method earlier. With ``timed_schedule`` the schedule runs over the
    time budget instead, so the run uses all of it (``iterations`` is then
    only a cap): how ``fjsac-compare`` gives every method the same budget.
    Every ``checkpoint_every`` steps (and on Ctrl-C) the state is saved to ``io.checkpoint_dir`` and
    ``io.on_checkpoint`` is called with the best result so far; ``io.on_iteration``
    receives each history row as it is made. With a :class:`Validation`, the start and every
    ``validate_every`` steps' best point are scored on its tasks; the best-scored point is returned and
    the run stops when it asks to.

    Raises:
        ValueError: for a non-positive iteration count, learning rate or chain
            count, an unknown method, or a missing or unreadable checkpoint with
            ``resume=True``.
    """
    runner, ckpt = _started(objective, optimiser, seed, weights, validation, io, timed_schedule)
    bar = Progress("tuning", optimiser.iterations, enabled=io.progress)

    def checkpoint(interrupted=False) -> None:
        if ckpt is not None:
            runner.save(ckpt)
        if io.on_checkpoint is not None:
            io.on_checkpoint(runner.result(interrupted))

    try:
        runner.validate(optimiser.validate_every)  # the start, or a check an interruption came before
        _steps(runner, optimiser, io, bar, checkpoint)
        runner.finish()
        runner.validate(optimiser.validate_every, final=True)
        checkpoint()
    except KeyboardInterrupt:
        runner.drop_partial()
        checkpoint(interrupted=True)
        bar.close("interrupted: state saved; continue with --resume")
        return runner.result(interrupted=True)
    bar.close()
    return runner.result()


def _started(objective: Objective, optimiser: OptimiserSpec, seed: int, weights: LossWeights,
             validation: Validation | None, io: RunIO, timed_schedule: bool) -> tuple[_Loop, Path | None]:
    """The run's loop at its start, or where its checkpoint left it (``io.resume``), and the checkpoint's path."""
    if optimiser.checkpoint_every < 1 or optimiser.validate_every < 1:
        raise ValueError("checkpoint_every and validate_every must be >= 1")
    runner = _make_runner(objective, optimiser, seed, weights,
                          optimiser.time_budget if timed_schedule else None, timed_schedule)
    runner.validation = validation
    ckpt = Path(io.checkpoint_dir) / CHECKPOINT_NAME if io.checkpoint_dir is not None else None
    if io.resume:
        if ckpt is None:
            raise ValueError("resume=True needs a checkpoint_dir")
        runner.restore(ckpt)
    return runner, ckpt


def _steps(runner: _Loop, optimiser: OptimiserSpec, io: RunIO, bar: Progress, checkpoint: Callable[[], None]) -> None:
    """The steps until the iterations, the time budget, convergence or the validation's patience end them."""
    iterations, time_budget = optimiser.iterations, optimiser.time_budget
    while runner.iteration < iterations:
        t0 = time.perf_counter()
        row = runner.step()
        if io.on_iteration is not None:
            io.on_iteration(row)
        it = runner.iteration
        runner.validate(optimiser.validate_every)
        bar.update(it, f"loss {row['loss']:.4f} best {runner.best_loss:.4f} {time.perf_counter() - t0:5.2f} s/step "
                       f"invalid {runner.invalid}/{runner.evaluations}" + _validation_text(runner.validation))
        if it % optimiser.checkpoint_every == 0 or it == iterations:
            checkpoint()
        if (time_budget is not None and runner.elapsed() > time_budget) or runner.converged() or runner.stop():
            break


def _make_runner(objective: Objective, optimiser: OptimiserSpec, seed: int, weights: LossWeights,
                 schedule_budget: float | None, timed_schedule: bool) -> _Loop:
    """The method's loop, its arguments checked."""
    method, lr, chains, iterations = optimiser.method, optimiser.lr, optimiser.chains, optimiser.iterations
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    lr = DEFAULT_LR[method] if lr is None else lr
    if iterations < 1 or not lr > 0 or chains < 1:
        raise ValueError("iterations and chains must be >= 1 and lr > 0")
    if method == "adam" and objective.pool is not None:
        raise ValueError("a task pool (fresh tasks every step) needs the population or CMA-ES, not method 'adam'")
    if timed_schedule and not (schedule_budget and schedule_budget > 0):
        raise ValueError("timed_schedule=True needs a time_budget > 0")
    loop = {"population": _PopulationLoop, "adam": _AdamLoop, "cmaes": _CMALoop}[method]
    return loop(objective, lr=lr, chains=chains if method == "population" else 1, seed=seed,
                weights=weights, iterations=iterations, time_budget=schedule_budget)


def _validation_text(validation: Validation | None) -> str:
    if validation is None or not validation.history:
        return ""
    last = validation.history[-1]["validation_loss"]
    return f" validation {last:.4f} (best {validation.best:.4f})" if last is not None else " validation diverged"


class _Loop:
    """Shared bookkeeping: best point, history, timing, checkpoint metadata, the validation's choice."""

    name = ""
    validation: Validation | None = None
    stopped_early = False

    def __init__(self, objective: Objective, *, lr, chains, seed, weights, iterations, time_budget):
        self.objective, self.lr, self.chains, self.seed = objective, float(lr), int(chains), int(seed)
        self.iterations, self.time_budget = iterations, time_budget
        theta0 = np.asarray(objective.parametrization.init())
        self.weights = LossWeights(*(np.asarray(w, theta0.dtype) for w in weights))
        self.iteration, self.best_loss, self.best_theta = 0, math.inf, theta0
        self.history: list[dict[str, Any]] = []
        self.invalid = self.evaluations = 0
        self.t_start = time.perf_counter()

    def elapsed(self) -> float:
        """Seconds since the run started (resumed runs continue their clock)."""
        return time.perf_counter() - self.t_start

    def fraction(self) -> float:
        """How far along the step-size schedule (over ``iterations`` steps, or the time budget) the run is."""
        if self.time_budget:
            return min(1.0, self.elapsed() / self.time_budget)
        return self.iteration / self.iterations

    def converged(self) -> bool:
        """Whether the method has nothing left to do (CMA-ES's own stopping rules)."""
        return False

    def warmup(self) -> float:
        return 0.1 if self.time_budget else min(0.1, 10.0 / self.iterations)

    def offer(self, loss: float, theta: np.ndarray) -> None:
        if loss < self.best_loss:
            self.best_loss, self.best_theta = float(loss), np.asarray(theta).copy()

    def offer_step(self, losses: np.ndarray, thetas: np.ndarray, bad: np.ndarray) -> None:
        """Offer one step's valid points.

        On a fixed member set the lowest loss so far is kept. On a task pool the losses of different
        steps score different draws and do not compare: the step's best point is kept (the validation
        tasks, when given, choose among those), and the lowest loss only scales the rejection test.
        """
        if self.objective.pool is None:
            for k in np.flatnonzero(~bad):
                self.offer(losses[k], thetas[k])
        elif not bad.all():
            k = int(np.argmin(np.where(bad, np.inf, losses)))
            self.best_theta = np.asarray(thetas[k]).copy()
            self.best_loss = min(self.best_loss, float(losses[k]))

    def meta(self) -> dict[str, Any]:
        meta = {"method": self.name, "chains": self.chains, "iteration": self.iteration, "best_loss": self.best_loss,
                "seed": self.seed, "lr": self.lr, "invalid": self.invalid, "evaluations": self.evaluations}
        if self.validation is not None:
            meta["validation"] = self.validation.meta()
        return meta

    def validate(self, every: int, final: bool = False) -> None:
        """Score the best point on the validation tasks at the start, every ``every`` steps and at the end."""
        v = self.validation
        last = v.history[-1]["iteration"] if v is not None and v.history else None
        if v is None or last == self.iteration:
            return
        if last is None or final or self.iteration % every == 0:
            v.check(self.iteration, self.best_theta, self.best_loss)

    def stop(self) -> bool:
        """Whether the validation tasks stop the run (recorded as stopped early)."""
        self.stopped_early = self.validation is not None and self.validation.stop()
        return self.stopped_early

    def arrays(self, **arrays) -> dict[str, np.ndarray]:
        """The checkpoint's arrays: the method's own, and the validation's chosen point."""
        if self.validation is not None and self.validation.theta is not None:
            arrays["validation_theta"] = self.validation.theta
        return arrays

    def selected(self, result: TuneResult) -> TuneResult:
        """``result`` with the validation's choice as the returned point (unchanged without validation)."""
        v = self.validation
        result.stopped_early = self.stopped_early
        if v is None:
            return result
        result.validation = list(v.history)
        if v.theta is not None:
            result.best_theta, result.best_loss = v.theta.copy(), v.train_loss
        return result

    def restore_meta(self, meta, history, arrays) -> None:
        if self.validation is not None:
            if "validation" not in meta:
                raise ValueError("the checkpoint was written without validation tasks; resume without them or "
                                 "delete it to start again")
            self.validation.restore(meta["validation"], arrays.get("validation_theta"))
        self.iteration, self.best_loss = int(meta["iteration"]), float(meta["best_loss"])
        self.invalid, self.evaluations = int(meta["invalid"]), int(meta["evaluations"])
        self.history = history[: self.iteration]
        self.best_theta = np.asarray(arrays["best_theta"])
        if self.history:
            self.t_start = time.perf_counter() - self.history[-1]["time"]

    def drop_partial(self) -> None:
        del self.history[self.iteration:]

    def finish(self) -> None:
        """Hook after the last step (the single chain evaluates its last update)."""


class _PopulationLoop(_Loop):
    name = "population"

    def __init__(self, objective, **kw):
        super().__init__(objective, **kw)
        self.optimizer, self.update = population_update(objective, self.chains)
        self.state = pop.initial_state(self.best_theta, self.optimizer, self.lr, self.chains, self.seed)

    def step(self) -> dict[str, Any]:
        it, state = self.iteration, self.state
        factor = schedule_factor(self.fraction(), self.warmup())
        steps = (state.lrs * factor).astype(state.thetas.dtype)
        new, new_opt, loss, aux, gnorm = _host(self.update(state.thetas, state.opt_state, self.weights, steps,
                                                           self.objective.draw(it), self.objective.data))
        diverged = np.asarray(aux[0].diverged).max(axis=1) > 0
        bad = _invalid(loss, diverged, self.best_loss)
        self.evaluations += len(bad)
        self.invalid += int(bad.sum())
        self.offer_step(loss, state.thetas, bad)
        stale = np.where(bad, state.stale + 1, 0)
        best, replace = pop.select(loss, bad, stale, it)
        row_index = best if best is not None else int(np.argmin(loss))
        row = {"iteration": it, "time": self.elapsed(), "loss": float(loss[row_index]),
               "rejected": best is None, "chain_loss": loss.tolist(), "chain_rejected": bad.tolist(),
               "chain_lr": state.lrs.tolist(), "step_scale": factor, "grad_norm": float(gnorm[row_index]),
               "replaced": replace, **_terms_row(aux, row_index)}
        nxt = pop.PopulationState(new, new_opt, state.lrs, stale)
        if best is None:
            # No valid chain: every chain restarts from the best point so far with fresh moments and
            # half its step size (the population's analogue of a rejected iteration).
            fresh = pop.initial_state(self.best_theta, self.optimizer, 1.0, self.chains, self.seed)
            nxt = pop.PopulationState(fresh.thetas, fresh.opt_state, 0.5 * state.lrs, np.zeros_like(stale))
        else:
            nxt = pop.exploit(nxt, best, replace, self.seed, it)
        self.state = nxt
        self.history.append(row)
        self.iteration += 1
        return row

    def save(self, path: Path) -> None:
        s = self.state
        save_checkpoint(path, self.arrays(thetas=s.thetas, lrs=s.lrs, stale=s.stale, best_theta=self.best_theta),
                        self.meta(), self.history, s.opt_state)

    def restore(self, path: Path) -> None:
        arrays, meta, history, opt = load_checkpoint(path, self.state.opt_state,
                                                     {"method": self.name, "chains": self.chains})
        try:
            self.state = pop.PopulationState(np.asarray(arrays["thetas"]), opt, np.asarray(arrays["lrs"]),
                                             np.asarray(arrays["stale"]))
            if self.state.thetas.shape != self.state_shape():
                raise KeyError("thetas")
            self.restore_meta(meta, history, arrays)
        except KeyError as exc:
            raise ValueError(f"checkpoint {path} is corrupted (missing or mismatched {exc}); delete it to start "
                             "again") from None

    def state_shape(self) -> tuple[int, int]:
        return self.chains, self.best_theta.shape[0]

    def result(self, interrupted: bool = False) -> TuneResult:
        return self.selected(TuneResult(self.best_theta.copy(), self.best_loss, self.history,
                                        self.state.thetas[0].copy(), interrupted))


class _AdamLoop(_Loop):
    """One Adam chain with backtracking at diverged iterates (the earlier default method)."""

    name = "adam"

    def __init__(self, objective, **kw):
        super().__init__(objective, **kw)
        self.optimizer, self.update = adam_update(objective)
        self.theta = self.best_theta.copy()
        self.good_theta = self.theta.copy()
        self.opt_state = _host(self.optimizer.init(jnp.asarray(self.theta)))
        self.scale = 1.0

    def step(self) -> dict[str, Any]:
        it = self.iteration
        step = np.asarray(self.scale * self.lr * schedule_factor(self.fraction(), self.warmup()), self.theta.dtype)
        new, new_opt, loss, aux, gnorm = _host(self.update(self.theta, self.opt_state, self.weights, step))
        loss = float(loss)
        bad = _invalid_one(loss, aux, self.best_loss)
        self.evaluations += 1
        self.invalid += int(bad)
        row = {"iteration": it, "time": self.elapsed(), "loss": loss, "rejected": bad, "step_scale": self.scale,
               "grad_norm": float(gnorm), **_terms_row(aux)}
        if bad:
            self._backtrack()
        else:
            self.offer(loss, self.theta)
            self.good_theta = self.theta
            self.theta, self.opt_state = new, new_opt
            self.scale = min(1.0, 1.5 * self.scale)
        self.history.append(row)
        self.iteration += 1
        return row

    def _backtrack(self) -> None:
        """After an invalid iterate: the largest fraction of the last step that stays valid."""
        delta = self.theta - self.good_theta
        loss_fn = self.objective.loss_jit
        for fraction in (0.5, 0.25, 0.125):
            candidate = np.asarray(self.objective.parametrization.project(self.good_theta + fraction * delta))
            loss, aux = loss_fn(candidate, self.weights)
            if not _invalid_one(loss, aux, self.best_loss):
                self.theta = candidate
                return
        self.scale *= 0.5
        self.theta = self.good_theta
        self.opt_state = _host(self.optimizer.init(jnp.asarray(self.theta)))

    def finish(self) -> None:
        # The last update's output has not been evaluated yet: do it (forward only).
        loss, aux = self.objective.loss_jit(self.theta, self.weights)
        if math.isfinite(float(loss)) and not _any_diverged(aux):
            self.offer(float(loss), self.theta)

    def save(self, path: Path) -> None:
        save_checkpoint(path, self.arrays(theta=self.theta, good_theta=self.good_theta, best_theta=self.best_theta,
                                          scale=np.asarray(self.scale)), self.meta(), self.history, self.opt_state)

    def restore(self, path: Path) -> None:
        arrays, meta, history, opt = load_checkpoint(path, self.opt_state, {"method": self.name})
        try:
            self.theta, self.good_theta = np.asarray(arrays["theta"]), np.asarray(arrays["good_theta"])
            self.scale = float(arrays["scale"])
            if self.theta.shape != self.best_theta.shape:
                raise KeyError("theta")
            self.opt_state = opt
            self.restore_meta(meta, history, arrays)
        except KeyError as exc:
            raise ValueError(f"checkpoint {path} is corrupted (missing or mismatched {exc}); delete it to start "
                             "again") from None

    def result(self, interrupted: bool = False) -> TuneResult:
        return self.selected(TuneResult(self.best_theta.copy(), self.best_loss, self.history, self.theta.copy(),
                                        interrupted))


class _CMALoop(_Loop):
    """pycma's CMA-ES on the same objective; each generation is one vmapped batch of forward runs.

    The checkpoint stores every generation's candidates and losses, and a resume
    replays them through a fresh, identically seeded strategy (``ask`` then
    ``tell`` with the stored values, no simulation): the state comes back exactly,
    without pickling pycma's objects.
    """

    name = "cmaes"

    def __init__(self, objective, **kw):
        super().__init__(objective, **kw)
        try:
            import cma
        except ImportError:
            raise ValueError("--method cmaes needs pycma: pip install 'fjsac-jax[compare]' "
                             "(or pip install cma)") from None
        self.cma = cma
        self.evaluate = batched_loss(objective)
        self.es = self._new_strategy()
        self.asked: list[np.ndarray] = []
        self.told: list[np.ndarray] = []

    def _new_strategy(self):
        lower, upper = self.objective.parametrization.theta_bounds()
        return self.cma.CMAEvolutionStrategy(np.asarray(self.best_theta, float), self.lr, {
            "bounds": [lower.tolist(), upper.tolist()], "seed": self.seed + 1, "verbose": -9})

    def step(self) -> dict[str, Any]:
        it = self.iteration
        candidates = np.asarray(self.es.ask(), float)
        loss, aux = _host(self.evaluate(candidates, self.weights, self.objective.draw(it)))
        diverged = np.asarray(aux[0].diverged).max(axis=1) > 0
        bad = _invalid(loss, diverged, self.best_loss)
        self.evaluations += len(bad)
        self.invalid += int(bad.sum())
        self.offer_step(loss, candidates, bad)
        told = np.where(np.isfinite(loss), loss, 1e12)
        self.es.tell(list(candidates), told.tolist())
        self.asked.append(candidates)
        self.told.append(told)
        best = int(np.argmin(np.where(bad, np.inf, loss))) if not bad.all() else int(np.argmin(loss))
        row = {"iteration": it, "time": self.elapsed(), "loss": float(loss[best]), "rejected": bool(bad.all()),
               "chain_loss": loss.tolist(), "chain_rejected": bad.tolist(), "step_scale": float(self.es.sigma),
               "grad_norm": float("nan"), **_terms_row(aux, best)}
        self.history.append(row)
        self.iteration += 1
        return row

    def converged(self) -> bool:
        return bool(self.es.stop())

    def save(self, path: Path) -> None:
        dims = self.best_theta.shape[0]
        asked = np.asarray(self.asked) if self.asked else np.zeros((0, 0, dims))
        told = np.asarray(self.told) if self.told else np.zeros((0, 0))
        save_checkpoint(path, self.arrays(asked=asked, told=told, best_theta=self.best_theta), self.meta(),
                        self.history, ())

    def restore(self, path: Path) -> None:
        arrays, meta, history, _ = load_checkpoint(path, (), {"method": self.name, "seed": self.seed})
        try:
            asked, told = np.asarray(arrays["asked"], float), np.asarray(arrays["told"], float)
            if asked.shape[0] != int(meta["iteration"]) or told.shape != asked.shape[:2]:
                raise KeyError("asked")
            es = self._new_strategy()
            for candidates, values in zip(asked, told, strict=True):
                replay = np.asarray(es.ask(), float)
                if replay.shape != candidates.shape or not np.allclose(replay, candidates, rtol=1e-9, atol=1e-12):
                    raise ValueError(f"checkpoint {path} does not replay through this pycma "
                                     f"{self.cma.__version__} (a different version or settings); delete it to "
                                     "start again")
                es.tell(list(candidates), values.tolist())
            self.es, self.asked, self.told = es, list(asked), list(told)
            self.restore_meta(meta, history, arrays)
        except KeyError as exc:
            raise ValueError(f"checkpoint {path} is corrupted (missing or mismatched {exc}); delete it to start "
                             "again") from None

    def result(self, interrupted: bool = False) -> TuneResult:
        return self.selected(TuneResult(self.best_theta.copy(), self.best_loss, self.history,
                                        np.asarray(self.es.mean, float).copy(), interrupted))


def batched_loss(objective: Objective) -> Callable:
    """Jitted ``(thetas (P, n), weights, draw=None) -> (loss (P,), aux)``: the loss of many gain sets in one batch."""
    if "batched_loss" not in objective.cache:
        batched = jax.jit(jax.vmap(objective.loss, in_axes=(0, None, None)))
        objective.cache["batched_loss"] = lambda thetas, weights, draw=None: batched(thetas, weights, draw)
    return objective.cache["batched_loss"]


def population_update(objective: Objective, chains: int):
    """The population method's ``(optimizer, jitted update)``, made once per objective and chain count."""
    key = ("population", chains)
    if key not in objective.cache:
        optimizer = pop.make_optimizer()
        objective.cache[key] = (optimizer, pop.make_population_update(objective, optimizer))
    return objective.cache[key]


class UpdateAhead:
    """The population method's update compiled in a thread, for an objective not yet built.

    :func:`compile_ahead` starts it from an objective of the same members' shapes whose normalisers
    are not computed (``make_objective(..., normalise=False)``); :meth:`install` hands it to the
    objective that is then built, so its first step finds the program compiled. The update's data
    (members, normalisers) is an argument of the program, so the two objectives' values may differ;
    where the shapes or the rollout's static config do, the update compiles as it would have.
    """

    def __init__(self, objective: Objective, chains: int, args: tuple):
        self.chains, self.static, self.num_train = chains, objective.static, objective.num_train
        self._jitted = population_update(objective, chains)[1]
        self._result: list = []
        self.lowered = threading.Event()  # set once tracing is over (what remains, XLA's compile, frees the GIL)
        # Not a daemon: a process that ends (an error, Ctrl-C) waits for XLA's compile to return, which
        # aborts the process when it is torn down under it.
        self._thread = threading.Thread(target=self._compile, args=(args,), daemon=False, name="fjsac-compile")
        self._thread.start()

    def _compile(self, args) -> None:
        try:
            lowered = self._jitted.trace(*args).lower()
            self.lowered.set()
            self._result.append(lowered.compile())
        except Exception as exc:  # noqa: BLE001  (the first step then compiles as usual, and reports it)
            self._result.append(exc)
        finally:
            self.lowered.set()

    def install(self, objective: Objective) -> bool:
        """Give ``objective`` the compiled update (False, and nothing changed, where it is not its program)."""
        if objective.static != self.static or objective.num_train != self.num_train:
            return False
        optimizer, jitted = population_update(objective, self.chains)
        objective.cache[("population", self.chains)] = (optimizer, _Prepared(self, jitted))
        return True

    def compiled(self):
        """The compiled program (waiting for it), or None where compiling it failed."""
        self._thread.join()
        result = self._result[0]
        return None if isinstance(result, Exception) else result


class _Prepared:
    """A jitted update that runs the program compiled ahead while its arguments' types are that program's."""

    def __init__(self, ahead: UpdateAhead, jitted: Callable):
        self._ahead, self._jitted, self._compiled = ahead, jitted, None

    def __call__(self, *args):
        if self._ahead is not None:
            self._compiled, self._ahead = self._ahead.compiled(), None
        if self._compiled is not None:
            try:
                return self._compiled(*args)
            except TypeError:  # other shapes or types than those it was compiled for: the jit compiles them
                self._compiled = None
        return self._jitted(*args)


def compile_ahead(objective: Objective, optimiser: OptimiserSpec, seed: int,
                  weights: LossWeights) -> UpdateAhead | None:
    """Start compiling, in a thread, the update a run of ``optimiser`` on ``objective`` takes first.

    ``objective`` may lack its normalisers (``make_objective(..., normalise=False)``): the program
    depends on their shapes alone. Only the population method's update takes its data as an
    argument; for the other methods None.
    """
    if optimiser.method != "population" or objective.data is None:
        return None
    runner = _make_runner(objective, optimiser, seed, weights, None, False)
    state = runner.state
    steps = (state.lrs * 0.0).astype(state.thetas.dtype)
    data = objective.data
    shapes = (data[0], *(jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype), d)
                          for d in data[1:]))
    return UpdateAhead(objective, runner.chains, (state.thetas, state.opt_state, runner.weights, steps,
                                                  objective.draw(0), shapes))


def adam_update(objective: Objective):
    """The single-chain method's ``(optimizer, jitted update)``, made once per objective."""
    if "adam" not in objective.cache:
        optimizer = optax.apply_if_finite(pop.make_optimizer(), max_consecutive_errors=20)
        objective.cache["adam"] = (optimizer, _make_adam_update(objective, optimizer))
    return objective.cache["adam"]


def _make_adam_update(objective: Objective, optimizer: optax.GradientTransformation) -> Callable:
    """Jitted ``(theta, opt_state, weights, step) -> (theta', state', loss, aux, |g|)`` of one chain."""
    param = objective.parametrization
    value_and_grad = jax.value_and_grad(objective.loss, has_aux=True)

    def adam_update(theta, opt_state, weights, step):
        (loss, aux), grad = value_and_grad(theta, weights)
        updates, new_state = optimizer.update(grad, opt_state, theta)
        return param.project(theta - step * updates), new_state, loss, aux, optax.tree.norm(grad)

    return jax.jit(adam_update)
