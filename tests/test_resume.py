"""Interrupted work survives: sweeps resume from saved chunks; corrupted saved files are refused by name."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

import fjsac_jax as fj
from fjsac_jax.commands import sweep as sweep_cli

#: Arguments of the small Monte-Carlo sweep that is interrupted (many short chunks, one gain set: with a
#: warm compilation cache the 40 chunks after the first take a few seconds, time for the interrupt to land).
#: In-process calls keep the test process's device count (the default --cpu-devices 0 after JAX has
#: started); the subprocesses, which produce the compared files, all run on one CPU device.
SWEEP_ARGS = ["--samples", "40", "--seed", "7", "--chunk-size", "1", "--duration", "60"]


#: The sweep CLI with Ctrl-C turned on even where this run inherited an ignored SIGINT (a suite started in
#: the background by a non-interactive shell): Python leaves an ignored SIGINT ignored.
_SWEEP_MAIN = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
               "sys.argv[0] = 'fjsac_jax.commands.sweep'; "
               "runpy.run_module('fjsac_jax.commands.sweep', run_name='__main__')")


def _sweep_command(out, gains_file, *extra):
    return [sys.executable, "-c", _SWEEP_MAIN, *SWEEP_ARGS, "--cpu-devices", "1", "--gains", str(gains_file),
            "--out", str(out), *extra]


def test_interrupted_sweep_resumes_to_the_uninterrupted_result(tmp_path):
    gains_file = tmp_path / "paper.json"
    fj.save_gains(gains_file, fj.paper_gains(), "DSAC")
    out = tmp_path / "interrupted"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(_sweep_command(out, gains_file), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    partial = out / "partial"
    deadline = time.monotonic() + 300
    while not list(partial.glob("set*_chunk*.npz")):  # wait for the first finished chunk
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "no chunk was saved"
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err[-2000:]
    assert "--resume" in err
    saved = len(list(partial.glob("set*_chunk*.npz")))
    assert 1 <= saved < 40, "the interrupt must land while chunks are still missing"
    assert not (out / "sweep.csv").exists()

    # Resume in a second process: only the missing chunks run, and the partial folder goes away.
    done = subprocess.run(_sweep_command(out, gains_file, "--resume"), env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"({saved} done before)" in done.stderr
    assert not partial.exists()

    # The same sweep uninterrupted, in a third process.
    ref = tmp_path / "uninterrupted"
    whole = subprocess.run(_sweep_command(ref, gains_file), env=env, capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr[-2000:]
    assert (out / "sweep.csv").read_text() == (ref / "sweep.csv").read_text()
    a, b = (json.loads((d / "sweep.json").read_text()) for d in (out, ref))
    assert a["plants"] == b["plants"]
    for name in a["gain_sets"]:
        assert a["gain_sets"][name]["metrics"] == b["gain_sets"][name]["metrics"]

    # Resuming a finished sweep, or one started with other arguments, is refused with exit 2.
    assert sweep_cli.main([*SWEEP_ARGS, "--gains", str(gains_file), "--out", str(ref), "--resume"]) == 2
    other = tmp_path / "other"
    (other / "partial").mkdir(parents=True)
    (other / "partial" / "manifest.json").write_text("{not json")
    assert sweep_cli.main([*SWEEP_ARGS, "--gains", str(gains_file), "--out", str(other), "--resume"]) == 2


def test_resume_refuses_a_corrupted_chunk_by_name(tmp_path, capsys):
    gains_file = tmp_path / "paper.json"
    fj.save_gains(gains_file, fj.paper_gains(), "DSAC")
    args = ["--samples", "4", "--chunk-size", "2", "--duration", "2", "--gains",
            str(gains_file), "--out", str(tmp_path / "s")]
    store = sweep_cli.PartialStore(tmp_path / "s" / "partial", {"x": 1}, resume=False)
    assert store.count() == 0
    # A manifest of other arguments: refused, naming what differs.
    assert sweep_cli.main([*args, "--resume"]) == 2
    assert "other arguments" in capsys.readouterr().err
    # The right manifest with a truncated chunk file: refused, naming the file.
    plants, _ = sweep_cli._plants(sweep_cli.build_parser().parse_args(args))
    gain_sets = {"paper (DSAC)": (fj.paper_gains(), "DSAC", str(gains_file))}
    parsed = sweep_cli.build_parser().parse_args(args)
    fingerprint = sweep_cli._fingerprint(parsed, plants, gain_sets, fj.square_trajectory())
    sweep_cli.PartialStore(tmp_path / "s" / "partial", fingerprint,
                           resume=False)
    bad = tmp_path / "s" / "partial" / "set00_chunk00000.npz"
    bad.write_bytes(b"PK\x03\x04 truncated")
    assert sweep_cli.main([*args, "--resume"]) == 2
    assert str(bad) in capsys.readouterr().err


def test_corrupted_tuning_files_are_refused_and_left_untouched(tmp_path, capsys):
    from fjsac_jax.commands import tune

    out = tmp_path / "tune"
    out.mkdir()
    from tuning import tune_spec

    settings = tune_spec(train_k="300", eval_k="300", iterations=2, eval_path=["none"]).to_json()
    files = {
        "run.json": json.dumps({"settings": settings}),
        "history.json": json.dumps({"history": []}),
        "gains.json": json.dumps(fj.gains_to_dict(fj.paper_gains(), "DSAC")),
        "checkpoint.npz": b"PK\x03\x04 this is not a whole zip file",
    }
    for name, content in files.items():
        (out / name).write_bytes(content.encode() if isinstance(content, str) else content)

    def snapshot():
        return {p.name: p.read_bytes() for p in out.iterdir()}

    before = snapshot()
    for broken, text in (("checkpoint.npz", None), ("history.json", "{\"history\": [1, 2"),
                         ("run.json", "not json at all")):
        if text is not None:
            (out / broken).write_text(text)
            before = snapshot()
        assert tune.main(["--resume", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert str(out / broken) in err, err
        assert "Traceback" not in err
        assert snapshot() == before, f"files changed after refusing {broken}"
    np.testing.assert_equal(sorted(before), sorted(files))
