import json

import numpy as np

from fjsac_jax import cli


def test_cli_saves_npz_and_prints_metrics(tmp_path, capsys):
    out = tmp_path / "run.npz"
    rc = cli.main(["--controller", "DMSAC", "--stiffness", "350", "--duration", "16", "--out", str(out), "--json"])
    assert rc == 0
    data = np.load(out)
    assert data["y"].shape == (16_000, 4)
    for name in ("t", "y_m", "x_rd", "tau", "q", "q_m", "diverged"):
        assert name in data
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["diverged"] is False
    assert metrics["corner_overshoots"][0] > 0


def test_cli_reports_bad_input(capsys):
    assert cli.main(["--dt", "0.01", "--duration", "1"]) == 2
    assert "too large" in capsys.readouterr().err
