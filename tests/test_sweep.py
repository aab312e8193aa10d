"""The sweep engine and its summary, on stand-in methods and a hand-made results file."""

import csv
import importlib.util
import json
import math
from pathlib import Path
from shutil import copytree

import numpy as np
import pytest

from delip_pyro.experiments.summary import comparison_rows, finished, moved_goal_rows, plot_summary, quality_rows, read_results, summarise, write_summary_csv
from delip_pyro.experiments.sweep import MethodSpec, plan_cells, run_sweep

REG = {
    "learner": MethodSpec(run="sweep_fakes:run", needs="sweep_fakes:needs"),
    "oracle": MethodSpec(run="sweep_fakes:run", learns=False),
}


def _cfg(tmp_path, fail_at=None, **kw):
    (tmp_path / "log").mkdir(exist_ok=True)
    if fail_at is not None:
        (tmp_path / "log" / "fail_at.txt").write_text(str(fail_at))
    return {"log": str(tmp_path / "log"), **kw}


def _lines(path):
    return path.read_text().split() if path.exists() else []


def test_plan_cells_grid():
    cells = plan_cells(["full-env", "rewards-only"], ["learner", "oracle"], [10, 100], [0, 1], REG)
    assert len(cells) == 2 * 2 * (2 + 1)
    assert len({c.cell_id for c in cells}) == len(cells)
    with pytest.raises(ValueError, match="unknown methods"):
        plan_cells(["full-env"], ["nope"], [10], [0], REG)


@pytest.mark.parametrize("workers", [1, 2])
def test_sweep_runs_records_failures_and_resumes(tmp_path, workers):
    cfg = _cfg(tmp_path, fail_at=100)
    cells = plan_cells(["full-env"], ["learner", "oracle"], [10, 100, 1000], [0, 1], REG)
    out = tmp_path / "sweep"
    res = run_sweep(cfg, cells, REG, out, workers=workers, progress=False)
    assert res.ran == 8 and sorted(res.failed) == ["full-env/learner/n100/s0", "full-env/learner/n100/s1"]
    records = read_results(out / "results.jsonl")
    errors = [r for r in records if r["status"] == "error"]
    assert len(errors) == 2 and "boom at 100" in errors[0]["error"]
    assert (out / "summary.csv").exists() and (out / "return_regret.png").stat().st_size > 10_000
    # each finished cell worked in its own folder, the one its Cell names
    assert all((c.workdir(out) / "cell.txt").read_text() == c.cell_id for c in cells if c.cell_id not in res.failed)
    # the shared dependency was built once per seed, not once per cell
    assert sorted(_lines(tmp_path / "log" / "builds.txt")) == ["pre-s0", "pre-s1"]
    # a second run without --resume refuses to touch the results
    before = (out / "results.jsonl").read_bytes()
    with pytest.raises(FileExistsError, match="--resume"):
        run_sweep(cfg, cells, REG, out, progress=False)
    assert (out / "results.jsonl").read_bytes() == before
    # resume: only the failed cells run again (now they succeed), nothing finished is recomputed
    (tmp_path / "log" / "runs.txt").unlink()
    (tmp_path / "log" / "fail_at.txt").unlink()
    res = run_sweep(cfg, cells, REG, out, resume=True, workers=workers, progress=False)
    assert res.skipped == 6 and res.ran == 2 and not res.failed
    assert sorted(_lines(tmp_path / "log" / "runs.txt")) == ["full-env/learner/n100/s0", "full-env/learner/n100/s1"]
    assert sorted(_lines(tmp_path / "log" / "builds.txt")) == ["pre-s0", "pre-s1"]
    rows = {(r["method"], r["train_episodes"]): r for r in res.summary_rows}
    assert rows[("learner", 100)]["n_seeds"] == 2


def test_a_cell_whose_pretraining_exists_runs_while_another_seed_pretrains(tmp_path):
    # seed 0's pretraining is built by a first run; in the second, seed 0's new cell must not wait
    # for seed 1's long pretraining (5 s) to finish
    out = tmp_path / "sweep"
    cfg = _cfg(tmp_path, slow_builds=["pre-s1"], build_sleep_s=5.0)
    run_sweep(cfg, plan_cells(["full-env"], ["learner"], [10], [0], REG), REG, out, progress=False)
    res = run_sweep(cfg, plan_cells(["full-env"], ["learner"], [10, 100], [0, 1], REG), REG, out, resume=True, workers=2, progress=False)
    assert res.ran == 3 and not res.failed
    events = [e for e in (tmp_path / "log" / "events.txt").read_text().splitlines()]
    assert events.index("ran full-env/learner/n100/s0") < events.index("built pre-s1") < events.index("ran full-env/learner/n10/s1")


def test_a_failed_pretraining_fails_its_cells_only_and_is_rebuilt_on_resume(tmp_path):
    cfg = _cfg(tmp_path)
    (tmp_path / "log" / "fail_build.txt").write_text("pre-s1")
    cells = plan_cells(["full-env"], ["learner", "oracle"], [10, 100], [0, 1], REG)
    out = tmp_path / "sweep"
    res = run_sweep(cfg, cells, REG, out, workers=2, progress=False)
    assert sorted(res.failed) == sorted(["full-env/learner/n10/s1", "full-env/learner/n100/s1"])
    errors = [r for r in read_results(out / "results.jsonl") if r["status"] == "error"]
    assert all(r["error"].startswith("dependency pre-s1 failed: RuntimeError: build pre-s1 broke") for r in errors)
    assert sorted(_lines(tmp_path / "log" / "runs.txt")) == sorted(c.cell_id for c in cells if c.cell_id not in res.failed)
    (tmp_path / "log" / "fail_build.txt").unlink()
    res = run_sweep(cfg, cells, REG, out, resume=True, workers=2, progress=False)
    assert res.ran == 2 and not res.failed and _lines(tmp_path / "log" / "builds.txt").count("pre-s1") == 1


def test_summary_means_and_standard_errors_on_hand_made_results(tmp_path):
    recs = [
        {"cell_id": "a0", "variant": "full-env", "method": "delip", "train_episodes": 25, "seed": 0, "mean_return": 10.0, "mean_regret": 80.0, "stderr_return": 2.0, "status": "ok"},
        {"cell_id": "a1", "variant": "full-env", "method": "delip", "train_episodes": 25, "seed": 1, "mean_return": 20.0, "mean_regret": 70.0, "stderr_return": 2.0, "status": "ok"},
        {"cell_id": "a2", "variant": "full-env", "method": "delip", "train_episodes": 25, "seed": 2, "mean_return": 36.0, "mean_regret": 54.0, "stderr_return": 2.0, "status": "ok"},
        {"cell_id": "a3", "variant": "full-env", "method": "delip", "train_episodes": 25, "seed": 3, "status": "error", "error": "x"},
        {"cell_id": "b0", "variant": "full-env", "method": "oracle", "train_episodes": None, "seed": 0, "mean_return": 88.0, "mean_regret": 2.0, "stderr_return": 0.5, "regrets": [1.0, 2.0, 3.0], "status": "ok"},
        # a cell recorded twice (failed, then resumed): the latest ok record counts once
        {"cell_id": "a0", "variant": "full-env", "method": "delip", "train_episodes": 25, "seed": 0, "mean_return": 10.0, "mean_regret": 80.0, "stderr_return": 2.0, "status": "ok"},
    ]
    path = tmp_path / "results.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in recs) + "\n{\"torn")
    rows = summarise(read_results(path))
    delip = next(r for r in rows if r["method"] == "delip")
    assert delip["n_seeds"] == 3 and delip["mean_return"] == pytest.approx(22.0)
    expected_se = np.std([10, 20, 36], ddof=1) / math.sqrt(3)
    assert delip["stderr_return"] == pytest.approx(expected_se)
    assert delip["mean_regret"] == pytest.approx(68.0) and delip["stderr_basis"] == "seeds"
    oracle = next(r for r in rows if r["method"] == "oracle")
    assert oracle["stderr_return"] == 0.5 and oracle["stderr_regret"] == pytest.approx(1 / math.sqrt(3))
    assert oracle["stderr_basis"] == "episodes"
    write_summary_csv(rows, tmp_path / "summary.csv")
    with open(tmp_path / "summary.csv") as f:
        table = list(csv.DictReader(f))
    assert [t["method"] for t in table] == ["delip", "full-info", "oracle"] and table[2]["train_episodes"] == ""
    ceiling = next(r for r in rows if r["method"] == "full-info")
    assert ceiling["mean_return"] == pytest.approx(90.0) and ceiling["n_seeds"] == 3
    # one seed: the ceiling's standard error is over that seed's episodes (return + regret of each)
    one = [{"cell_id": "c0", "variant": "full-env", "method": "oracle", "seed": 0, "mean_return": 2.0, "mean_regret": 88.0,
            "returns": [1.0, 2.0, 3.0], "regrets": [88.0, 88.0, 88.0], "status": "ok"}]
    ceiling = next(r for r in summarise(one) if r["method"] == "full-info")
    assert ceiling["stderr_basis"] == "episodes" and ceiling["stderr_return"] == pytest.approx(1 / math.sqrt(3))


def test_finished_keeps_the_latest_ok_record_of_each_cell_in_first_seen_order():
    recs = [{"cell_id": "b", "status": "ok", "v": 1}, {"cell_id": "a", "status": "error"}, {"cell_id": "a", "status": "ok", "v": 2},
            {"cell_id": "b", "status": "ok", "v": 3}, {"cell_id": "b", "status": "error"}, {"cell_id": "c", "v": 4}]
    got = finished(recs)
    assert list(got) == ["b", "a", "c"]
    assert [r["v"] for r in got.values()] == [3, 2, 4]  # a later failure does not hide a finished cell; no status is ok


def test_comparison_pairs_delip_and_drqn_by_seed_and_reads_each_model():
    good = {"doors_found": 4, "spurious_door_regions": 0, "goal_reward_found": True, "guide_r2_position": 0.9, "elbo_gap_per_step": 0.5}
    bent = {**good, "doors_found": 3, "guide_r2_position": 0.7, "elbo_gap_per_step": 1.5}

    def rec(method, seed, ret, quality=None, n=100):
        r = {"cell_id": f"rewards-only/{method}/n{n}/s{seed}", "variant": "rewards-only", "method": method, "train_episodes": n,
             "seed": seed, "mean_return": ret, "mean_regret": 90.0 - ret, "status": "ok"}
        return {**r, "model_quality": quality} if quality else r

    recs = [rec("delip", 0, 80.0, good), rec("delip", 1, 60.0, bent), rec("delip", 2, 90.0, good),
            rec("drqn", 0, 70.0), rec("drqn", 1, 65.0), rec("drqn", 2, 70.0),
            rec("delip", 0, 50.0, good, n=25)]  # no DRQN cell to pair it with
    (row,) = comparison_rows(recs)
    diffs = np.array([10.0, -5.0, 20.0])
    assert (row["variant"], row["train_episodes"], row["n_pairs"]) == ("rewards-only", 100, 3)
    assert row["mean_difference"] == pytest.approx(diffs.mean())
    assert row["stderr_difference"] == pytest.approx(diffs.std(ddof=1) / math.sqrt(3))
    assert row["delip_ahead"] == 2 and row["delip_model_ok"] == 2
    quality = quality_rows(recs)
    assert [q["model_ok"] for q in quality] == [True, True, False, True]  # by size, then seed
    summary = {(r["method"], r["train_episodes"]): r for r in summarise(recs)}
    assert summary[("delip", 100)]["model_ok_rate"] == pytest.approx(2 / 3)
    assert summary[("delip", 100)]["mean_elbo_gap"] == pytest.approx(2.5 / 3)
    assert summary[("drqn", 100)]["model_ok_rate"] is None


def test_moved_goal_pairs_each_method_with_its_standard_goal_by_seed():
    def rec(variant, method, seed, ret, n=400):
        return {"cell_id": f"{variant}/{method}/n{n}/s{seed}", "variant": variant, "method": method, "train_episodes": n,
                "seed": seed, "mean_return": ret, "mean_regret": 90.0 - ret, "status": "ok"}

    recs = [rec("rewards-only", "delip", 0, 85.0), rec("rewards-only", "delip", 1, 80.0), rec("rewards-only", "delip", 2, 84.0),
            rec("changed-reward", "delip", 0, 83.0), rec("changed-reward", "delip", 1, 60.0),  # seed 2 not run yet
            rec("rewards-only", "drqn", 0, 70.0), rec("changed-reward", "drqn", 0, 40.0),
            rec("full-env", "delip", 0, 89.0), {**rec("changed-reward", "delip", 2, 0.0), "status": "error"}]
    rows = {r["method"]: r for r in moved_goal_rows(recs)}
    assert set(rows) == {"delip", "drqn"}
    d = np.array([-2.0, -20.0])
    assert rows["delip"]["n_pairs"] == 2 and rows["delip"]["mean_difference"] == pytest.approx(d.mean())
    assert rows["delip"]["stderr_difference"] == pytest.approx(d.std(ddof=1) / math.sqrt(2))
    assert rows["delip"]["within_10"] == 1 and rows["delip"]["mean_standard"] == pytest.approx(82.5)
    assert rows["drqn"]["within_10"] == 0 and math.isnan(rows["drqn"]["stderr_difference"])
    # within 10 either way: a moved goal far above a standard goal that failed is not "within 10" of it
    (above,) = moved_goal_rows([rec("rewards-only", "delip", 0, 70.0), rec("changed-reward", "delip", 0, 85.0),
                                rec("rewards-only", "delip", 1, 80.0), rec("changed-reward", "delip", 1, 89.0)])
    assert above["within_10"] == 1 and above["mean_difference"] == pytest.approx(12.0)


@pytest.mark.slow
def test_sweep_on_a_local_ray_cluster(tmp_path):
    ray = pytest.importorskip("ray", reason="the Ray backend is an optional extra: make test-slow installs it")
    import os

    here = os.path.dirname(__file__)
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": here}})
    try:
        cfg = _cfg(tmp_path, fail_at=100)
        cells = plan_cells(["full-env"], ["learner", "oracle"], [10, 100], [0], REG)
        res = run_sweep(cfg, cells, REG, tmp_path / "sweep", backend="ray", progress=False)
        assert res.ran == 3 and res.failed == ["full-env/learner/n100/s0"]
        assert (tmp_path / "sweep" / "summary.csv").exists()
    finally:
        ray.shutdown()


def test_the_figure_has_a_panel_per_variant_in_the_papers_order(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    closed = []
    monkeypatch.setattr(plt, "close", closed.append)  # keep the figure to read its panels
    recs = [{"cell_id": f"{v}/delip/n100/s0", "variant": v, "method": "delip", "train_episodes": 100, "seed": 0,
             "mean_return": 80.0, "mean_regret": 10.0, "returns": [79.0, 81.0], "regrets": [9.0, 11.0], "status": "ok"}
            for v in ("changed-reward", "rewards-only", "full-env")]
    plot_summary(summarise(recs), tmp_path / "f.png")
    (fig,) = closed
    assert [ax.get_title() for ax in fig.axes[:3]] == ["full-env", "rewards-only", "changed-reward"]


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
def test_a_sweep_stopped_by_a_signal_stops_its_workers(tmp_path, sig):
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg = _cfg(tmp_path, sleep_s=120)
    script = (
        "import sys; sys.path.insert(0, %r)\n"
        "from sweep_fakes import *\n"
        "from test_sweep import REG\n"
        "from delip_pyro.experiments.sweep import plan_cells, run_sweep\n"
        "cells = plan_cells(['full-env'], ['oracle'], [10], [0, 1], REG)\n"
        "run_sweep(%r, cells, REG, %r, workers=2, progress=False)\n"
    ) % (os.path.dirname(__file__), cfg, str(tmp_path / "sweep"))
    proc = subprocess.Popen([sys.executable, "-c", script])
    pids_file = tmp_path / "log" / "pids.txt"
    deadline = time.time() + 90
    while len(_lines(pids_file)) < 2 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    pids = [int(p) for p in _lines(pids_file)]
    assert len(pids) == 2, "the two cells did not start"
    proc.send_signal(getattr(signal, sig))  # SIGTERM stops the pool; after SIGKILL each worker sees itself orphaned
    assert proc.wait(timeout=60) != 0

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True

    deadline = time.time() + 10
    while any(alive(p) for p in pids) and time.time() < deadline:
        time.sleep(0.2)
    assert not any(alive(p) for p in pids), "a worker outlived its sweep"


def _export_script():
    """scripts/export_sweep.py's main, loaded from its file."""
    spec = importlib.util.spec_from_file_location("export_sweep", Path(__file__).parents[1] / "scripts" / "export_sweep.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


def test_export_keeps_each_finished_cell_once_and_a_copy_resumes_with_nothing_left(tmp_path):
    """scripts/export_sweep.py: a sweep run in two parts (seed 0 exported first, then seed 1 beside
    a failure) ends as one results folder holding every finished cell once; a copy of it resumes
    with nothing to run."""
    export = _export_script()
    cfg = _cfg(tmp_path, fail_at=100)
    run, results = tmp_path / "run", tmp_path / "results"
    cells = plan_cells(["full-env"], ["learner", "oracle"], [10, 100], [0, 1], REG)
    run_sweep(cfg, cells[:3], REG, run, progress=False)  # seed 0: n100 fails
    assert export([str(run), str(results)]) == 0
    assert sorted(r["cell_id"] for r in read_results(results / "results.jsonl")) == ["full-env/learner/n10/s0", "full-env/oracle/ref/s0"]
    (tmp_path / "log" / "fail_at.txt").unlink()
    run_sweep(cfg, cells, REG, run, resume=True, progress=False)  # n100/s0 again, and seed 1
    assert export([str(run), str(results)]) == 0
    records = read_results(results / "results.jsonl")
    assert sorted(r["cell_id"] for r in records) == sorted(c.cell_id for c in cells)
    assert all(r["status"] == "ok" for r in records)
    assert json.loads((results / "sweep.json").read_text())["planned"] == [c.cell_id for c in cells]
    assert (results / "summary.csv").exists() and (results / "return_regret.png").exists()
    copy = tmp_path / "copy"
    copytree(results, copy)
    (tmp_path / "log" / "runs.txt").unlink()
    res = run_sweep(cfg, cells, REG, copy, resume=True, progress=False)
    assert res.ran == 0 and res.skipped == len(cells) and not (tmp_path / "log" / "runs.txt").exists()


def test_export_refuses_a_folder_that_is_not_a_sweep(tmp_path, capsys):
    export = _export_script()
    (tmp_path / "run").mkdir()
    assert export([str(tmp_path / "run"), str(tmp_path / "results")]) == 2
    assert "results.jsonl: not found" in capsys.readouterr().err and not (tmp_path / "results").exists()
