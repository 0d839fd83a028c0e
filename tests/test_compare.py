import importlib.util
import json
import math

import numpy as np
import pytest

from experiments import compare_tuners


# Same objective as fjsac-tune --quick (20 s, k = 200 and 500): on one worker, the second of the
# two loads the compiled gradient, population update and held-out sweep from the cache.
@pytest.mark.xdist_group("quick_tuning")
def test_quick_comparison_writes_valid_output_for_installed_methods(tmp_path):
    # The tuner's own methods on the simulator (the baselines' search logic is checked below on a cheap
    # function: on the simulator they differ only in the batch size of the same loss program).
    methods = ["gradient", "adam"] + (["cmaes"] if importlib.util.find_spec("cma") else [])
    assert compare_tuners.main(["--quick", "--methods", *methods, "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "compare.json").read_text())
    assert set(data["methods"]) == set(methods)
    assert data["budget_seconds"] == 1.5  # --quick's budget
    for method, entry in data["methods"].items():
        assert len(entry["curves"]) == 1 and entry["curves"][0], method  # one seed, non-empty curve
        for seconds, best, rollouts in entry["curves"][0]:
            assert seconds >= 0 and rollouts > 0 and (math.isfinite(best) or best == math.inf)
        bests = [point[1] for point in entry["curves"][0]]
        assert bests == sorted(bests, reverse=True), method  # best-so-far never increases
        assert entry["final_gains"][0]["controller"] == "DSAC"
        assert set(entry["heldout"]["median"]) == set(data["eval_paths"]) == {"square", "square:reversed"}
        assert "worst_overshoot" in entry["heldout"]["median"]["square:reversed"]["ratios"]
    assert (tmp_path / "compare.png").exists()
    report = (tmp_path / "report.md").read_text()
    assert "Verdict" in report and "gradient" in report


def _bowl(optimum):
    """A cheap stand-in for the batched loss: a quadratic bowl, one point (row) diverging."""
    def evaluate(thetas):
        thetas = np.atleast_2d(thetas)
        losses = np.sum((thetas - optimum) ** 2, axis=1) + 1.0
        valid = np.all(np.abs(thetas) < 5.0, axis=1)  # far out "diverges"
        return losses, valid
    return evaluate


@pytest.mark.parametrize("runner", ["random", "finite_difference", "optuna"])
def test_each_baseline_improves_on_the_start_and_accounts_its_rollouts(runner):
    if runner == "optuna":
        pytest.importorskip("optuna")
    n = 4
    theta0, optimum = np.zeros(n), np.full(n, 0.3)
    lower, upper = np.full(n, -6.0), np.full(n, 6.0)
    run = getattr(compare_tuners, f"run_{runner}")
    warm = compare_tuners.Budget(math.inf)
    warm.done = lambda: len(warm.curve) >= 2  # two iterations: the imports and first-use compilations
    run(_bowl(optimum), theta0, lower, upper, warm, 0, 3)
    budget = compare_tuners.Budget(1.0)
    run(_bowl(optimum), theta0, lower, upper, budget, 0, 3)
    start = 1.0 + float(np.sum(optimum ** 2))
    assert budget.best < start and budget.best >= 1.0
    assert np.all(budget.best_theta >= lower) and np.all(budget.best_theta <= upper)
    per_point = {"random": 3, "finite_difference": 3 * (n + 1), "optuna": 3}[runner]
    assert budget.rollouts > 0 and budget.rollouts % per_point == 0  # members x points evaluated
    bests = [point[1] for point in budget.curve]
    assert bests == sorted(bests, reverse=True)
