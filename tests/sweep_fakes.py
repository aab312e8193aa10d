"""Cheap stand-in methods for testing the sweep engine (importable by spawned workers)."""

import os
import time
from pathlib import Path

from delip_pyro.experiments.sweep import Dependency


def needs(cell, config):
    return [Dependency(f"pre-s{cell.seed}", "sweep_fakes:build")]


def build(config, path: Path):
    log = Path(config["log"])
    if path.name in config.get("slow_builds", ()):  # a long pretraining
        time.sleep(config.get("build_sleep_s", 5.0))
    # a build fails while the log folder holds fail_build.txt naming it
    fail = log / "fail_build.txt"
    if fail.exists() and fail.read_text().strip() == path.name:
        raise RuntimeError(f"build {path.name} broke")
    path.mkdir(parents=True, exist_ok=True)
    (path / "built").write_text("1")
    with open(log / "builds.txt", "a") as f:
        f.write(path.name + "\n")
    _event(log, f"built {path.name}")


def _event(log: Path, what: str) -> None:
    with open(log / "events.txt", "a") as f:
        f.write(what + "\n")


def run(cell, config, deps, workdir):
    log = Path(config["log"])
    with open(log / "runs.txt", "a") as f:
        f.write(cell.cell_id + "\n")
    _event(log, f"ran {cell.cell_id}")
    if config.get("sleep_s"):  # a long cell: its worker's pid for the test to watch
        with open(log / "pids.txt", "a") as f:
            f.write(f"{os.getpid()}\n")
        time.sleep(config["sleep_s"])
    # a cell fails while the log folder holds fail_at.txt naming its size (a fault fixed between runs)
    fail = log / "fail_at.txt"
    if fail.exists() and cell.train_episodes == int(fail.read_text()):
        raise RuntimeError("boom at %d" % cell.train_episodes)
    for p in deps.values():
        assert (p / "built").exists()
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "cell.txt").write_text(cell.cell_id)
    n = cell.train_episodes or 1000
    ret = 10.0 + cell.seed + (n / 100.0 if cell.method == "learner" else 50.0)
    return {"method": cell.method, "episodes": 4, "mean_return": ret, "stderr_return": 1.0,
            "mean_regret": 100.0 - ret, "regrets": [100.0 - ret - 1, 100.0 - ret + 1], "train_seconds": 0.1}
