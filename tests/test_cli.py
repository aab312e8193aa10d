"""The `delip` command line: collect and info, as a user runs them."""

import json
import subprocess
import sys

import numpy as np

from delip_pyro.cli import main
from delip_pyro.data import TrajectoryDataset


def test_collect_then_info(tmp_path, capsys):
    out = tmp_path / "d.npz"
    assert main(["collect", "--episodes", "30", "--seed", "4", "--out", str(out), "--env-motion-noise", "0.2"]) == 0
    data = TrajectoryDataset.load(out)
    assert data.n_episodes == 30 and data.metadata["seed"] == 4
    assert data.env_config.motion_noise == 0.2
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 30 and summary["steps"] == 100
    assert summary["return_mean"] == float(data.returns().mean())
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "30 episodes x 100 steps" in text and "seed 4" in text


def test_collect_same_seed_same_file_contents(tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    main(["collect", "--episodes", "10", "--seed", "1", "--out", str(a)])
    main(["collect", "--episodes", "10", "--seed", "1", "--out", str(b)])
    np.testing.assert_array_equal(TrajectoryDataset.load(a).observations, TrajectoryDataset.load(b).observations)


def test_collect_refuses_to_overwrite_without_force(tmp_path, capsys):
    out = tmp_path / "d.npz"
    main(["collect", "--episodes", "5", "--seed", "0", "--out", str(out)])
    before = out.read_bytes()
    assert main(["collect", "--episodes", "6", "--seed", "1", "--out", str(out)]) == 2
    assert "already exists; pass --force" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert main(["collect", "--episodes", "6", "--seed", "1", "--out", str(out), "--force"]) == 0
    assert TrajectoryDataset.load(out).n_episodes == 6


def test_bad_env_parameter_and_bad_file_give_one_line_errors(tmp_path, capsys):
    out = tmp_path / "d.npz"
    assert main(["collect", "--episodes", "5", "--seed", "0", "--out", str(out), "--env-goal-door", "9"]) == 2
    err = capsys.readouterr().err.strip()
    assert "goal_door index 9 is out of range" in err and len(err.splitlines()) == 1
    assert not out.exists()
    bad = tmp_path / "bad.npz"
    bad.write_text("nope")
    assert main(["info", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert str(bad) in err and len(err.splitlines()) == 1


def test_no_rewards_option(tmp_path):
    out = tmp_path / "nr.npz"
    main(["collect", "--episodes", "5", "--seed", "0", "--out", str(out), "--no-rewards"])
    assert not TrajectoryDataset.load(out).has_rewards


def test_console_script_and_module_entry_point(tmp_path):
    out = tmp_path / "m.npz"
    r = subprocess.run(
        [sys.executable, "-m", "delip_pyro", "collect", "--episodes", "3", "--seed", "0", "--out", str(out)],
        capture_output=True, text=True,
    )
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "delip_pyro", "info", str(out)], capture_output=True, text=True)
    assert r.returncode == 0 and "3 episodes x 100 steps" in r.stdout

