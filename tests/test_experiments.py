import json

import numpy as np

import fjsac_jax as fj
from experiments import calibrate, reproduce


def test_reproduce_reduced_settings(tmp_path):
    out = tmp_path / "rep"
    assert reproduce.main(["--out", str(out), "--duration", "21", "--no-beta-one"]) == 0
    for stem in ("fig1_dsac_nominal", "fig2_dmsac_nominal", "fig3_dsac_uncertain", "fig4_dmsac_uncertain"):
        assert (out / f"{stem}.png").stat().st_size > 10_000
    assert (out / "timeseries.png").exists() and (out / "report.md").exists()
    data = json.loads((out / "overshoots.json").read_text())
    assert data["beta"] == 0.0 and data["paper"]["DSAC"]["500"] == [0.031, 0.030, 0.030]
    # The reported overshoot is exactly the SPEC §7 metric of a plain simulate run.
    r = fj.simulate(fj.default_plant(200.0), fj.paper_gains("DMSAC"), fj.SimConfig(duration=21.0, controller="DMSAC"))
    ours = np.asarray(data["DMSAC"]["200"], dtype=float)
    assert np.isfinite(ours[0]) and ours[0] > 0
    np.testing.assert_allclose(ours[0], float(fj.corner_overshoots(r)[0]), rtol=0, atol=1e-12)
    assert "does NOT hold" in (out / "report.md").read_text() or "holds" in (out / "report.md").read_text()


def test_reproduce_on_a_user_path_reports_its_corners_without_the_papers_numbers(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("t,x,y\n0,6.3,-6.3\n4,6.3,-3\n8,3,-3\n")
    out = tmp_path / "rep"
    assert reproduce.main(["--out", str(out), "--duration", "9", "--no-beta-one", "--path", str(path)]) == 0
    data = json.loads((out / "overshoots.json").read_text())
    assert data["settings"]["path"] == str(path) and len(data["DSAC"]["500"]) == 1  # one corner
    report = (out / "report.md").read_text()
    assert "the paper flew the square" in report and "0.031, 0.030, 0.030" not in report


def test_calibrate_quick(tmp_path):
    out = tmp_path / "cal"
    assert calibrate.main(["--quick", "--out", str(out)]) == 0
    data = json.loads((out / "calibration.json").read_text())
    assert len(data["history"]) == 3
    assert data["history"][-1]["loss"] < data["history"][0]["loss"]
    assert len(data["fitted"]["link_masses"]) == 2
    assert (out / "calibration.png").exists() and (out / "calibration.md").exists()


def test_benchmark_quick_writes_valid_json(tmp_path):
    from experiments import benchmark

    # One batch, one gradient size and one float type keep the compilations (most of the test's time) few.
    assert benchmark.main(["--quick", "--batches", "2", "--grad-batches", "1", "--float64-only",
                           "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "bench.json").read_text())
    assert "float32" not in data and set(data["accuracy"]["settings"]) == {"dt=0.001,float64"}
    for dtype in ("float64",):
        assert data[dtype]["single"]["seconds"] > 0
        assert set(data[dtype]["batched"]) == {"2"}
        assert data[dtype]["grad"]["1"]["ratio"] > 0
    assert data["grad_memory"]["remat_peak_rss_mb"] > 0
    assert data["numpy"]["speedup_single_float64"] > 0
    loop = data["realistic_loop"]
    assert loop["realistic_single_s"] > 0 and loop["ratio_single"] > 0 and loop["ratio_batch"] is None
    exported = data["exported_c_step"]
    assert exported["median_us"] > 0 and exported["blocks"] == 20


def test_benchmark_rejects_bad_batch_sizes(capsys):
    from experiments import benchmark

    assert benchmark.main(["--quick", "--grad-batches", "0"]) == 2
    assert "--grad-batches needs batch sizes >= 1" in capsys.readouterr().err
    assert benchmark.main(["--quick", "--batches", "4", "-1"]) == 2
