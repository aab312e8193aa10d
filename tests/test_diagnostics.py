"""The model-quality diagnostic: door counting, monotone alignment, k-step accuracy, the CLI."""

import json

import numpy as np
import pytest
import torch

from delip_pyro.cli import main
from delip_pyro.data import collect_random
from delip_pyro.diagnostics.alignment import align
from delip_pyro.diagnostics.quality import k_step_accuracy
from delip_pyro.diagnostics.regions import count_doors
from delip_pyro.envs import DoorsConfig, DoorsPOMDP

X = np.round(np.arange(-15, 15 + 1e-9, 0.1), 6)
DOORS = DoorsConfig().doors


def test_true_signal_finds_all_four_doors():
    door = DoorsPOMDP().signal_means(X)[:, 2]
    r = count_doors(X, door, DOORS)
    assert r["doors_found"] == 4 and r["spurious_door_regions"] == 0


def test_missing_and_merged_doors_are_not_counted():
    # the paper's failure: the door at -6 missing, 6 to 12 merged into one wide region
    door = ((np.abs(X + 12) < 1) | ((X > 5) & (X < 13))).astype(float)
    r = count_doors(X, door, DOORS)
    assert r["doors_found"] == 1 and r["found_doors"] == [-12.0]
    shifted = DoorsPOMDP().signal_means(X + 3.0)[:, 2]  # every door 3 units off
    assert count_doors(X, shifted, DOORS)["doors_found"] == 0


def test_affine_alignment_recovers_an_affine_latent():
    rng = np.random.default_rng(0)
    pos = rng.uniform(-15, 15, size=(20, 30))
    states = (-2.0 * pos + 1.0)[..., None]
    al = align(states, pos, "affine")
    assert al.r2 > 0.999
    assert np.allclose(al.to_latent(np.array([0.0, 5.0]))[:, 0], [1.0, -9.0])
    noise = rng.normal(size=(20, 30, 1))  # a latent that ignores position
    assert align(noise, pos, "affine").r2 < 0.05


def test_affine_alignment_is_not_shrunk_by_an_unsure_posterior_mean():
    # a calibrated posterior mean (x | s ~ N(s, 3^2)) is shrunk towards the prior relative to x;
    # the alignment must still put latent 10 at position 10, not regress the slope towards 0
    rng = np.random.default_rng(2)
    s = rng.normal(0.0, 6.0, size=(50, 40))
    x = s + rng.normal(0.0, 3.0, size=s.shape)
    al = align(s[..., None], x, "affine")
    np.testing.assert_allclose(al.to_latent(np.array([0.0, 10.0]))[:, 0], [0.0, 10.0], atol=0.3)
    assert 0.7 < al.r2 < 0.85


def test_median_alignment_is_not_pulled_in_by_confused_doors():
    # a posterior that places a quarter of the steps at a door 7 units to either side: least squares
    # dilutes the slope of position on the latent, so the map reads every door nearer the middle;
    # the median fit keeps position 10 at latent 10
    rng = np.random.default_rng(3)
    x = rng.uniform(-15, 15, size=(60, 50))
    s = x + rng.normal(0.0, 0.3, size=x.shape)
    confused = rng.random(x.shape) < 0.25
    s[confused] += 7.0 * rng.choice([-1.0, 1.0], size=int(confused.sum()))
    mean, median = align(s[..., None], x, "affine"), align(s[..., None], x, "affine", fit="median")
    assert abs(mean.to_latent(np.array([10.0]))[0, 0] - 10.0) > 1.0
    np.testing.assert_allclose(median.to_latent(np.array([-10.0, 0.0, 10.0]))[:, 0], [-10.0, 0.0, 10.0], atol=0.15)
    np.testing.assert_allclose(median.to_position(median.to_latent(np.array([3.0]))), [3.0], atol=1e-6)
    assert median.r2 == mean.r2  # R^2 is the least-squares fit's either way
    with pytest.raises(ValueError, match="alignment fit must be 'mean' or 'median'"):
        align(s[..., None], x, fit="huber")


def test_isotonic_alignment_inverts_a_monotone_latent():
    rng = np.random.default_rng(1)
    pos = rng.uniform(-15, 15, size=(40, 25))
    states = np.tanh(pos / 10.0)[..., None]
    al = align(states, pos, "isotonic")
    grid = np.array([-10.0, 0.0, 10.0])
    assert np.allclose(al.to_latent(grid)[:, 0], np.tanh(grid / 10.0), atol=0.02)


class _TrueModel:
    """The real dynamics in the model's plain-torch interface, latent = position."""

    def transition_params(self, s, a):
        step = torch.tensor([-1.0, 1.0, 0.0])[a].unsqueeze(-1)
        return (s + step).clamp(-15, 15), torch.full_like(s, 0.1)

    def observation_params(self, s):
        m = torch.as_tensor(DoorsPOMDP().signal_means(s[:, 0].numpy()), dtype=torch.float32)
        return m, torch.full_like(m, 0.1)


def test_k_step_accuracy_of_the_true_dynamics_beats_the_no_door_baseline():
    d = collect_random(40, seed=5, n_steps=40)
    s = torch.as_tensor(d.positions).unsqueeze(-1)
    obs, act = torch.as_tensor(d.observations), torch.as_tensor(d.actions)
    acc1 = k_step_accuracy(_TrueModel(), s, obs, act, 1)
    acc10 = k_step_accuracy(_TrueModel(), s, obs, act, 10)
    baseline = float(((obs > 0.5).sum(-1) == 0).float().mean())
    assert acc1 > 0.97 and acc10 > baseline + 0.05


def test_train_and_evaluate_model_commands(tmp_path, capsys):
    data = tmp_path / "d.npz"
    assert main(["collect", "--episodes", "30", "--steps", "12", "--seed", "2", "--out", str(data)]) == 0
    ck = tmp_path / "m.pt"
    args = ["train", "--data", str(data), "--seed", "1", "--out", str(ck), "--max-epochs", "2", "--batch-size", "10", "--no-progress", "--init-method", "random"]
    assert main(args) == 0
    assert main(args) == 2  # refuses to overwrite without --force or --resume
    out = tmp_path / "eval.json"
    capsys.readouterr()
    assert main(["evaluate-model", "--model", str(ck), "--out", str(out), "--episodes", "20"]) == 0
    line, guide_line = capsys.readouterr().out.splitlines()[-2:]
    assert line.startswith("per step: held-out ELBO") and "<= IWAE (K=64)" in line and "<= exact log-likelihood" in line, line
    assert "(from 64 draws an episode: " in line, line
    assert guide_line.startswith("guide R2: ") and "on its mean path" in guide_line and "on its posterior mean" in guide_line, guide_line
    r = json.loads(out.read_text())
    assert 0 <= r["doors_found"] <= 4 and isinstance(r["goal_reward_found"], bool)
    assert set(r["k_step_accuracy"]) == {"0", "1", "5", "10"} and 0.0 <= r["no_door_baseline_accuracy"] <= 1.0
    assert r["heldout_elbo_per_step"] <= r["heldout_iwae_per_step"] and r["iwae_particles"] == 64
    assert (tmp_path / "eval.png").stat().st_size > 1000
    assert main(["evaluate-model", "--model", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "e2.json")]) == 2


def test_a_wide_blur_near_a_door_is_not_a_door():
    blur = ((X > 11) & (X <= 15)).astype(float)  # "on" over 4 units, centred 1 from the door at 12
    assert count_doors(X, blur, DOORS)["doors_found"] == 0


def test_alignment_maps_latents_back_to_positions():
    from delip_pyro.diagnostics.alignment import align

    rng = np.random.default_rng(0)
    x = rng.uniform(-15, 15, size=(20, 50))
    s = (-0.5 * x + 2.0)[..., None] + 0.01 * rng.normal(size=(20, 50, 1))
    al = align(s, x, "affine")
    np.testing.assert_allclose(al.to_position(s), x, atol=0.1)
    assert al.r2 > 0.999


def test_reference_model_matches_the_true_signals_and_refuses_other_models():
    from delip_pyro.inference.guide import GuideConfig
    from delip_pyro.inference.loading import build
    from delip_pyro.inference.model import ModelConfig
    from delip_pyro.testing import fit_reference_model

    data = collect_random(200, seed=0, n_steps=30)
    model, _ = build(ModelConfig(latent_dim=1, hidden_dim=32), GuideConfig())
    fit_reference_model(model, data)
    x = np.array([-3.0, 0.0, 3.0, 6.0, 9.0])  # where these robots go most: the goal door at 6 and no door
    pred = model.observation_params(torch.as_tensor(x, dtype=torch.float32)[:, None])[0].detach().numpy()
    assert np.array_equal(pred > 0.5, DoorsPOMDP(data.env_config).signal_means(x) > 0.5)
    assert not any(p.requires_grad for p in model.parameters())
    with pytest.raises(ValueError, match="1-D model"):
        fit_reference_model(build(ModelConfig(latent_dim=2), GuideConfig())[0], data)


def test_exact_states_judge_the_model_apart_from_its_guide():
    # a known-good 1-D model with an untrained guide: the guide's states say nothing about position,
    # the model's own exact posterior does, and its log-likelihood bounds the ELBO from above
    from delip_pyro.data import data_tensors
    from delip_pyro.diagnostics.quality import DiagnosticConfig, evaluate_model, exact_state_means
    from delip_pyro.inference.guide import GuideConfig
    from delip_pyro.inference.loading import build
    from delip_pyro.inference.model import ModelConfig
    from delip_pyro.testing import fit_reference_model

    data = collect_random(200, seed=0, n_steps=30)
    model, guide = build(ModelConfig(latent_dim=1, hidden_dim=32), GuideConfig())
    fit_reference_model(model, data)
    held = collect_random(100, seed=5, n_steps=30)
    exact = evaluate_model(model, guide, held, DiagnosticConfig(states="exact"))
    by_guide = evaluate_model(model, guide, held, DiagnosticConfig(states="guide"))
    assert exact["alignment"]["states"] == "exact" and by_guide["alignment"]["states"] == "guide"
    assert exact["alignment"]["r2_position_on_latent"] > 0.6 > by_guide["alignment"]["r2_position_on_latent"] + 0.3
    assert exact["alignment"]["guide_r2_position_on_latent"] == pytest.approx(by_guide["alignment"]["r2_position_on_latent"])
    # the guide's posterior mean by its draws is reported beside its mean path
    assert 0.0 <= exact["alignment"]["guide_posterior_mean_r2"] <= 1.0
    coarse = evaluate_model(model, guide, held, DiagnosticConfig(guide_draws=0, iwae_particles=0, exact_points=241))
    assert coarse["alignment"]["guide_posterior_mean_r2"] is None
    # the exact likelihood on the config's grid: 241 points overstate it (tests/test_smoother.py)
    assert coarse["heldout_log_likelihood_per_step"] > exact["heldout_log_likelihood_per_step"]
    assert exact["heldout_log_likelihood_per_step"] > exact["heldout_elbo_per_step"] and by_guide["heldout_log_likelihood_per_step"] is None
    # the gap in order: ELBO <= IWAE (K = 64) <= exact, each gap the exact value less the bound
    elbo, iwae, ll = (exact[k] for k in ("heldout_elbo_per_step", "heldout_iwae_per_step", "heldout_log_likelihood_per_step"))
    assert exact["iwae_particles"] == 64 and exact["iwae_episodes"] == 100
    assert elbo < iwae < ll + 0.02
    assert exact["elbo_gap_per_step"] == pytest.approx(ll - elbo) and exact["iwae_gap_per_step"] == pytest.approx(ll - iwae)
    # the ELBO from the IWAE's 64 draws an episode: below the IWAE, near the one-draw estimate of the same ELBO
    many = exact["heldout_elbo_many_draws_per_step"]
    assert many < iwae and abs(many - elbo) < 0.5 * (iwae - elbo) + 0.05
    assert exact["elbo_many_draws_gap_per_step"] == pytest.approx(ll - many)
    # the gaps' standard errors over the episodes: the one-draw and the 64-draw gaps estimate the
    # same mean, within a few of them; one draw is the noisier; none without the IWAE's draws
    se1, se64 = exact["elbo_gap_se_per_step"], exact["elbo_many_draws_gap_se_per_step"]
    assert 0 < se64 < se1 and abs(exact["elbo_gap_per_step"] - exact["elbo_many_draws_gap_per_step"]) < 4 * se1
    assert coarse["elbo_gap_se_per_step"] is None and by_guide["elbo_many_draws_gap_se_per_step"] is None
    assert exact["smoother"] is None  # a 1-D latent has its exact answer
    with pytest.raises(ValueError, match="iwae_particles must be an integer >= 0"):
        DiagnosticConfig(iwae_particles=-1)
    default = evaluate_model(model, guide, held, DiagnosticConfig(iwae_particles=0, guide_draws=0))
    assert default["alignment"]["states"] == "exact" and default["alignment"]["fit"] == "median"  # "auto" on a 1-D latent
    with pytest.raises(ValueError, match="alignment_fit must be 'median' or 'mean'"):
        DiagnosticConfig(alignment_fit="lad")
    obs, act, rew = data_tensors(held)
    with pytest.raises(ValueError, match="exact states need a 1-D latent"):
        exact_state_means(build(ModelConfig(latent_dim=2), GuideConfig())[0], obs, act, rew, around=torch.zeros(1))


def test_the_guides_posterior_mean_averages_its_draws_under_its_own_seed():
    from delip_pyro.data import data_tensors
    from delip_pyro.diagnostics.quality import DiagnosticConfig, guide_posterior_means
    from delip_pyro.inference.guide import GuideConfig
    from delip_pyro.inference.loading import build
    from delip_pyro.inference.model import ModelConfig

    _, guide = build(ModelConfig(latent_dim=1, hidden_dim=16), GuideConfig(combiner_hidden=16))
    obs, act, rew = data_tensors(collect_random(8, seed=0, n_steps=12), "cpu")
    torch.manual_seed(123)
    before = torch.get_rng_state()
    one = guide_posterior_means(guide, obs, act, rew, draws=1, seed=5)
    assert torch.equal(torch.get_rng_state(), before)  # the caller's random stream is untouched
    torch.manual_seed(5)
    assert torch.equal(one, guide.sample_states(obs, act, rew))  # one draw is one guide path
    # many draws, in batches of 3 episode copies: the same figure for the same seed, and two seeds'
    # means agree far more closely than two single draws do
    a = guide_posterior_means(guide, obs, act, rew, draws=64, seed=1, max_batch=24)
    assert torch.equal(a, guide_posterior_means(guide, obs, act, rew, draws=64, seed=1, max_batch=24))
    b = guide_posterior_means(guide, obs, act, rew, draws=64, seed=2, max_batch=24)
    single = guide_posterior_means(guide, obs, act, rew, draws=1, seed=2)
    assert a.shape == (8, 12, 1) and (a - b).pow(2).mean() < 0.1 * (one - single).pow(2).mean()
    with pytest.raises(ValueError, match="guide_draws must be an integer >= 0"):
        DiagnosticConfig(guide_draws=-1)
