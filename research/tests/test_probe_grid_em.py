"""The grid-EM probe (research/probe_grid_em.py) end to end: a slow check, run by `make test-slow`."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROBE = ROOT / "research" / "probe_grid_em.py"
pytestmark = pytest.mark.slow


def test_em_probe_runs_and_the_truth_scores_best(tmp_path):
    out = tmp_path / "em.json"
    cmd = [sys.executable, str(PROBE), "--seed", "0", "--episodes", "150",
           "--heldout-episodes", "150", "--iters", "3", "--init", "truth", "--smooth-start", "0", "--clip", "15", "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT)
    r = json.loads(out.read_text())
    ll = r["train_log_likelihood_per_step"]
    assert all(b >= a - 1e-6 for a, b in zip(ll, ll[1:]))  # EM never lowers the likelihood
    # started at the task's own signals, EM stays there: all four doors, the goal reward
    assert r["doors_found"] == 4 and r["goal_reward_found"]
    assert abs(r["heldout_log_likelihood_per_step"] - r["true_signals_log_likelihood_per_step"]) < 0.05
    assert r["seed"] == 0 and r["config"]["clip"] == 15.0 and "version" in r


def test_em_probe_restarts_keep_the_best_fit(tmp_path):
    out = tmp_path / "em.json"
    cmd = [sys.executable, str(PROBE), "--seed", "1", "--episodes", "100",
           "--heldout-episodes", "50", "--iters", "4", "--learn-moves", "--freeze-moves", "1", "--restarts", "2",
           "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT)
    r = json.loads(out.read_text())
    lls = [f["train_log_likelihood_per_step"] for f in r["restarts"]]
    assert [f["init_seed"] for f in r["restarts"]] == [1, 2]
    assert r["chosen_init_seed"] == r["restarts"][lls.index(max(lls))]["init_seed"]
    assert r["moves_left_right_open"] == r["restarts"][lls.index(max(lls))]["moves"]
    assert r["moves_left_right_open"] != [-1.0, 1.0, 0.0]  # learned, not the task's


def test_em_probe_rejects_bad_settings():
    cmd = [sys.executable, str(PROBE), "--restarts", "0"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 2 and "--restarts must be at least 1" in res.stderr


def test_em_probe_wall_anchored_start_places_the_doors(tmp_path):
    # dead reckoning from the wall sightings alone, before EM has moved the map: one iteration
    out = tmp_path / "em.json"
    cmd = [sys.executable, str(PROBE), "--seed", "2", "--episodes", "600",
           "--heldout-episodes", "100", "--iters", "1", "--init", "walls", "--smooth-start", "0", "--clip", "15",
           "--out", str(out)]
    res = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT)
    assert "wall-anchored start" in res.stdout
    r = json.loads(out.read_text())
    assert r["doors_found"] == 4 and r["spurious_door_regions"] == 0
    assert r["alignment"]["r2_position_on_latent"] > 0.9
    assert -16 < r["left_wall_below"] < -13 and 13 < r["right_wall_above"] < 16
