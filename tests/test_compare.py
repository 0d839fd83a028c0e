import importlib.util
import json
import math

import pytest

from experiments import compare_tuners


# Same objective as fjsac-tune --quick (20 s, k = 200 and 500): on one worker, the second of the
# two loads the compiled gradient, population update and held-out sweep from the cache.
@pytest.mark.xdist_group("quick_tuning")
def test_quick_comparison_writes_valid_output_for_installed_methods(tmp_path):
    assert compare_tuners.main(["--quick", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "compare.json").read_text())
    expected = {"gradient", "adam", "random", "finite_difference"}
    expected |= {m for m, pkg in (("cmaes", "cma"), ("optuna", "optuna")) if importlib.util.find_spec(pkg)}
    assert set(data["methods"]) == expected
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
