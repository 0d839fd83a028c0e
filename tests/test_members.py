"""What a tuning run trains on, guards and checks: stiffness ranges, faces of boxes, tied gains,
held-out paths, stable edges and the user's requirements (pure functions, no simulation)."""

import numpy as np
import pytest

import fjsac_jax as fj
from fjsac_jax.commands import tune
from tuning.evaluate import check_requirements, parse_requirements, stable_edge
from tuning.members import default_held_out_paths, held_out_stiffness, train_stiffness
from tuning.parametrization import make_parametrization
from tuning.run import build_parametrization
from tuning.spec import SECTION_OF
from tuning.uncertainty import latin_hypercube


def pick(spec, *names):
    """The named fields of a tuning spec, wherever its sections keep them."""
    return tuple(getattr(getattr(spec, SECTION_OF[n]) if n in SECTION_OF else spec, n) for n in names)


def test_train_values_span_the_range_and_held_out_values_lie_between_them():
    train = train_stiffness((150.0, 900.0), 4)
    assert train[0] == 150.0 and train[-1] == pytest.approx(900.0)
    np.testing.assert_allclose(np.diff(np.log(train)), np.log(6.0) / 3)  # log-spaced
    held = held_out_stiffness((150.0, 900.0), 25)
    assert len(held) == 25 and 150.0 < min(held) < 160.0 and 850.0 < max(held) < 900.0
    assert not set(np.round(held, 9)) & set(np.round(train, 9))


def test_default_run_trains_on_the_ends_of_the_stated_range():
    settings = tune.spec_from_args(tune.build_parser().parse_args(["--k-range", "100:400"]))
    assert settings.members.train_k[0] == 100.0 and settings.members.train_k[-1] == pytest.approx(400.0)
    assert min(settings.members.eval_k) > 100.0 and max(settings.members.eval_k) < 400.0
    assert settings.members.guard_k == pytest.approx([80.0, 560.0])  # with the random tasks: 0.8x and 1.4x the ends
    alone = tune.spec_from_args(tune.build_parser().parse_args(["--k-range", "100:400", "--random-paths", "0"]))
    assert alone.members.guard_k == pytest.approx([60.0, 560.0])  # without them: 0.6x (the K_v floor guards)
    dmsac = tune.spec_from_args(tune.build_parser().parse_args(["--k-range", "100:400", "--controller", "DMSAC"]))
    assert dmsac.members.guard_k == pytest.approx([60.0, 560.0])
    for bad in ("400:100", "x:3", "100", "0:5"):
        with pytest.raises(ValueError, match="--k-range"):
            tune.spec_from_args(tune.build_parser().parse_args(["--k-range", bad]))


def test_held_out_paths_are_the_tuned_ones_reversed_then_the_square_the_circle_and_two_random_paths():
    rand = ["random:900001", "random:900002"]
    assert default_held_out_paths(["square"]) == ["square:reversed", "circle", "circle:reversed", *rand]
    assert default_held_out_paths(["square", "square:reversed"]) == ["circle", "circle:reversed", *rand]
    assert default_held_out_paths(["circle"]) == ["circle:reversed", "square", "square:reversed", *rand]
    assert default_held_out_paths(["my.csv"]) == ["my.csv:reversed", "square", "square:reversed", "circle",
                                                  "circle:reversed", *rand]
    assert default_held_out_paths(["random:900001"]) == ["random:900001:reversed", "square", "square:reversed",
                                                         "circle", "circle:reversed", "random:900002"]


def test_latin_hypercube_on_the_faces_keeps_one_point_per_stratum_and_touches_every_face():
    pts = latin_hypercube(8, 3, seed=2, faces=True)
    for axis in range(3):
        assert pts[:, axis].min() == 0.0 and pts[:, axis].max() == 1.0
        np.testing.assert_array_equal(np.sort(np.minimum((pts[:, axis] * 8).astype(int), 7)), np.arange(8))


def test_tied_axes_share_one_log_gain_and_keep_the_start_ratio():
    g = fj.paper_gains()
    p = make_parametrization(g, "DSAC", tie=("axes", "joints"))
    assert p.size == 19 and "gamma_pe[0,1]" in p.names and "k_v[0,1]" in p.names
    np.testing.assert_allclose(np.concatenate(p.to_gains(p.init())), np.concatenate(g), rtol=1e-14)
    moved = p.to_gains(p.init() + np.linspace(-1, 1, 19))
    for field in moved:
        np.testing.assert_allclose(field[0], field[1], rtol=1e-14)
    # An asymmetric start keeps its ratio inside the pair.
    skew = g._replace(gamma_pe=np.array([40.0, 160.0, 50.0, 50.0]))
    q = make_parametrization(skew, "DSAC", tie=("axes",))
    out = q.to_gains(q.init() + 0.3)
    assert out.gamma_pe[1] / out.gamma_pe[0] == pytest.approx(4.0)
    lo, hi = q.theta_bounds()
    assert np.all(lo < np.asarray(q.init())) and np.all(np.asarray(q.init()) < hi)
    with pytest.raises(ValueError, match="unknown tie"):
        make_parametrization(g, "DSAC", tie=("diagonal",))


def test_stable_edge_reads_a_log_sweep():
    k = np.geomspace(10, 10000, 7)
    edge = stable_edge(k, [True, True, False, False, False, False, False])
    assert edge["stable_from"] == pytest.approx(k[2]) and edge["diverged_below"] == pytest.approx(k[1])
    assert stable_edge(k, [False] * 7)["diverged_below"] is None
    assert stable_edge(k, [False] * 6 + [True])["stable_from"] is None
    island = stable_edge(k, [True, False, True, False, False, False, False])
    assert island["stable_from"] == pytest.approx(k[3]) and island["unstable_within"] == [pytest.approx(k[2])]


def test_requirements_are_ratios_or_values_in_display_units():
    req = parse_requirements(["overshoot=0.1x", "torque=30,model_error=5mm"])
    assert req == {"overshoot": {"ratio": 0.1}, "torque": {"limit": 30.0}, "model_error": {"limit": 5.0}}
    paper = {"worst_overshoot": 0.09, "torque_peak": 33.0, "model_error_rms": 0.04, "diverged_count": 0}
    tuned = {"worst_overshoot": 0.008, "torque_peak": 31.0, "model_error_rms": 0.006, "diverged_count": 0}
    assert check_requirements(paper, tuned, req) == {"overshoot": True, "torque": False, "model_error": False,
                                                     "no_divergence": True}
    for bad in ("speed=3", "overshoot=-1", "overshoot", "torque=abc"):
        with pytest.raises(ValueError, match="--require"):
            parse_requirements([bad])


def test_compilation_cache_folder_is_created_moved_or_turned_off(tmp_path, monkeypatch):
    from fjsac_jax.compilation import use_compilation_cache

    monkeypatch.setenv("FJSAC_CACHE_DIR", "off")
    assert use_compilation_cache() is None
    import jax

    before = jax.config.jax_compilation_cache_dir
    try:
        folder = use_compilation_cache(tmp_path / "xla")
        assert folder == tmp_path / "xla" and folder.is_dir()
        assert jax.config.jax_compilation_cache_dir == str(folder)
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_the_k_v_floor_is_off_where_random_tasks_guard_and_on_without_them():
    from tuning.members import build_members

    parse = tune.build_parser().parse_args
    base = fj.default_plant()

    def kv_lower(args, controller="DSAC"):
        settings = tune.spec_from_args(parse(["--controller", controller, *args]))
        param = build_parametrization(settings, fj.paper_gains(controller), base, 1e-3)
        lo, _ = param.theta_bounds()
        return float(np.exp(lo[param.names.index("k_v[0,1]")]))

    assert kv_lower([]) == pytest.approx(120.0 / 20)  # only the span: the random tasks guard other paths
    assert kv_lower(["--kv-floor", "auto"]) == pytest.approx(15.0)  # K_v / J_m >= 150 1/s on 0.1 kg·m² motors
    assert kv_lower([], "DMSAC") == pytest.approx(8.0)
    assert kv_lower(["--uncertain", "k1=200:500"]) == pytest.approx(120.0 / 20)  # tasks guard a box too
    assert kv_lower(["--uncertain", "k1=200:500", "--random-paths", "0"]) == pytest.approx(15.0)
    assert kv_lower(["--kv-floor", "40"]) == pytest.approx(40.0)
    with pytest.raises(ValueError, match="--kv-floor"):
        tune.spec_from_args(parse(["--kv-floor", "-3"]))
    default = tune.spec_from_args(parse([]))
    assert pick(default, "random_paths", "validation_tasks", "guard_k") == (4, 0, [120.0, 1260.0])
    box = tune.spec_from_args(parse(["--uncertain", "k1=200:500"]))
    assert pick(box, "random_paths", "kv_floor", "ideal_first") == (4, None, 0)
    # On a sampled loop a box stays one stage, without tasks and with the floor.
    box_loop = tune.spec_from_args(parse(["--uncertain", "k1=200:500", "--control-rate", "500"]))
    assert pick(box_loop, "random_paths", "ideal_first", "kv_floor") == (0, 0, "auto")
    short = tune.spec_from_args(parse(["--duration", "10"]))  # no random path fits in 10 s: none trained or checked on
    assert short.tasks.random_paths == 0 and not [p for p in short.members.eval_paths if p.startswith("random:")]
    with pytest.raises(ValueError, match="at least 15 s"):
        build_members(tune.spec_from_args(parse(["--duration", "10", "--random-paths", "1"])))
    realistic = tune.spec_from_args(parse(["--control-rate", "500"]))
    # A sampled loop keeps the floor, with the curriculum's tasks on it as without them.
    assert realistic.tasks.random_paths == 4 and realistic.parametrisation.kv_floor == "auto"
    assert tune.spec_from_args(parse(["--control-rate", "500", "--ideal-first", "0"])).tasks.random_paths == 0
    assert tune.spec_from_args(parse(["--random-paths", "0"])).parametrisation.kv_floor == "auto"
    dmsac = tune.spec_from_args(parse(["--controller", "DMSAC"]))
    assert dmsac.tasks.random_paths == 0 and dmsac.parametrisation.kv_floor == "auto"  # DMSAC keeps its floor
    assert pick(tune.spec_from_args(parse(["--control-rate", "500", "--random-paths", "2"])), "kv_floor") == ("auto",)


def test_a_tune_spec_survives_its_json_round_trip_and_matches_the_flags():
    import json

    from tuning import TuneSpec, tune_spec

    cases = [{}, {"controller": "DMSAC", "require": ["overshoot=0.1x,torque=30"]},
             {"uncertain": ["k1=150:900", "payload=0:2"]},
             {"control_rate": 500.0, "delay": 1, "noise": "pos=1e-3", "torque_limit": "30", "quick": True}]
    for options in cases:
        spec = tune_spec(**options)
        assert TuneSpec.from_json(json.loads(json.dumps(spec.to_json()))) == spec
    flags = ["--controller", "DMSAC", "--path", "square", "--path", "circle", "--k-range", "200:800"]
    assert tune.spec_from_args(tune.build_parser().parse_args(flags)) == tune_spec(
        controller="DMSAC", path=["square", "circle"], k_range="200:800")
    assert tune_spec(controller="DMSAC").optimiser.method == "population"  # the default runs on the core dependencies
    with pytest.raises(ValueError, match="unknown tuning options"):
        tune_spec(stifness="1:2")
    with pytest.raises(ValueError, match="unknown settings"):
        TuneSpec.from_json({**tune_spec().to_json(), "colour": "red"})
    with pytest.raises(ValueError, match="settings lack loss"):  # a cut-off run.json is refused, not defaulted
        TuneSpec.from_json({k: v for k, v in tune_spec().to_json().items() if k != "loss"})


def test_an_ideal_loop_stage_goes_only_before_a_realistic_loop_and_auto_halves_the_steps(tmp_path):
    from tuning import TuneSpec, tune_spec

    loop = {"control_rate": 500.0, "delay": 1, "noise": "pos=1e-3", "torque_limit": "30"}
    # DSAC over a stiffness range: by default a curriculum, half the population's 60 steps on each loop;
    # the random tasks, their closer guards and the K_v floor on the stated loop, the ideal stage without
    # tasks and with the plain guards.
    spec = tune_spec(**loop)
    assert pick(spec, "ideal_first", "iterations", "random_paths", "kv_floor") == (30, 30, 4, "auto")
    assert pick(spec, "guard_k", "ideal_stage") == ([120.0, 1260.0], {"random_paths": 0, "guard_k": [90.0, 1260.0]})
    assert TuneSpec.from_json(spec.to_json()) == spec
    assert tune_spec(**loop, ideal_first="auto") == spec
    from tuning.run import ideal_stage_spec

    stage = ideal_stage_spec(spec)
    assert not stage.sampled and stage.loop.to_json() is None  # the ideal loop
    assert pick(stage, "iterations", "ideal_first", "random_paths", "kv_floor", "guard_k") == (
        30, 0, 0, "auto", [90.0, 1260.0])
    one = tune_spec(**loop, ideal_first="0")  # one stage: no tasks (as before the curriculum was the default)
    assert pick(one, "ideal_first", "iterations", "random_paths", "guard_k", "ideal_stage") == (
        0, 60, 0, [90.0, 1260.0], None)
    dmsac = tune_spec(**loop, controller="DMSAC")  # the curriculum did not help DMSAC: one stage
    assert (dmsac.curriculum.ideal_first, dmsac.tasks.random_paths) == (0, 0)
    assert tune_spec(**loop, uncertain=["k1=150:900"]).curriculum.ideal_first == 0
    dmsac_auto = tune_spec(**loop, ideal_first="auto", controller="DMSAC")
    assert pick(dmsac_auto, "ideal_stage") == (None,)  # nothing to take off
    assert tune_spec(**loop, ideal_first="auto", quick=True).curriculum.ideal_first == 2
    assert tune_spec(**loop, ideal_first="auto", iterations=50).optimiser.iterations == 50
    assert pick(tune_spec(**loop, ideal_first="12"), "ideal_first", "iterations") == (12, 60)
    assert tune_spec(ideal_first="auto").curriculum.ideal_first == 0  # the ideal loop needs no first stage
    gains = tmp_path / "g.json"
    fj.save_gains(gains, fj.paper_gains(), "DSAC")
    assert pick(tune_spec(**loop, ideal_first="auto", init_gains=str(gains)), "ideal_first") == (0,)  # the user's start
    with pytest.raises(ValueError, match="--ideal-first is a stage before a realistic loop"):
        tune_spec(ideal_first="5")
    with pytest.raises(ValueError, match="--ideal-first takes auto or a number"):
        tune_spec(**loop, ideal_first="-1")


def test_random_tasks_and_validation_tasks_are_drawn_apart_from_the_range_and_listed():
    from tuning import tune_spec
    from tuning.members import build_members

    spec = tune_spec(k_range="200:600", random_paths=3, validation=2, quick=True)
    assert (spec.tasks.random_paths, spec.tasks.validation_tasks) == (3, 2)
    members = build_members(spec)
    table = members.table
    train = [r for r in table if r["role"] == "train"]
    validation = [r for r in table if r["role"] == "validation"]
    assert len(validation) == 2 and fj.scenario_size(members.validation) == 2
    random_train = [r for r in train if r["path"].startswith("random:")]
    assert len(random_train) == 3 and fj.scenario_size(members.train) == len(train)
    labels = {r["path"] for r in random_train} | {r["path"] for r in validation}
    assert len(labels) == 5  # no task shared between train and validation
    for r in random_train + validation:
        assert 200.0 <= r["stiffness"][0] <= 600.0 and r["stiffness"][0] == r["stiffness"][1]
    # The same spec draws the same tasks; another seed other ones.
    assert build_members(spec).table == table
    other = build_members(tune_spec(k_range="200:600", random_paths=3, validation=2, quick=True, seed=1)).table
    assert {r["path"] for r in other if r["role"] != "train" or r["path"].startswith("random:")}.isdisjoint(labels)
    # Quick runs have no guards; a full run guards every random task's path at the softest guard stiffness.
    assert not [r for r in table if r["role"] == "guard"]
    full = build_members(tune_spec(k_range="200:600", random_paths=2, eval_path=["none"]))
    task_paths = [r["path"] for r in full.table if r["role"] == "train" and r["path"].startswith("random:")]
    guards = [(r["path"], r["stiffness"]) for r in full.table if r["role"] == "guard"]
    assert guards == [("square", [160.0, 160.0]), ("square", [840.0, 840.0])] + [(p, [160.0, 160.0])
                                                                                  for p in task_paths]
    assert fj.scenario_size(full.guards) == 4 and full.validation is None


def test_random_tasks_over_a_box_sit_inside_it_and_its_corners_alone_guard():
    from tuning import tune_spec
    from tuning.members import build_members

    spec = tune_spec(uncertain=["k1=200:500", "payload=0:2"], random_paths=3, eval_path=["none"])
    table = build_members(spec).table
    tasks = [r for r in table if r["role"] == "train" and r["path"].startswith("random:")]
    assert len(tasks) == 3 and len({r["path"] for r in tasks}) == 3
    for r in tasks:
        assert 200.0 <= r["stiffness"][0] <= 500.0 and 0.0 <= r["payload_mass"] <= 2.0
    guards = [r for r in table if r["role"] == "guard"]
    assert len(guards) == 4 and {r["path"] for r in guards} == {"square"}  # the 2^2 corners, no task guards
    assert {(r["stiffness"][0], r["payload_mass"]) for r in guards} == {(200.0, 0.0), (200.0, 2.0), (500.0, 0.0),
                                                                   (500.0, 2.0)}


def test_random_guards_are_constraint_members_on_paths_no_train_task_takes():
    from tuning import tune_spec
    from tuning.members import build_members

    spec = tune_spec(k_range="200:600", random_paths=2, random_guards=3, eval_path=["none"])
    members = build_members(spec)
    train = {r["path"] for r in members.table if r["role"] == "train"}
    guards = [r for r in members.table if r["role"] == "guard"]
    extra = [r for r in guards if r["path"].startswith("random:") and r["path"] not in train]
    assert len(extra) == 3 and {r["path"] for r in extra}.isdisjoint(train)
    assert all(r["stiffness"] == [160.0, 160.0] for r in extra)  # the softest guard stiffness
    assert fj.scenario_size(members.guards) == len(guards) == 2 + 2 + 3  # square ends, task guards, random guards
    assert fj.scenario_size(members.train) == 4 + 2  # none of them trains
    assert build_members(spec).table == members.table  # drawn from the seed
    with pytest.raises(ValueError, match="guard"):
        build_members(tune_spec(k_range="200:600", random_guards=1, guard_k="none", eval_path=["none"]))


def test_a_task_pool_keeps_its_tasks_and_their_guards_out_of_the_fixed_members():
    from tuning import tune_spec
    from tuning.members import build_members

    spec = tune_spec(k_range="200:600", random_paths=2, task_pool=5, eval_path=["none"])
    assert (spec.tasks.random_paths, spec.tasks.task_pool) == (2, 5)
    members = build_members(spec)
    pool = [r for r in members.table if r["role"] == "task pool"]
    pool_guards = [r for r in members.table if r["role"] == "task pool guard"]
    assert len(pool) == len(pool_guards) == 5 and [r["path"] for r in pool] == [r["path"] for r in pool_guards]
    assert all(r["path"].startswith("random:") and 200.0 <= r["stiffness"][0] <= 600.0 for r in pool)
    assert all(r["stiffness"] == [160.0, 160.0] for r in pool_guards)
    tasks, guards = members.pool
    assert fj.scenario_size(tasks) == fj.scenario_size(guards) == 5
    assert fj.scenario_size(members.train) == 4 and fj.scenario_size(members.guards) == 2  # the square's alone
    assert "from a pool of 5" in members.description and "6 train and 4 guard members a step" in members.description


@pytest.mark.parametrize("options, message", [({"random_paths": -1}, "--random-paths"),
                                              ({"random_paths": 4, "task_pool": 4}, "a pool P > N"),
                                              ({"random_paths": 0, "task_pool": 8}, "--random-paths N >= 1"),
                                              ({"random_paths": 2, "task_pool": 8, "method": "adam"}, "population"),
                                              ({"validation": 1, "validate_every": 0}, "--validate-every"),
                                              ({"patience": 2}, "--validation N"),
                                              ({"random_guards": -2}, "--random-guards"),
                                              ({"random_guards": 1, "uncertain": ["k1=150:900"]}, "--uncertain")])
def test_task_options_are_checked(options, message):
    from tuning import tune_spec

    with pytest.raises(ValueError, match=message):
        tune_spec(**options)


@pytest.mark.parametrize("pool, train, returned", [
    (0, "and 4 random tasks: random polylines", "the point of the lowest train loss"),
    (32, "and 4 random tasks a step, drawn afresh from a pool of 32:", "the last step's best point")])
def test_the_report_says_whether_the_tasks_were_fixed_or_drawn_from_a_pool(pool, train, returned):
    from tuning.evaluate import _tasks_section

    evaluation = {"tasks": {"random_paths": 4, "task_pool": pool, "validation_tasks": 0}, "held_out": {"paths": []}}
    text = "\n".join(_tasks_section(evaluation))
    assert train in text and returned in text


def test_random_tasks_the_start_diverges_on_are_replaced_by_further_draws():
    from tuning import tune_spec
    from tuning.members import build_members

    # Joints this soft (10-100 N·m/rad) break the paper's gains on some random paths and not on others.
    spec = tune_spec(k_range="10:100", random_paths=4, guard_k="none", duration=20.0, eval_path=["none"])
    paper = fj.paper_gains()
    cfg = spec.sim_config()

    def tasks(table):
        return [(r["path"], r["stiffness"][0]) for r in table
                if r["role"] == "train" and r["path"].startswith("random:")]

    def holds(path, k):
        plant = fj.default_plant(k)
        return not bool(fj.simulate(plant, paper, cfg, trajectory=fj.path_from_option(path, 20.0, plant)).diverged)

    first = tasks(build_members(spec).table)
    checked = tasks(build_members(spec, start=paper).table)
    assert len(checked) == 4 and len(set(checked)) == 4
    assert all(holds(*task) for task in checked)
    broken = [task for task in first if not holds(*task)]
    assert broken  # the case is a real one: the first draw has a task the start diverges on
    assert [task for task in first if task not in broken] == checked[: 4 - len(broken)]  # the rest kept, in order
    # A tune checks them by running the start for its normalisers: it draws again there, the same tasks.
    from tuning.run import start_objective

    s, objective = start_objective(spec.replace(method="adam"))  # (no population update compiled ahead)
    assert tasks(s.members.table) == checked
    assert not np.any(objective.reference.diverged)



def test_a_start_that_holds_on_no_random_task_is_refused_by_name(monkeypatch):
    from tuning import members, tune_spec

    monkeypatch.setattr(members, "_start_holds", lambda spec, base, start, labels, *_: np.zeros(len(labels), bool))
    with pytest.raises(ValueError, match="diverge on the random tasks of all 8 draws"):
        members.build_members(tune_spec(random_paths=2, eval_path=["none"]), start=fj.paper_gains())


def test_an_older_flat_run_json_loads_as_the_nested_spec_of_the_same_flags():
    import json
    from pathlib import Path

    from tuning import TuneSpec, tune_spec

    # run.json of the realistic-loop default, written by a release whose settings were one flat object.
    saved = json.loads((Path(__file__).parent / "data" / "run_flat.json").read_text())["settings"]
    spec = tune_spec(control_rate=500.0, delay=1, torque_limit="30", noise="pos=1e-3,vel=1e-2,motor_vel=1e-2",
                     disturbance="0.5:0.05")
    assert TuneSpec.from_json(saved) == spec
    assert "iterations" not in spec.to_json() and spec.to_json()["optimiser"]["iterations"] == 30
    with pytest.raises(ValueError, match="lack controller"):
        TuneSpec.from_json({k: v for k, v in saved.items() if k != "controller"})
    with pytest.raises(ValueError, match="unknown tuning setting"):
        spec.replace(colour="red")
