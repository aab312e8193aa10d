"""`delip plan` / scripts/plan.py: result files, refusal to overwrite, clear errors, resume."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from delip_pyro import evaluation
from delip_pyro.cli import main

ROOT = Path(__file__).resolve().parents[1]
KEYS = ("method", "episodes", "seed", "mean_return", "stderr_return", "mean_regret", "seconds_per_step",
        "simulations_per_step", "config", "version")


def _plan(*args):
    return main(["plan", "--no-progress", "--env-horizon", "20", *args])


def test_random_writes_the_result_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert _plan("--random", "--episodes", "3", "--seed", "1", "--out", str(out)) == 0
    res = json.loads(out.read_text())
    assert all(k in res for k in KEYS) and res["method"] == "random" and res["episodes"] == 3
    before = out.read_text()
    assert _plan("--random", "--episodes", "2", "--out", str(out)) == 2
    assert "already exists" in capsys.readouterr().err and out.read_text() == before
    assert _plan("--random", "--episodes", "2", "--seed", "1", "--out", str(out), "--force") == 0
    assert json.loads(out.read_text())["returns"] == res["returns"][:2]


def test_oracle_through_the_script(tmp_path):
    out = tmp_path / "o.json"
    cmd = [sys.executable, str(ROOT / "scripts" / "plan.py"), "--oracle", "--episodes", "2", "--seed", "0",
           "--pomcp-simulations", "100", "--filter-n-particles", "100", "--env-horizon", "15",
           "--no-progress", "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True)
    res = json.loads(out.read_text())
    assert res["method"] == "oracle" and res["simulations_per_step"] == 100
    assert res["config"]["agent"]["pomcp"]["simulations"] == 100 and res["config"]["env"]["horizon"] == 15


@pytest.mark.parametrize("flag", ["--drqn", "--model"])
def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys, flag):
    out = tmp_path / "x.json"
    assert _plan(flag, str(tmp_path / "missing.pt"), "--episodes", "1", "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert err.startswith("delip plan: error:") and len(err.strip().splitlines()) == 1
    assert ("missing.pt" in err) or ("unavailable" in err)
    assert not out.exists()


def test_bad_settings_are_rejected(tmp_path, capsys):
    assert _plan("--oracle", "--pomcp-simulations", "0", "--out", str(tmp_path / "y.json")) == 2
    assert "simulations" in capsys.readouterr().err


def test_interrupted_run_resumes_to_the_same_result(tmp_path, monkeypatch, capsys):
    ref = tmp_path / "ref.json"
    assert _plan("--random", "--episodes", "4", "--seed", "5", "--out", str(ref)) == 0
    out = tmp_path / "int.json"
    real = evaluation.run_episode

    def interrupt_at_2(agent, episode, seed, config):
        if episode == 2:
            raise KeyboardInterrupt
        return real(agent, episode, seed, config)

    monkeypatch.setattr(evaluation, "run_episode", interrupt_at_2)
    assert _plan("--random", "--episodes", "4", "--seed", "5", "--out", str(out)) == 130
    partial = tmp_path / "int.json.partial.json"
    assert not out.exists() and len(json.loads(partial.read_text())["records"]) == 2
    monkeypatch.setattr(evaluation, "run_episode", real)
    assert _plan("--random", "--episodes", "4", "--seed", "5", "--out", str(out)) == 2  # needs --resume
    assert "--resume" in capsys.readouterr().err
    assert _plan("--random", "--episodes", "4", "--seed", "6", "--out", str(out), "--resume") == 2  # other seed
    assert _plan("--random", "--episodes", "4", "--seed", "5", "--out", str(out), "--resume") == 0
    assert json.loads(out.read_text())["returns"] == json.loads(ref.read_text())["returns"]
    assert not partial.exists()


@pytest.fixture
def no_episodes(monkeypatch):
    """Fail the test if any episode is run."""
    def refuse(*args):
        raise AssertionError("an episode ran before the output was checked")

    monkeypatch.setattr(evaluation, "run_episode", refuse)


@pytest.mark.parametrize("case", ["under_a_file", "a_folder", "exists"])
def test_an_unusable_out_fails_before_any_episode(tmp_path, capsys, no_episodes, case):
    (tmp_path / "file.txt").write_text("x")
    (tmp_path / "exists.json").write_text("{}")
    out = {"under_a_file": tmp_path / "file.txt" / "sub" / "r.json", "a_folder": tmp_path,
           "exists": tmp_path / "exists.json"}[case]
    assert _plan("--oracle", "--episodes", "50", "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"delip plan: error: {out}: ") and len(err.strip().splitlines()) == 1
    assert {"under_a_file": "is not a folder", "a_folder": "is a folder", "exists": "already exists"}[case] in err


def test_a_folder_that_refuses_writes_fails_before_any_episode(tmp_path, capsys, no_episodes, monkeypatch):
    import tempfile

    def read_only(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "TemporaryFile", read_only)  # a read-only folder (root may write anywhere)
    out = tmp_path / "new" / "r.json"
    assert _plan("--random", "--episodes", "5", "--out", str(out)) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"delip plan: error: {out}: cannot be written: {tmp_path}: Permission denied"
    assert not (tmp_path / "new").exists()
