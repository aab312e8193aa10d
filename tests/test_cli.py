"""The `delip` command line: collect and info, as a user runs them."""

import argparse
import dataclasses
import json
import subprocess
import sys

import numpy as np

from delip_pyro.cli import main
from delip_pyro.config import add_dataclass_arguments, field_comments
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



def test_help_and_info_import_neither_torch_nor_pyro(tmp_path):
    out = tmp_path / "d.npz"
    assert main(["collect", "--episodes", "3", "--seed", "0", "--out", str(out)]) == 0
    code = (
        "import contextlib, io, sys; from delip_pyro.cli import build_parser, main\n"
        "help_text = build_parser().format_help()\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
        "    main(['--help'])\n"
        "assert main(['info', sys.argv[1]]) == 0 and 'experiment' in help_text\n"
        "print(sorted(m for m in ('torch', 'pyro') if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "3 episodes x 100 steps" in r.stdout and r.stdout.strip().splitlines()[-1] == "[]"


def test_each_command_has_its_options_in_its_own_help():
    r = subprocess.run([sys.executable, "-m", "delip_pyro", "train", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "--max-steps" in r.stdout and "--model-latent-dim" in r.stdout
    teacher = " ".join(r.stdout.split("--teacher-weight FLOAT|none")[-1].split("--teacher-episodes")[0].split())
    assert "default: auto, 0.3 for a 1-D latent" in teacher and "None" not in teacher
    r = subprocess.run([sys.executable, "-m", "delip_pyro", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "drqn-train" in r.stdout and "--max-steps" not in r.stdout


def test_every_command_refuses_an_out_it_cannot_write_before_working(tmp_path, capsys):
    (tmp_path / "file.txt").write_text("x")
    bad = tmp_path / "file.txt" / "out"
    missing = str(tmp_path / "missing.npz")  # never read: the output is checked first
    commands = {
        "collect": ["--episodes", "5", "--seed", "0"],
        "train": ["--data", missing, "--seed", "0"],
        "evaluate-model": ["--model", str(tmp_path / "missing.pt")],
        "drqn-train": ["--data", missing, "--seed", "0"],
        "experiment": ["--preset", "tiny"],
    }
    for command, args in commands.items():
        assert main([command, *args, "--out", str(bad)]) == 2, command
        err = capsys.readouterr().err.strip()
        assert err == f"delip {command}: error: {bad}: cannot be written: {tmp_path / 'file.txt'} is not a folder", err


@dataclasses.dataclass(frozen=True)
class _Commented:
    # a first line
    # and a second
    width: int = 3  # and its own
    bare: float = 1.0

    # not a field's: a blank line stands between
    def method(self) -> int:
        return self.width


def test_each_field_option_says_what_its_comment_says():
    assert field_comments(_Commented) == {"width": "a first line and a second and its own"}
    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, _Commented)
    assert [a.help for a in p._actions if a.dest in ("width", "bare")] == ["a first line and a second and its own (default: 3)", "(default: 1.0)"]
    r = subprocess.run([sys.executable, "-m", "delip_pyro", "train", "--help"], capture_output=True, text=True)
    start = " ".join(r.stdout.split("--guide-start-components INT|none")[-1].split("--guide-likelihood-input")[0].split())
    assert r.returncode == 0 and start.startswith("the smoother's mixture message at t = 1 from its own head") and start.endswith("(default: None)")
