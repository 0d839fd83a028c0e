import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.commands import tune
from fjsac_jax.commands.flags import parse_k_list
from tuning.aggregate import Aggregation, aggregate
from tuning.losses import LossWeights, soft_corner_overshoots
from tuning.objective import make_objective
from tuning.optimizer import QUIET, RunIO, run_tuning
from tuning.parametrization import make_parametrization
from tuning.spec import OptimiserSpec

#: Relative agreement of jax.grad with central finite differences.
GRAD_RTOL = 1e-4


def test_soft_overshoot_within_1mm_of_hard_metric():
    r = fj.simulate(fj.default_plant(200.0), fj.paper_gains())
    hard = np.asarray(fj.corner_overshoots(r))
    soft_overshoots = jax.jit(soft_corner_overshoots)  # one program, not a hundred eager ones
    soft = np.asarray(soft_overshoots(r))
    assert hard.min() > 0.05  # a typical rollout with cm-level overshoots
    assert np.all(soft >= hard - 1e-12)  # log-sum-exp never understates
    assert np.abs(soft - hard).max() < 1e-3
    # Same on the tuner's decimated sampling.
    r10 = fj.simulate(fj.default_plant(200.0), fj.paper_gains(), fj.SimConfig(save_every=10))
    assert np.abs(np.asarray(soft_overshoots(r10)) - hard).max() < 1e-3


def test_aggregates():
    x = jnp.array([1.0, 2.0, 3.0, 10.0, 4.0])
    assert float(aggregate(x, "mean")) == pytest.approx(4.0)
    soft = float(aggregate(x, "softmax", temperature=2.0))
    assert 4.0 < soft < 10.0
    assert float(aggregate(x, "softmax", temperature=200.0)) == pytest.approx(10.0 - np.log(5) / 200, abs=1e-6)
    assert float(aggregate(x, "cvar", alpha=0.6)) == pytest.approx(7.0)  # worst 2 of 5
    assert float(aggregate(x, "cvar", alpha=0.0)) == pytest.approx(4.0)
    with pytest.raises(ValueError, match="aggregate"):
        aggregate(x, "median")
    with pytest.raises(ValueError, match="alpha"):
        aggregate(x, "cvar", alpha=1.0)


def test_cvar_gradient_off_ties_and_at_ties():
    cvar = lambda v: aggregate(v, "cvar", alpha=0.6)  # noqa: E731  (worst 2 of 5)
    # Off ties: the gradient of the mean of the two largest is 1/2 on each of them.
    g = jax.grad(cvar)(jnp.array([1.0, 2.0, 3.0, 10.0, 4.0]))
    np.testing.assert_allclose(np.asarray(g), [0.0, 0.0, 0.0, 0.5, 0.5])
    # Three members tied for two slots: the value is unchanged and the tied ones share.
    x = jnp.array([1.0, 4.0, 4.0, 4.0, 2.0])
    assert float(cvar(x)) == pytest.approx(4.0)
    np.testing.assert_allclose(np.asarray(jax.grad(cvar)(x)), [0.0, 1 / 3, 1 / 3, 1 / 3, 0.0])
    # All equal up to round-off (the tuning start): the mean's gradient, whatever the last bits.
    noisy = 2.5 + jnp.array([0.0, 1e-16, -4e-16, 2e-16, 0.0])
    np.testing.assert_allclose(np.asarray(jax.grad(cvar)(noisy)), np.full(5, 0.2))


def test_parametrization_roundtrip_freeze_bounds():
    g = fj.paper_gains()
    p = make_parametrization(g, "DSAC", freeze=["sigma_u", "gamma_pe[1]"], span=10.0)
    assert p.free.sum() == 38 - 4 - 1
    assert "gamma_pe[1]" not in p.names and "gamma_pe[0]" in p.names
    back = p.to_gains(p.init())
    for a, b in zip(back, g, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14)
    far = p.project(p.init() + 100.0)
    top = p.to_gains(far)
    np.testing.assert_allclose(top.gamma_pe, [800, 80, 500, 500], rtol=1e-12)  # entry 1 frozen
    np.testing.assert_allclose(top.k_v, [180.0, 180.0], rtol=1e-12)  # K_v capped by stability
    np.testing.assert_allclose(top.sigma_u, g.sigma_u)
    dm = make_parametrization(fj.paper_gains("DMSAC"), "DMSAC")
    assert dm.free.sum() == 4 + 4 + 4 + 2
    with pytest.raises(ValueError, match="unknown gain entry"):
        make_parametrization(g, "DSAC", tune=["gamma_zz"])
    with pytest.raises(ValueError, match="starting value is 0"):
        make_parametrization(fj.paper_gains("DMSAC"), "DSAC")


@pytest.fixture(scope="module")
def full_60s():
    """The 60 s loss over two plants (every gain free, per-step checkpointing on) and its gradient."""
    p = make_parametrization(fj.paper_gains(), "DSAC")
    plants = fj.plant_batch(stiffness=[300.0, 700.0])
    cfg = fj.SimConfig(save_every=10)
    obj = make_objective(p, plants, cfg, aggregation=Aggregation("mean"), remat=True)
    (value, _), grad = obj.value_and_grad(p.init(), LossWeights())
    return p, plants, cfg, obj, value, grad


@pytest.mark.slow
@pytest.mark.xdist_group("full_60s")  # with the remat check: the 60 s gradient is computed once
def test_grad_of_full_60s_loss_matches_finite_differences(full_60s):
    p, _, _, obj, value, grad = full_60s
    w = LossWeights()
    theta = p.init()
    names = p.names
    h = 1e-5
    checked = 0
    for entry in ("gamma_pe[0]", "sigma_x[2]", "k_v[0]", "gamma_iu[3]"):
        i = names.index(entry)
        e = jnp.zeros_like(theta).at[i].set(h)
        fd = (float(obj.loss_jit(theta + e, w)[0]) - float(obj.loss_jit(theta - e, w)[0])) / (2 * h)
        assert abs(float(grad[i])) > 1e-4, entry  # a parameter that matters
        assert abs(float(grad[i]) - fd) <= GRAD_RTOL * abs(fd), (entry, float(grad[i]), fd)
        checked += 1
    assert checked >= 3
    assert np.isfinite(float(value))


@pytest.mark.xdist_group("full_60s")
def test_remat_does_not_change_the_gradient(full_60s):
    # The same 60 s objective without the per-step checkpoint: the gradient must not move.
    p, plants, cfg, _, value, grad = full_60s
    (value2, _), grad2 = make_objective(p, plants, cfg, aggregation=Aggregation("mean"), remat=False).value_and_grad(
        p.init(), LossWeights())
    assert float(value2) == pytest.approx(float(value), rel=1e-12)
    np.testing.assert_allclose(grad2, grad, rtol=1e-9, atol=1e-12)


@pytest.mark.xdist_group("quick_tuning")  # shares its programs with fjsac-compare --quick (test_compare.py)
def test_quick_cli_run_lowers_loss_writes_files_and_resumes(tmp_path):
    from fjsac_jax.compilation import count_compilations

    out = tmp_path / "tune"
    with count_compilations() as counts:
        assert tune.main(["--quick", "--pareto", "2", "--out", str(out)]) == 0
    # The first step's update, compiled in a thread while the start ran, is the program every step took.
    assert counts["population_update"] == 1, dict(counts)
    pareto = json.loads((out / "pareto.json").read_text())
    assert [p["torque_weight"] for p in pareto["points"]] == [1.0, 500.0]
    names = ("gains.json", "history.json", "evaluation.json", "tuning.png", "run.json", "checkpoint.npz", "pareto.png")
    for name in names:
        assert (out / name).exists(), name
    hist = json.loads((out / "history.json").read_text())["history"]
    assert len(hist) == 4
    assert hist[-1]["loss"] < hist[0]["loss"]
    ev = json.loads((out / "evaluation.json").read_text())
    assert len(ev["tuned"]["metrics"]["torque_peak"]) == 3
    gains, controller = fj.load_gains(out / "gains.json")
    assert controller == "DSAC"
    # Resume for two more iterations: the first four are kept, two are appended.
    assert tune.main(["--resume", "--iterations", "6", "--out", str(out)]) == 0
    hist2 = json.loads((out / "history.json").read_text())["history"]
    assert len(hist2) == 6
    assert [h["loss"] for h in hist2[:4]] == [h["loss"] for h in hist]
    assert hist2[4]["iteration"] == 4


def test_a_start_that_diverges_ends_the_command_with_one_line_while_the_update_was_compiling(tmp_path, capsys):
    # The first step's update compiles in a thread from the start, and the error comes while it does: the
    # command still ends with the error's one line and exit code, nothing written.
    out = tmp_path / "tune"
    assert tune.main(["--k-range", "2.7:3.7", "--train-points", "2", "--guard-k", "none", "--random-paths", "0",
                      "--eval-path", "none", "--chains", "2", "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "fjsac-tune: error: the starting gains diverge on a train or guard member; start from stable gains")
    assert not out.exists()


@pytest.fixture(scope="module")
def wide_bounds_objective():
    """One member, bounds wide enough (span 1e4) for large steps to diverge; shared by both methods."""
    p = make_parametrization(fj.paper_gains(), "DSAC", span=1e4, bounds={"k_v": (1.0, 180.0)})
    cfg = fj.SimConfig(duration=16.0, save_every=10)
    return p, cfg, make_objective(p, fj.plant_batch(stiffness=[200.0]), cfg)


@pytest.mark.xdist_group("wide_bounds")  # both methods on one worker: the fixture is built once
@pytest.mark.parametrize("method, update", [("population", "population_update"), ("adam", "adam_update")])
def test_diverging_iterates_are_rejected_never_saved_and_the_update_compiles_once(method, update,
                                                                                  wide_bounds_objective):
    from fjsac_jax.compilation import count_compilations

    p, cfg, obj = wide_bounds_objective
    with count_compilations() as counts:
        res = run_tuning(obj, OptimiserSpec.of(method, iterations=6, lr=3.0, chains=2), io=QUIET)
    # One compiled update serves every step, rejected or not (not one program per outcome).
    assert counts[update] == 1, dict(counts)
    if method == "adam":
        rejected = [h for h in res.history if h["rejected"]]
        assert rejected, "lr = 3 in log space should step into divergence"
        assert res.best_loss <= min(h["loss"] for h in res.history if not h["rejected"])
    else:
        bad = [b for h in res.history for b in h["chain_rejected"]]
        assert any(bad), "lr = 3 in log space should take some chain into divergence"
        valid = [loss for h in res.history for loss, b in zip(h["chain_loss"], h["chain_rejected"], strict=True)
                 if not b]
        assert res.best_loss <= min(valid)
    best = p.to_gains(jnp.asarray(res.best_theta))
    r = fj.simulate(fj.default_plant(200.0), best, cfg)
    assert not bool(r.diverged)


def test_cli_bad_input(tmp_path):
    assert tune.main(["--train-k", "200,-5", "--out", str(tmp_path / "x")]) == 2
    assert tune.main(["--loss", "speed=3", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()
    with pytest.raises(ValueError, match="A:B:N"):
        parse_k_list("1:2")


@pytest.fixture(scope="module")
def short_objective():
    """A 16 s objective over one plant, tuning Γ_Pe and K_v (shared by the resume tests)."""
    p = make_parametrization(fj.paper_gains(), "DSAC", tune=["gamma_pe", "k_v"])
    return make_objective(p, fj.plant_batch(stiffness=[300.0]), fj.SimConfig(duration=16.0, save_every=10))


@pytest.mark.xdist_group("short_objective")
def test_ctrl_c_saves_state_and_resume_continues(tmp_path, short_objective):
    obj = short_objective
    saved = []

    def interrupt(row):
        if row["iteration"] == 2:
            raise KeyboardInterrupt

    from fjsac_jax.compilation import count_compilations

    with count_compilations() as counts:
        res = run_tuning(obj, OptimiserSpec(iterations=5), io=RunIO(tmp_path, on_iteration=interrupt, progress=False,
                                                                on_checkpoint=saved.append))
    # The callback sees a finished step: iterations 0–2 are kept, nothing after them.
    assert res.interrupted and [h["iteration"] for h in res.history] == [0, 1, 2]
    assert saved and saved[-1].interrupted
    assert (tmp_path / "checkpoint.npz").exists()
    with count_compilations() as again:
        resumed = run_tuning(obj, OptimiserSpec(iterations=5), io=RunIO(tmp_path, resume=True, progress=False))
    assert counts["population_update"] == 1 and again["population_update"] == 0  # the resume reuses it
    assert [h["iteration"] for h in resumed.history] == [0, 1, 2, 3, 4]
    assert [h["loss"] for h in resumed.history[:3]] == [h["loss"] for h in res.history]


@pytest.mark.xdist_group("short_objective")
def test_validation_returns_its_best_checked_point_stops_without_improvement_and_resumes(tmp_path, short_objective):
    from tuning.optimizer import Validation

    obj = short_objective
    theta0 = np.asarray(obj.parametrization.init())
    # A validation loss that no step can improve on (the distance from the start): the start is returned,
    # and two checks without improvement stop the run.
    away = Validation(lambda theta: float(np.sum((np.asarray(theta) - theta0) ** 2)), patience=2)
    res = run_tuning(obj, OptimiserSpec(iterations=6, validate_every=1), validation=away, io=QUIET)
    assert res.stopped_early and len(res.history) == 2
    np.testing.assert_array_equal(res.best_theta, theta0)
    assert [c["iteration"] for c in res.validation] == [0, 1, 2]
    assert res.validation[0]["train_loss"] is None and res.validation[0]["validation_loss"] == 0.0

    # A validation loss equal to the train loss selects what the train loss selects.
    weights = LossWeights(*(np.asarray(w, theta0.dtype) for w in LossWeights()))

    def same(theta):
        return float(obj.loss_jit(np.asarray(theta, theta0.dtype), weights)[0])

    plain = run_tuning(obj, OptimiserSpec(iterations=4), io=QUIET)
    every_step = OptimiserSpec(iterations=4, validate_every=1)
    checked = run_tuning(obj, every_step, validation=Validation(same), io=QUIET)
    np.testing.assert_array_equal(checked.best_theta, plain.best_theta)
    assert not checked.stopped_early and checked.best_loss == plain.best_loss

    def interrupt(row):
        if row["iteration"] == 1:
            raise KeyboardInterrupt

    part = run_tuning(obj, every_step, validation=Validation(same),
                      io=RunIO(tmp_path, on_iteration=interrupt, progress=False))
    assert part.interrupted
    resumed = run_tuning(obj, every_step, validation=Validation(same),
                         io=RunIO(tmp_path, resume=True, progress=False))
    assert resumed.validation == checked.validation
    np.testing.assert_array_equal(resumed.best_theta, checked.best_theta)
    (tmp_path / "plain").mkdir()
    run_tuning(obj, OptimiserSpec(iterations=2), io=RunIO(tmp_path / "plain", progress=False))
    with pytest.raises(ValueError, match="without validation"):
        run_tuning(obj, OptimiserSpec(iterations=4), validation=Validation(same),
                   io=RunIO(tmp_path / "plain", resume=True, progress=False))


_SHARDED_OBJECTIVE = """
import json, jax
jax.config.update("jax_enable_x64", True)
import numpy as np, fjsac_jax as fj
from tuning.losses import LossWeights
from tuning.objective import make_objective
from tuning.parametrization import make_parametrization
fj.use_cpu_cores(2)
param = make_parametrization(fj.paper_gains(), "DSAC")
plants = fj.plant_batch(stiffness=[200.0, 450.0, 800.0])  # 3 members: padded to 4 on 2 devices
cfg = fj.SimConfig(duration=8.0, save_every=10)
leaves, tree = jax.tree_util.tree_flatten(param.init())
# Away from the start, and at the start, where every member's normalised loss ties (the
# CVaR's kink: its tie-aware weights must not depend on the round-off of either layout).
rng = np.random.default_rng(3)
away = jax.tree_util.tree_unflatten(tree, [np.asarray(x) + 0.05 * rng.normal(size=np.shape(x)) for x in leaves])
out = {}
for name, devices in (("one", jax.devices()[:1]), ("two", None)):
    obj = make_objective(param, plants, cfg, devices=devices)
    for where, theta in (("away", away), ("start", param.init())):
        (loss, (terms, member)), grad = obj.value_and_grad(theta, LossWeights())
        out[name, where] = (float(loss), np.concatenate([np.ravel(g) for g in jax.tree_util.tree_leaves(grad)]),
                            np.asarray(member))
result = {"devices": len(jax.devices())}
for where in ("away", "start"):
    (l1, g1, m1), (l2, g2, m2) = out["one", where], out["two", where]
    result[where] = {"loss_diff": abs(l1 - l2), "members": m2.size,
                     "grad_rel": float(np.linalg.norm(g1 - g2) / np.linalg.norm(g1)),
                     "member_diff": float(np.max(np.abs(m1 - m2)))}
print(json.dumps(result))
"""


def test_objective_split_over_two_devices_equals_one_device():
    import os
    import subprocess
    import sys

    env = dict(os.environ, JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", _SHARDED_OBJECTIVE], env=env, capture_output=True, text=True,
                          timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["devices"] == 2
    for where in ("away", "start"):
        r = result[where]
        assert r["members"] == 3  # the padding member is dropped
        assert r["loss_diff"] < 1e-12, where
        assert r["member_diff"] < 1e-12, where
        assert r["grad_rel"] < 1e-9, where



@pytest.mark.xdist_group("short_objective")
def test_cmaes_lowers_the_loss_checkpoints_and_resumes_to_the_uninterrupted_run(tmp_path, short_objective):
    pytest.importorskip("cma")
    obj = short_objective
    cmaes = OptimiserSpec.of("cmaes", iterations=5)
    whole = run_tuning(obj, cmaes, seed=4, io=QUIET)
    assert whole.best_loss < min(whole.history[0]["chain_loss"])  # later generations improve on the first
    assert len(whole.history[0]["chain_loss"]) == 4 + int(3 * np.log(6))  # pycma's default population

    def interrupt(row):
        if row["iteration"] == 2:
            raise KeyboardInterrupt

    part = run_tuning(obj, cmaes, seed=4, io=RunIO(tmp_path, on_iteration=interrupt, progress=False))
    assert part.interrupted and len(part.history) == 3
    resumed = run_tuning(obj, cmaes, seed=4, io=RunIO(tmp_path, resume=True, progress=False))
    # The replayed strategy asks the same candidates as the uninterrupted run: same losses, same best.
    assert [h["chain_loss"] for h in resumed.history] == [h["chain_loss"] for h in whole.history]
    np.testing.assert_array_equal(resumed.best_theta, whole.best_theta)
    with pytest.raises(ValueError, match="seed"):
        run_tuning(obj, OptimiserSpec.of("cmaes", iterations=6), seed=5, io=RunIO(tmp_path, resume=True,
                                                                                 progress=False))


@pytest.mark.xdist_group("short_objective")
def test_cmaes_without_pycma_names_the_extra(monkeypatch, short_objective):
    import builtins

    real_import = builtins.__import__

    def no_cma(name, *args, **kwargs):
        if name == "cma":
            raise ImportError("no cma here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_cma)
    with pytest.raises(ValueError, match=r"fjsac-jax\[compare\]"):
        run_tuning(short_objective, OptimiserSpec.of("cmaes", iterations=1), io=QUIET)


def test_a_task_pool_draws_fresh_tasks_each_step_and_scores_a_draw_as_those_tasks_fixed():
    from fjsac_jax.scenario import as_scenario, concat_scenarios, take_members
    from tuning.members import task_scenario
    from tuning.objective import TaskPool

    base, cfg = fj.default_plant(), fj.SimConfig(duration=2.0, save_every=10)
    tasks = task_scenario(["random:11", "random:12", "random:13"], fj.plant_batch(stiffness=[300.0, 500.0, 700.0]),
                          15.0, base)  # the shortest random path; the loss runs its first 2 s
    task_guards = tasks._replace(plant=fj.plant_batch(stiffness=[150.0] * 3))
    param = make_parametrization(fj.paper_gains(), "DSAC", tune=["gamma_pe", "k_v"])
    train, guard = fj.plant_batch(stiffness=[400.0]), fj.plant_batch(stiffness=[250.0])
    pool = TaskPool(tasks, task_guards, per_step=2, seed=5)
    draws = [pool.draw(step) for step in range(8)]
    assert all(len(set(d.tolist())) == 2 and d.max() < 3 for d in draws)
    assert len({tuple(d.tolist()) for d in draws}) > 1  # the draw changes between steps
    np.testing.assert_array_equal(pool.draw(3), draws[3])  # and is a function of the seed and the step
    obj = make_objective(param, train, cfg, guards=guard, pool=pool, remat=False)  # 2 s: no checkpoints needed
    assert obj.num_train == 3 and np.array_equal(obj.draw(4), draws[4])

    # Draw [0, 2] scores what an objective with those two tasks (and their guards) fixed scores, to the
    # round-off of two separately compiled programs: every member keeps its own normaliser whichever draw
    # it is in.
    fixed = make_objective(param, concat_scenarios([as_scenario(train), take_members(tasks, [0, 2])]), cfg,
                           guards=concat_scenarios([as_scenario(guard), take_members(task_guards, [0, 2])]),
                           remat=False)
    leaves, tree = jax.tree_util.tree_flatten(param.init())
    theta = jax.tree_util.tree_unflatten(tree, [np.asarray(x) * 1.1 for x in leaves])
    got, (_, member) = jax.jit(obj.loss)(theta, LossWeights(), np.array([0, 2]))
    want, (_, want_member) = fixed.loss_jit(theta, LossWeights())
    np.testing.assert_allclose(float(got), float(want), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(member), np.asarray(want_member), rtol=1e-10, atol=1e-14)
    with pytest.raises(ValueError, match="needs the population or CMA-ES"):
        run_tuning(obj, OptimiserSpec.of("adam", iterations=1), io=QUIET)
    with pytest.raises(ValueError, match="draws 1 to 3"):
        TaskPool(tasks, task_guards, per_step=4)
