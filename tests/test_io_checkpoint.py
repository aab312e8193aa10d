"""Atomic writes, checkpoints and dataclass command-line options."""

import argparse
import json
import subprocess
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from delip_pyro.checkpoint import CheckpointError, capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint
from delip_pyro.config import add_dataclass_arguments, dataclass_from_arguments
from delip_pyro.envs import DoorsConfig
from delip_pyro.io import atomic_path, atomic_write_json, git_commit, run_metadata, source_commit


def test_atomic_path_keeps_old_file_on_failure(tmp_path):
    target = tmp_path / "f.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half-written")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]
    with atomic_path(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"


def test_atomic_json_and_run_metadata(tmp_path):
    meta = run_metadata(seed=3, config={"a": 1}, method="x")
    atomic_write_json(tmp_path / "r.json", meta)
    back = json.loads((tmp_path / "r.json").read_text())
    assert back["seed"] == 3 and back["config"] == {"a": 1} and back["method"] == "x" and "version" in back
    assert back["commit"] == source_commit()


def test_git_commit_names_the_checkout_and_marks_changed_tracked_files(tmp_path):
    assert git_commit(tmp_path) is None  # not a checkout
    def git(*args):
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True, capture_output=True)
    git("init", "-q")
    (tmp_path / "a.txt").write_text("one")
    git("add", "a.txt")
    git("commit", "-q", "-m", "one")
    sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    assert git_commit(tmp_path) == sha and len(sha) == 40
    (tmp_path / "b.txt").write_text("untracked")  # untracked files do not make it dirty
    assert git_commit(tmp_path) == sha
    (tmp_path / "a.txt").write_text("two")
    assert git_commit(tmp_path) == sha + "-dirty"


def test_checkpoint_round_trip_and_kind_check(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", "demo", {"w": torch.arange(3.0), "epoch": 4})
    state = load_checkpoint(path, kind="demo")
    assert state["epoch"] == 4 and torch.equal(state["w"], torch.arange(3.0))
    with pytest.raises(CheckpointError, match="is a 'demo' checkpoint, expected 'drqn'"):
        load_checkpoint(path, kind="drqn")


@pytest.mark.parametrize("content", [b"", b"garbage", None])
def test_bad_checkpoint_files(tmp_path, content):
    path = tmp_path / "bad.pt"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(CheckpointError, match=str(path)):
        load_checkpoint(path)


def test_foreign_and_newer_checkpoints(tmp_path):
    torch.save({"weights": 1}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="no 'kind' entry"):
        load_checkpoint(tmp_path / "foreign.pt")
    torch.save({"kind": "demo", "format_version": 99}, tmp_path / "newer.pt")
    with pytest.raises(CheckpointError, match="newer"):
        load_checkpoint(tmp_path / "newer.pt")


def test_rng_state_round_trip():
    state = capture_rng_state()
    a = (torch.rand(3), np.random.rand(3))
    restore_rng_state(state)
    b = (torch.rand(3), np.random.rand(3))
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1])


@dataclass
class _Cfg:
    lr: float = 0.001
    epochs: int = 10
    clip: bool | None = None
    sizes: tuple[int, ...] = (1, 2)
    name: str = "x"
    jit: bool = False
    floor: float | None = -4.6


def test_dataclass_arguments_round_trip():
    parser = argparse.ArgumentParser()
    add_dataclass_arguments(parser, _Cfg, prefix="train")
    add_dataclass_arguments(parser, DoorsConfig, prefix="env")
    args = parser.parse_args(["--train-lr", "0.01", "--train-sizes", "3", "4", "5", "--train-jit", "true", "--env-doors", "5", "-5", "--env-goal-door", "1"])
    cfg = dataclass_from_arguments(_Cfg, args, prefix="train")
    assert cfg == _Cfg(lr=0.01, sizes=(3, 4, 5), jit=True)
    env = dataclass_from_arguments(DoorsConfig, args, prefix="env")
    assert env.doors == (-5.0, 5.0) and env.goal_position == 5.0 and env.motion_noise == 0.1
    # an optional number takes "none" (its unset value) as well as a number
    for text, want in (("none", None), ("None", None), ("-9", -9.0)):
        args = parser.parse_args(["--train-floor", text])
        assert dataclass_from_arguments(_Cfg, args, prefix="train").floor == want
    with pytest.raises(SystemExit):
        parser.parse_args(["--train-floor", "low"])
