"""Exact grid inference: forward and forward-backward against brute-force enumeration; the EM probe."""

import itertools
import json
import subprocess
import sys
from pathlib import Path

import torch

from delip_pyro.inference.init.grid_hmm import forward, move_matrices, smooth

ROOT = Path(__file__).resolve().parents[1]


def _random_hmm(B=3, T=4, G=4, A=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    log_p0 = torch.log_softmax(torch.randn(G, generator=g, dtype=torch.float64), 0)
    P = torch.softmax(torch.randn(A, G, G, generator=g, dtype=torch.float64), -1)
    log_e = torch.randn(B, T, G, generator=g, dtype=torch.float64) * 2
    act = torch.randint(0, A, (B, T), generator=g)
    return log_p0, P, log_e, act


def _brute_force(log_p0, P, log_e, act):
    """log p per trajectory and marginals p(s_t = i | everything), by summing over every path."""
    B, T, G = log_e.shape
    logp = torch.full((B,), -float("inf"), dtype=torch.float64)
    marg = torch.zeros(B, T, G, dtype=torch.float64)
    for path in itertools.product(range(G), repeat=T):
        lp = log_p0[path[0]] + log_e[:, 0, path[0]]
        for t in range(1, T):
            lp = lp + torch.log(P[act[:, t - 1], path[t - 1], path[t]]) + log_e[:, t, path[t]]
        logp = torch.logaddexp(logp, lp)
        for t in range(T):
            marg[:, t, path[t]] += torch.exp(lp)
    return logp, marg / marg.sum(-1, keepdim=True)


def test_forward_and_smoothing_match_enumeration():
    log_p0, P, log_e, act = _random_hmm()
    logp, marg = _brute_force(log_p0, P, log_e, act)
    total, alpha = forward(log_p0, P, log_e, act)
    assert torch.allclose(total, logp, atol=1e-9)
    # the filtering distribution at the last step is the smoothing one
    assert torch.allclose(alpha[:, -1], marg[:, -1], atol=1e-9)
    total2, gamma = smooth(log_p0, P, log_e, act)
    assert torch.allclose(total2, logp, atol=1e-9)
    assert torch.allclose(gamma, marg, atol=1e-9)


def test_forward_is_differentiable():
    log_p0, P, log_e, act = _random_hmm()
    log_e.requires_grad_(True)
    forward(log_p0, P, log_e, act)[0].sum().backward()
    # d log p / d log_e[b, t, i] is the smoothing marginal of cell i
    _, gamma = smooth(log_p0, P, log_e.detach(), act)
    assert torch.allclose(log_e.grad, gamma, atol=1e-9)


def test_move_matrices_shift_and_clip():
    grid = torch.linspace(-5.0, 5.0, 11, dtype=torch.float64)
    P = move_matrices(grid, (-1.0, 1.0, 0.0), scale=0.2)
    assert torch.allclose(P.sum(-1), torch.ones(3, 11, dtype=torch.float64))
    assert P[1, 5].argmax() == 6 and P[0, 5].argmax() == 4 and P[2, 5].argmax() == 5
    clipped = move_matrices(grid, (-1.0, 1.0, 0.0), scale=0.2, clip=3.0)
    assert clipped[1, 8].argmax() == 8  # a right move from 3 stays at the wall
    assert clipped[1, 2].argmax() == 3  # and is unchanged inside


def test_em_probe_runs_and_the_truth_scores_best(tmp_path):
    out = tmp_path / "em.json"
    cmd = [sys.executable, str(ROOT / "scripts" / "probe_grid_em.py"), "--seed", "0", "--episodes", "150",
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
    cmd = [sys.executable, str(ROOT / "scripts" / "probe_grid_em.py"), "--seed", "1", "--episodes", "100",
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
    cmd = [sys.executable, str(ROOT / "scripts" / "probe_grid_em.py"), "--restarts", "0"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 2 and "--restarts must be at least 1" in res.stderr


def test_em_probe_wall_anchored_start_places_the_doors(tmp_path):
    # dead reckoning from the wall sightings alone, before EM has moved the map: one iteration
    out = tmp_path / "em.json"
    cmd = [sys.executable, str(ROOT / "scripts" / "probe_grid_em.py"), "--seed", "2", "--episodes", "600",
           "--heldout-episodes", "100", "--iters", "1", "--init", "walls", "--smooth-start", "0", "--clip", "15",
           "--out", str(out)]
    res = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT)
    assert "wall-anchored start" in res.stdout
    r = json.loads(out.read_text())
    assert r["doors_found"] == 4 and r["spurious_door_regions"] == 0
    assert r["alignment"]["r2_position_on_latent"] > 0.9
    assert -16 < r["left_wall_below"] < -13 and 13 < r["right_wall_above"] < 16
