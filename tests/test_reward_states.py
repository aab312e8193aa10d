"""Rewards-Only at the pretrained model's own posterior: the paths, their guide, and a reward learned
where the robot is."""

import pytest
import torch

from delip_pyro.checkpoint import load_checkpoint
from delip_pyro.data import collect_random, data_tensors
from delip_pyro.diagnostics.alignment import align
from delip_pyro.diagnostics.quality import DiagnosticConfig, evaluate_model, exact_state_means
from delip_pyro.inference.init.start import InitConfig
from delip_pyro.inference.loading import load_model_and_guide
from delip_pyro.inference.model import ModelConfig
from delip_pyro.inference.reward_states import PathGuide, PathScore, heldout_score, posterior_paths
from delip_pyro.inference.training import TrainConfig, Trainer
from delip_pyro.testing import embed_in_first_coordinate, reward_free_reference_checkpoint


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    """A reward-free checkpoint whose environment model is known-good and whose reward net is
    untrained (as after pretraining), and its guide barely trained."""
    path = tmp_path_factory.mktemp("pre") / "pre.pt"
    return path, reward_free_reference_checkpoint(path, collect_random(300, seed=0, n_steps=100))


def test_the_paths_are_draws_from_the_exact_posterior(pretrained):
    _, model = pretrained
    held = collect_random(40, seed=3, n_steps=60)
    obs, act, _ = data_tensors(held)
    paths = posterior_paths(model, obs, act, n_paths=32, seed=0)
    assert paths.shape == (40, 32, 60, 1)
    exact, _ = exact_state_means(model, obs, act, None, around=torch.zeros(1, 1, 1), n_grid=241)
    assert float((paths.mean(1) - exact).abs().mean()) < 0.3  # their mean is the smoothing mean
    # one path places the robot about as well as the posterior's mean (a draw, not the mean: a little worse)
    exact_r2 = align(exact.numpy(), held.positions).r2
    assert align(paths[:, 0].numpy(), held.positions).r2 > exact_r2 - 0.15
    assert torch.equal(paths, posterior_paths(model, obs, act, n_paths=32, seed=0))  # a seed, the same paths
    # a 2-D latent: the particle smoother's paths, the first coordinate the 1-D posterior's
    big = posterior_paths(embed_in_first_coordinate(model, 2), obs[:10], act[:10], n_paths=8, seed=0)
    assert big.shape == (10, 8, 60, 2) and float((big[..., :1].mean(1) - exact[:10]).abs().median()) < 0.5
    with pytest.raises(ValueError, match="n_paths must be a positive integer"):
        posterior_paths(model, obs, act, n_paths=0)


def test_the_path_guide_places_each_episode_on_its_own_paths():
    paths = torch.arange(3 * 2 * 4, dtype=torch.float32).view(3, 2, 4, 1)  # [N, M, T, D]
    index = torch.tensor([2, 0])
    drawn = PathGuide(paths).states(index)
    assert drawn.shape == (2, 4, 1) and all(any(torch.equal(drawn[k], paths[i, m]) for m in range(2)) for k, i in enumerate(index))
    every = PathGuide(paths, draw="all").states(torch.arange(3).repeat(2))  # path-major
    torch.testing.assert_close(every, paths.transpose(0, 1).reshape(6, 4, 1))
    with pytest.raises(ValueError, match="draw must be"):
        PathGuide(paths, draw="mean")


def test_the_heldout_score_is_the_complete_data_log_likelihood(pretrained):
    _, model = pretrained
    held = collect_random(5, seed=4, n_steps=20)
    obs, act, rew = data_tensors(held)
    paths = posterior_paths(model, obs, act, n_paths=3, seed=0)
    by_hand = 0.0
    for m in range(3):
        s = paths[:, m]
        lp = torch.distributions.Normal(*model.prior_params()).log_prob(s[:, 0]).sum()
        loc, scale = model.transition_params(s[:, :-1].reshape(-1, 1), act[:, :-1].reshape(-1))
        lp += torch.distributions.Normal(loc, scale).log_prob(s[:, 1:].reshape(-1, 1)).sum()
        o_loc, o_scale = model.observation_params(s.reshape(-1, 1))
        lp += torch.distributions.Normal(o_loc, o_scale).log_prob(obs.reshape(-1, 3)).sum()
        r_loc, r_scale = model.reward_params(s.reshape(-1, 1), act.reshape(-1))
        lp += torch.distributions.Normal(r_loc, r_scale).log_prob(rew.reshape(-1)).sum()
        by_hand += float(lp) / 3
    assert heldout_score(model, paths, obs, act, rew) == pytest.approx(by_hand / act.numel(), rel=1e-4)


def test_the_reward_site_alone_has_the_full_models_gradient_and_score_to_the_bit(pretrained):
    import pyro
    from pyro.infer import Trace_ELBO

    _, model = pretrained
    held = collect_random(6, seed=5, n_steps=30)
    obs, act, rew = data_tensors(held)
    paths = posterior_paths(model, obs, act, n_paths=4, seed=1)
    model.train_reward_only = True
    held_back = {p: p.requires_grad for p in model.parameters()}
    for p in model.parameters():  # as the trainer holds the environment model
        p.requires_grad_(any(p is q for q in model.reward.parameters()))
    index, n_total = torch.tensor([4, 1, 3]), 6
    grads = []
    for full in (True, False):
        guide = PathGuide(paths)
        torch.manual_seed(0)  # the same path per episode for both
        if full:
            loss = Trace_ELBO().differentiable_loss(lambda: model.model(obs[index], act[index], rew[index], index=index, n_total=n_total),
                                                    lambda: guide.guide(obs[index], act[index], rew[index], index=index, n_total=n_total))
        else:
            loss = Trace_ELBO().differentiable_loss(lambda: model.reward_model(guide.states(index), act[index], rew[index], index=index, n_total=n_total), lambda: None)
        model.zero_grad()
        loss.backward()
        grads.append([p.grad.clone() for p in model.reward.parameters()])
    model.train_reward_only = False
    for p, flag in held_back.items():
        p.requires_grad_(flag)
    pyro.clear_param_store()
    assert all(torch.equal(a, b) for a, b in zip(*grads)) and any(float(g.abs().max()) > 0 for g in grads[0])
    # the held-out score with the environment's sites scored once, as the reward net changes
    score = PathScore(model, paths, obs, act, rew)
    assert score() == heldout_score(model, paths, obs, act, rew)
    with torch.no_grad():
        next(model.reward.parameters()).add_(0.1)
    assert score() == heldout_score(model, paths, obs, act, rew)
    with torch.no_grad():
        next(model.reward.parameters()).sub_(0.1)


def test_rewards_only_at_the_posterior_finds_the_goal_where_the_guide_does_not(pretrained, tmp_path):
    # the pretrained guide is poor (one epoch); the model's own posterior is right
    path, _ = pretrained
    rewarded = collect_random(100, seed=7, n_steps=100)
    held = collect_random(100, seed=99, n_steps=100)
    found = {}
    for states in ("posterior", "guide"):
        # 400 steps, the last 200 with a redraw of the paths every 50: at 200 steps the goal's reward could
        # still leak to a look-alike door (goal peak 0.78, goal test failed; docs/findings.md#does-longer-training-change-a-cell)
        cfg = TrainConfig(mode="rewards-only", reward_states=states, max_steps=400, reward_redraw_after=200, batch_size=50,
                          lr=1e-2, patience=0)
        Trainer(rewarded, tmp_path / f"{states}.pt", seed=1, config=cfg, pretrained=path, progress=False).run()
        model, guide, ck = load_model_and_guide(tmp_path / f"{states}.pt")
        assert ck["train_config"]["reward_states"] == states
        found[states] = evaluate_model(model, guide, held, DiagnosticConfig(iwae_particles=0, k_steps=(1,)), seed=0)
    post, by_guide = found["posterior"], found["guide"]
    # the "open" reward peaks in the goal's window (the goal test's threshold) where the guide's does not
    assert post["goal_reward_peak"] > 0.5 > by_guide["goal_reward_peak"] + 0.2
    assert post["goal_reward_found"] and post["wall_penalties_found"] and post["reward_mae"] < by_guide["reward_mae"] - 0.02
    with pytest.raises(ValueError, match="reward_states must be"):
        TrainConfig(reward_states="exact")


def test_rewards_only_at_the_posterior_resumes_exactly(pretrained, tmp_path):
    # the paths in use (redrawn given the rewards every 3 steps here) travel in the checkpoint
    path, _ = pretrained
    rewarded = collect_random(30, seed=8, n_steps=40)
    cfg = TrainConfig(mode="rewards-only", batch_size=10, max_epochs=2, reward_redraw_steps=3, reward_redraw_after=0, patience=0, checkpoint_every=1)
    Trainer(rewarded, tmp_path / "a.pt", seed=2, config=cfg, pretrained=path, progress=False).run()
    Trainer(rewarded, tmp_path / "b.pt", seed=2, config=cfg, pretrained=path, progress=False).run(max_epochs=1)
    Trainer(rewarded, tmp_path / "b.pt", seed=2, config=cfg, progress=False, resume=True).run()
    a, b = (load_checkpoint(tmp_path / f"{n}.pt") for n in "ab")
    assert a["posterior_paths"]["step"] == b["posterior_paths"]["step"] == 3 * 2
    assert torch.equal(a["posterior_paths"]["train"], b["posterior_paths"]["train"])
    assert all(torch.equal(a["model_state"][k], b["model_state"][k]) for k in a["model_state"])


def test_the_first_redraw_waits_for_reward_redraw_after_steps(pretrained, tmp_path):
    path, _ = pretrained
    rewarded = collect_random(30, seed=8, n_steps=40)
    cfg = TrainConfig(mode="rewards-only", batch_size=10, max_epochs=4, reward_redraw_steps=3, reward_redraw_after=7, patience=0)
    tr = Trainer(rewarded, tmp_path / "m.pt", seed=2, config=cfg, pretrained=path, progress=False)
    first = tr.path_guide.paths.clone()
    tr.run(max_epochs=2)  # 6 steps: still the reward-free paths
    assert tr.paths_step == 0 and torch.equal(tr.path_guide.paths, first)
    tr.run(max_epochs=3)  # 9 steps: past 7, and 3 since the last draw
    assert tr.paths_step == 9 and not torch.equal(tr.path_guide.paths, first)
    with pytest.raises(ValueError, match="reward_redraw_after must be >= 0"):
        TrainConfig(reward_redraw_after=-1)


def test_a_compiled_elbo_fits_at_the_paths_redrawn_since_it_was_traced(pretrained, tmp_path):
    from pyro.infer import Trace_ELBO

    path, _ = pretrained
    saved = torch.load(path, weights_only=False)
    saved["guide_config"].update(move="learned", emission="learned", start_gradient="pathwise")  # JIT traces the guide's own move and message only
    path = tmp_path / "pre_learned.pt"
    torch.save(saved, path)
    rewarded = collect_random(30, seed=8, n_steps=40)
    # one path per episode, so that the guide draws nothing and the two losses can be compared exactly
    cfg = TrainConfig(mode="rewards-only", batch_size=10, max_epochs=4, reward_redraw_steps=3, reward_redraw_after=0, reward_paths=1, patience=0, elbo="jit")
    tr = Trainer(rewarded, tmp_path / "jit.pt", seed=2, config=cfg, pretrained=path, progress=False)
    tr.run(max_epochs=3)  # traced at the first step; the paths redrawn after each epoch of 3 steps
    assert tr.paths_step == 9
    index = torch.arange(10)
    args = (tr.obs[index], tr.act[index], index, torch.tensor(1.0), torch.tensor(1.0), tr.rew[index])
    plain = Trace_ELBO().loss(tr._model_fn, tr._guide_fn, *args, n_total=tr.act.shape[0])
    with tr._step_context():
        compiled = tr.svi.step(*args, n_total=tr.act.shape[0])  # the loss a training step takes
    assert compiled == pytest.approx(plain, rel=1e-5)


def test_rewards_only_refuses_a_start_that_is_not_a_reward_free_model_of_its_environment(pretrained, tmp_path, capsys):
    from delip_pyro.cli import main
    from delip_pyro.envs import DoorsConfig, layout
    from delip_pyro.errors import TrainingError

    path, _ = pretrained
    cfg = TrainConfig(mode="rewards-only", max_epochs=1, batch_size=10)
    other = collect_random(20, seed=1, n_steps=20, config=layout("second"))
    with pytest.raises(TrainingError, match=f"{path}: was pretrained on another environment \\(doors "):
        Trainer(other, tmp_path / "a.pt", seed=0, config=cfg, pretrained=path, progress=False)
    # a moved goal is the same environment with other rewards: accepted
    Trainer(collect_random(20, seed=1, n_steps=20, config=DoorsConfig(goal_door=1)), tmp_path / "b.pt", seed=0, config=cfg, pretrained=path, progress=False)
    # a Full-Env checkpoint's guide reads rewards
    full = tmp_path / "full.pt"
    Trainer(collect_random(20, seed=1, n_steps=20), full, seed=0, model_config=ModelConfig(hidden_dim=8), config=TrainConfig(max_epochs=1, batch_size=10),
            progress=False, init_config=InitConfig(method="random")).run()
    with pytest.raises(TrainingError, match=f"{full}: its guide reads rewards"):
        Trainer(collect_random(20, seed=1, n_steps=20), tmp_path / "c.pt", seed=0, config=cfg, pretrained=full, progress=False)
    # reward-free data for a Rewards-Only run: one error naming the file, before any work
    free = tmp_path / "free.npz"
    collect_random(20, seed=1, n_steps=20).without_rewards().save(free)
    assert main(["train", "--mode", "rewards-only", "--data", str(free), "--pretrained", str(path), "--seed", "0", "--out", str(tmp_path / "d.pt")]) == 2
    assert f"{free}: holds reward-free episodes; --mode rewards-only needs rewarded ones" in capsys.readouterr().err
    assert not (tmp_path / "d.pt").exists()
