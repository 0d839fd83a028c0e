import json

import numpy as np

from fjsac_jax.commands import simulate as cli
from fjsac_jax.logs import load_log


def test_cli_saves_npz_and_prints_metrics(tmp_path, capsys):
    out, log = tmp_path / "run.npz", tmp_path / "run.csv"
    rc = cli.main(["--controller", "DMSAC", "--stiffness", "350", "--duration", "16", "--out", str(out), "--json",
                   "--log", str(log), "--log-noise", "pos=1e-3,angle=1e-4,torque=0.05", "--seed", "3"])
    assert rc == 0
    data = np.load(out)
    assert data["y"].shape == (16_000, 4)
    for name in ("t", "y_m", "x_rd", "tau", "q", "q_m", "diverged"):
        assert name in data
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["diverged"] is False
    assert metrics["corner_overshoots"][0] > 0
    # The log: the saved run every 10th step (100 Hz) plus white noise of the stated size.
    run = load_log(log)
    assert list(run.columns) == ["x", "y", "qm1", "qm2", "tau1", "tau2"]
    np.testing.assert_allclose(run.t, data["t"][::10], atol=1e-12)
    clean = {"x": data["y"][::10, 0], "y": data["y"][::10, 1], "qm1": data["q_m"][::10, 0],
             "qm2": data["q_m"][::10, 1], "tau1": data["tau"][::10, 0], "tau2": data["tau"][::10, 1]}
    for name, sigma in (("x", 1e-3), ("y", 1e-3), ("qm1", 1e-4), ("qm2", 1e-4), ("tau1", 0.05), ("tau2", 0.05)):
        noise = run.columns[name] - clean[name]
        assert abs(np.std(noise) / sigma - 1) < 0.1, name  # 1600 draws: the std is within a few % of sigma
        assert abs(np.mean(noise)) < 4 * sigma / np.sqrt(len(noise)), name


def test_cli_reports_bad_input(capsys):
    assert cli.main(["--dt", "0.01", "--duration", "1"]) == 2
    assert "too large" in capsys.readouterr().err


def test_cli_refuses_bad_log_options(tmp_path, capsys):
    log = tmp_path / "run.csv"
    for option, message in ((["--log-rate", "300"], "whole number of steps"),
                            (["--log-columns", "x,z"], "--log-columns"),
                            (["--log-noise", "pos=-1"], "--log-noise")):
        assert cli.main(["--duration", "1", "--log", str(log), *option]) == 2
        assert message in capsys.readouterr().err
        assert not log.exists()


def test_cli_runs_the_realistic_loop_and_refuses_bad_loop_flags(tmp_path, capsys):
    import fjsac_jax as fj

    gains = tmp_path / "kv40.json"
    fj.save_gains(gains, fj.paper_gains()._replace(k_v=40.0), "DSAC")
    flags = ["--gains", str(gains), "--duration", "2", "--control-rate", "500", "--delay", "1", "--noise",
             "pos=1e-3,vel=1e-2,motor_vel=1e-2", "--disturbance", "0.5:0.05", "--torque-limit", "30", "--seed", "4"]
    assert cli.main(flags) == 0
    out = capsys.readouterr().out
    assert "loop: control every 2 ms (500 Hz), delay 1 period(s)" in out and "diverged               False" in out
    for option, message in ((["--control-rate", "300"], "whole multiple of dt"),
                            (["--noise", "pos=-1"], "--noise"),
                            (["--torque-limit", "0"], "--torque-limit"),
                            (["--torque-limit", "30,20,10"], "--torque-limit"),
                            (["--disturbance", "0.5"], "--disturbance"),
                            (["--delay", "-1"], "--delay")):
        assert cli.main(["--duration", "1", *option]) == 2
        assert message in capsys.readouterr().err
