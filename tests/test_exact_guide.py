"""The exact-posterior start of the guide: grid messages and paths, the smoother combiner, the bounded transition."""

import math
from dataclasses import replace

import pytest
import torch

from delip_pyro.data import collect_random, data_tensors
from delip_pyro.diagnostics.alignment import align
from delip_pyro.inference.guide import DelipGuide, GuideConfig
from delip_pyro.inference.init.exact_guide import GridPosterior, exact_log_likelihood, exact_log_likelihoods, fit_guide_to_posterior, latent_grid
from delip_pyro.inference.init.grid_hmm import backward_messages, forward, model_on_grid, move_matrices, sample_path_sets, sample_paths, smooth
from delip_pyro.inference.loading import build
from delip_pyro.inference.model import DelipModel, ModelConfig
from delip_pyro.testing import fit_reference_model


def _tiny_hmm(seed=0, B=3, T=7, G=25):
    gen = torch.Generator().manual_seed(seed)
    grid = torch.linspace(-3, 3, G, dtype=torch.float64)
    P = move_matrices(grid, [-0.5, 0.5, 0.0], 0.4)
    log_e = torch.randn(B, T, G, generator=gen, dtype=torch.float64)
    act = torch.randint(0, 3, (B, T), generator=gen)
    log_p0 = torch.log_softmax(-0.5 * grid**2, 0)
    return grid, log_p0, P, log_e, act


def test_backward_messages_times_the_prediction_are_the_smoothing_posteriors():
    grid, log_p0, P, log_e, act = _tiny_hmm()
    _, gamma = smooth(log_p0, P, log_e, act)
    _, alpha = forward(log_p0, P, log_e, act)
    msg = backward_messages(P, log_e, act)
    rest = backward_messages(P, log_e, act, include_step=False)  # the step's emission left out
    with_step = rest * torch.exp(log_e)
    assert torch.allclose(with_step / with_step.sum(-1, keepdim=True), msg, atol=1e-10)
    assert torch.allclose(rest[:, -1], torch.full_like(rest[:, -1], 1.0 / len(grid)))  # nothing after the last step
    after_first = backward_messages(P, log_e, act, include_first_step=False)  # left out at t = 1 alone
    assert torch.allclose(after_first[:, 0], rest[:, 0]) and torch.allclose(after_first[:, 1:], msg[:, 1:])
    first = torch.exp(log_p0) * msg[:, 0]
    assert torch.allclose(first / first.sum(-1, keepdim=True), gamma[:, 0], atol=1e-10)
    for t in range(1, act.shape[1]):
        pred = torch.einsum("bi,bij->bj", alpha[:, t - 1], P[act[:, t - 1]]) * msg[:, t]
        assert torch.allclose(pred / pred.sum(-1, keepdim=True), gamma[:, t], atol=1e-10)


def test_sampled_paths_follow_the_smoothing_marginals():
    grid, log_p0, P, log_e, act = _tiny_hmm(B=1)
    _, gamma = smooth(log_p0, P, log_e, act)
    _, alpha = forward(log_p0, P, log_e, act)
    n = 20000
    cells = sample_paths(alpha.expand(n, -1, -1), P, act.expand(n, -1), torch.Generator().manual_seed(1))
    freq = torch.stack([torch.bincount(cells[:, t], minlength=len(grid)) for t in range(act.shape[1])]).double() / n
    assert (freq - gamma[0]).abs().max() < 0.02


def test_path_sets_follow_the_joint_smoothing_posterior():
    grid, log_p0, P, log_e, act = _tiny_hmm(B=2)
    _, gamma = smooth(log_p0, P, log_e, act)
    _, alpha = forward(log_p0, P, log_e, act)
    n = 20000
    cells = sample_path_sets(alpha, P, act, n, torch.Generator().manual_seed(1))
    assert cells.shape == (2, n, act.shape[1])
    G = len(grid)
    for b in range(2):
        freq = torch.stack([torch.bincount(cells[b, :, t], minlength=G) for t in range(act.shape[1])]).double() / n
        assert (freq - gamma[b]).abs().max() < 0.02
        # consecutive steps jointly: p(s_t, s_t+1) = gamma_t+1(j) alpha_t(i) P(i, j) / sum_i alpha_t(i) P(i, j)
        t = 2
        back = alpha[b, t][:, None] * P[act[b, t]]
        joint = back / back.sum(0, keepdim=True) * gamma[b, t + 1][None, :]
        pairs = torch.bincount(cells[b, :, t] * G + cells[b, :, t + 1], minlength=G * G).double().view(G, G) / n
        assert (pairs - joint).abs().max() < 0.015
    again = sample_path_sets(alpha, P, act, n, torch.Generator().manual_seed(1))
    assert torch.equal(cells, again)  # a generator's seed, the same paths


def test_grid_emissions_are_the_gaussian_log_densities():
    data = collect_random(6, seed=0, n_steps=20)
    model = DelipModel(ModelConfig(hidden_dim=16))
    obs, act, rew = data_tensors(data)
    grid = latent_grid(model, 41)
    _, _, log_e = model_on_grid(model, grid, obs.double(), act, rew.double())
    g = grid[:, None].to(torch.float32)
    o_loc, o_scale = (v.double() for v in model.observation_params(g))
    expected = torch.distributions.Normal(o_loc, o_scale).log_prob(obs.double()[:, :, None, :]).sum(-1)
    r_loc, r_scale = model.reward_params(g.repeat(3, 1), torch.arange(3).repeat_interleave(41))
    r_loc, r_scale = r_loc.view(3, 41).double(), r_scale.view(3, 41).double()
    expected = expected + torch.distributions.Normal(r_loc[act], r_scale[act]).log_prob(rew.double()[..., None])
    assert torch.allclose(log_e, expected, rtol=1e-10, atol=1e-9)


def test_smoother_combiner_scores_all_steps_at_once_as_step_by_step():
    torch.manual_seed(0)
    _, guide = build(ModelConfig(latent_dim=2), GuideConfig(combiner="smoother"))
    obs, act, rew = torch.rand(4, 12, 3), torch.randint(0, 3, (4, 12)), torch.rand(4, 12)
    states = guide.sample_states(obs, act, rew)
    pre = guide._pre_activations(obs, act, rew)
    prev = torch.cat([guide.s0.expand(4, 1, -1), states[:, :-1]], 1)
    stepwise = sum(guide.step_distribution(pre[:, t], prev[:, t], start=t == 0, prev_action=act[:, t - 1] if t else None).log_prob(states[:, t])
                   for t in range(12))
    assert torch.allclose(guide.log_prob(states, obs, act, rew), stepwise, atol=1e-4)


def test_smoother_step_is_the_product_of_move_and_message():
    """One component: N(pred, s) times N(m, v) is N((v pred + s^2 m) / (s^2 + v), s^2 v / (s^2 + v))."""
    guide = DelipGuide(1, GuideConfig(combiner="smoother", n_components=1, move="learned"))
    with torch.no_grad():
        guide.out_move.weight.zero_(), guide.out_message.weight.zero_()
        guide.out_move.bias.copy_(torch.tensor([0.5, math.log(0.04)]))  # delta 0.5, sigma 0.2
        guide.out_message.bias.copy_(torch.tensor([0.0, 3.0 / guide.config.init_start_spread, math.log(0.09)]))  # m 3, v 0.09
    d = guide.step_distribution(torch.zeros(1, guide.config.combiner_hidden), torch.tensor([[2.0]]))
    pred, s2, m, v = 2.5, 0.04, 3.0, 0.09
    assert d.mean.item() == pytest.approx((v * pred + s2 * m) / (s2 + v), abs=1e-5)
    assert d.variance.item() == pytest.approx(s2 * v / (s2 + v), abs=1e-5)


def test_bounded_transition_holds_the_mean_in_its_box():
    model = DelipModel(ModelConfig(transition="bounded", init_action_offset=0.0))
    with torch.no_grad():
        model.transition.offset[:, 0] = torch.tensor([-1.0, 1.0, 0.0])
        model.transition.low.fill_(-2.0), model.transition.high.fill_(2.0)
    loc, _ = model.transition_params(torch.tensor([[1.5], [-1.5], [0.0]]), torch.tensor([1, 0, 1]))
    assert loc[:, 0].tolist() == [2.0, -2.0, 1.0]
    with torch.no_grad():
        model.transition.low.fill_(-30.0), model.transition.high.fill_(35.0)
    grid = latent_grid(model, 11)  # the exact grid covers the box, beyond the prior's +-4 sd (+-20)
    assert grid[0] < -30 and grid[-1] > 35


@pytest.mark.parametrize("move, fit_paths, emission, message, frame",
                         [("learned", True, "learned", "mixture", "absolute"), ("model", False, "learned", "mixture", "absolute"),
                          ("model", False, "model", "mixture", "absolute"), ("model", False, "first", "mixture", "absolute"),
                          ("model", False, "model", "knots", "absolute"), ("model", False, "first", "mixture", "reckoned")])
def test_exact_start_makes_the_guide_localise_on_a_known_model(move, fit_paths, emission, message, frame):
    """A known-good 1-D model; the smoother guide fitted to its exact posterior places held-out robots,
    with its own move (paths and messages), the model's (the messages alone), or the model's move and
    emission (the messages of the rest of the episode, as a mixture or on knots), or its emission at
    the first step alone, with the message in the absolute or the dead-reckoned frame."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread, as in training: the fit's result depends on the reduction order
    try:
        _fit_and_check_localisation(move, fit_paths, emission, message, frame)
    finally:
        torch.set_num_threads(threads)


def _fit_and_check_localisation(move, fit_paths, emission, message, frame):
    torch.manual_seed(0)
    data = collect_random(300, seed=0)
    model = DelipModel(ModelConfig(latent_dim=1))
    fit_reference_model(model, data, steps=400)
    obs, act, rew = data_tensors(data)
    guide = DelipGuide(1, GuideConfig(combiner="smoother", move=move, emission=emission, message=message, message_frame=frame), model.config)
    guide.bind_model(model)
    posterior = GridPosterior(model, obs, act, rew, points=161, include_step=emission != "model", include_first_step=emission == "learned")
    exact = exact_log_likelihood(model, obs[:50], act[:50], rew[:50], points=161)
    held = collect_random(100, seed=1)
    h_obs, h_act, h_rew = data_tensors(held)
    before = align(guide.sample_states(h_obs, h_act, h_rew, mean=True).numpy(), held.positions).r2
    losses = fit_guide_to_posterior(guide, posterior, obs, act, rew, steps=400, batch_size=50, lr=1e-2, fit_paths=fit_paths)
    after = align(guide.sample_states(h_obs, h_act, h_rew, mean=True).numpy(), held.positions).r2
    assert losses[-1] < losses[0]
    # measured with one thread: 0.80 with the first step's emission alone (from 0.54), 0.95 with the model's
    assert after > 0.75 and after > before + 0.2
    if emission == "learned":  # untrained, the guide is dead reckoning (with the model's emission, a filter)
        assert before < 0.5
    assert math.isfinite(exact) and exact > 0  # the task's signals are sharp: well above a flat model's


def test_each_episodes_exact_likelihood_does_not_depend_on_the_chunks():
    """exact_log_likelihoods: one value per episode, the same in chunks of 3 as one at a time, and
    their sum per step is exact_log_likelihood."""
    torch.manual_seed(0)
    data = collect_random(7, seed=2, n_steps=20)
    obs, act, rew = data_tensors(data)
    model = DelipModel(ModelConfig(latent_dim=1))
    chunked = exact_log_likelihoods(model, obs, act, rew, points=81, chunk=3)
    alone = torch.cat([exact_log_likelihoods(model, obs[i : i + 1], act[i : i + 1], rew[i : i + 1], points=81) for i in range(7)])
    assert chunked.shape == (7,) and torch.allclose(chunked, alone)
    assert float(chunked.sum()) / act.numel() == pytest.approx(exact_log_likelihood(model, obs, act, rew, points=81))


def test_the_messages_alone_train_only_the_message():
    """``fit_paths=False`` fits the smoother's message and leaves its move's parts as they were."""
    torch.manual_seed(0)
    data = collect_random(20, seed=0)
    obs, act, rew = data_tensors(data)
    model = DelipModel(ModelConfig(latent_dim=1))
    posterior = GridPosterior(model, obs, act, rew, points=41)
    guide = DelipGuide(1, GuideConfig(combiner="smoother"), model.config)
    move = [p.detach().clone() for p in (guide.s0, guide.start_log_scale, guide.out_move.weight)]
    message = guide.out_message.weight.detach().clone()
    fit_guide_to_posterior(guide, posterior, obs, act, rew, steps=3, batch_size=5, fit_paths=False)
    assert all(torch.equal(p, q) for p, q in zip(move, (guide.s0, guide.start_log_scale, guide.out_move.weight)))
    assert not torch.equal(message, guide.out_message.weight)
    with pytest.raises(ValueError, match="nothing to fit for the 'residual' combiner"):
        fit_guide_to_posterior(DelipGuide(1, GuideConfig(combiner="residual")), posterior, obs, act, rew, steps=1, fit_paths=False)


def test_the_pyro_guide_scores_its_draws_as_log_prob_does():
    from pyro import poutine

    torch.manual_seed(1)
    _, guide = build(ModelConfig(latent_dim=1), GuideConfig(combiner="smoother"))
    obs, act, rew = torch.rand(3, 9, 3), torch.randint(0, 3, (3, 9)), torch.rand(3, 9)
    tr = poutine.trace(guide.guide).get_trace(obs, act, rew, register=False)
    tr.compute_log_prob()
    from_sites = sum(tr.nodes[f"s_{t + 1}"]["log_prob"] for t in range(9))
    assert torch.allclose(tr.nodes["s_1"]["log_prob"], guide.start_distribution(obs, act, rew).log_prob(tr.nodes["s_1"]["value"]), atol=1e-5)
    assert torch.allclose(from_sites, guide.log_prob(tr.nodes["_RETURN"]["value"], obs, act, rew), atol=1e-4)


def test_the_models_move_makes_the_guide_step_the_models_transition_times_the_message():
    """move="model": with a vague message the step is the model's own transition, and the Pyro guide,
    ``log_prob`` and ``sample_states`` agree; an unbound guide says what it needs."""
    from pyro import poutine

    torch.manual_seed(2)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig(combiner="smoother", move="model"))
    with torch.no_grad():
        guide.out_message.weight.zero_(), guide.out_message.bias[-4:].fill_(guide.model_config.max_log_var + 4)
    s_prev, a_prev = torch.tensor([[1.0], [-2.0]]), torch.tensor([0, 2])
    d = guide.step_distribution(torch.zeros(2, guide.config.combiner_hidden), s_prev, prev_action=a_prev)
    loc, scale = model.transition_params(s_prev, a_prev)
    assert torch.allclose(d.mean, loc, atol=1e-3)
    assert torch.allclose(d.variance, scale**2, rtol=1e-2)
    obs, act, rew = torch.rand(3, 9, 3), torch.randint(0, 3, (3, 9)), torch.rand(3, 9)
    tr = poutine.trace(guide.guide).get_trace(obs, act, rew, register=False)
    tr.compute_log_prob()
    from_sites = sum(tr.nodes[f"s_{t + 1}"]["log_prob"] for t in range(9))
    assert torch.allclose(tr.nodes["s_1"]["log_prob"], guide.start_distribution(obs, act, rew).log_prob(tr.nodes["s_1"]["value"]), atol=1e-5)
    assert torch.allclose(from_sites, guide.log_prob(tr.nodes["_RETURN"]["value"], obs, act, rew), atol=1e-4)
    assert guide.sample_states(obs, act, rew).shape == (3, 9, 1)
    unbound = DelipGuide(1, GuideConfig(combiner="smoother", move="model"))
    with pytest.raises(RuntimeError, match="bind_model"):
        unbound.log_prob(torch.zeros(3, 9, 1), obs, act, rew)
    with pytest.raises(ValueError, match="move"):
        GuideConfig(move="guide")


def test_the_models_move_is_read_not_trained_by_the_guide():
    """move="model": the guide's loss leaves no gradient on the model's transition, but its draws stay
    reparameterised through the previous state."""
    torch.manual_seed(3)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig(combiner="smoother", move="model"))
    obs, act, rew = torch.rand(2, 6, 3), torch.randint(0, 3, (2, 6)), torch.rand(2, 6)
    states = torch.randn(2, 6, 1, requires_grad=True)
    guide.log_prob(states, obs, act, rew).sum().backward()
    assert all(p.grad is None for p in model.parameters())
    assert states.grad is not None and states.grad[:, :-1].abs().sum() > 0


def _tilted_step_against_the_product(model, guide, obs, act, rew, s_prev, g, log_message):
    """The guide's step ``q(s_5 | s_4 = s_prev)`` and, per episode, its density on the points ``g``
    beside the brute-force product of the model's transition, its emission of step 5 and
    ``exp(log_message)`` on ``g``, normalised: ``(d, [(q, target), ...])``."""
    d = guide.step_distribution(torch.zeros(2, guide.config.combiner_hidden), s_prev, prev_action=act[:, 3],
                                evidence=guide.evidence(guide.emission_maps(), obs, act, rew, 4))
    loc, scale = model.transition_params(s_prev, act[:, 3])
    o_loc, o_scale = model.observation_params(g[:, None])
    pairs = []
    for b in range(len(s_prev)):
        log_e = torch.distributions.Normal(o_loc, o_scale).log_prob(obs[b, 4]).sum(-1)
        r_loc, r_scale = model.reward_params(g[:, None], act[b, 4].expand(len(g)))
        log_e = log_e + torch.distributions.Normal(r_loc, r_scale).log_prob(rew[b, 4])
        log_p = torch.distributions.Normal(loc[b], scale[b]).log_prob(g) + log_e + log_message
        target = torch.exp(log_p - log_p.max())
        target = target / (target.sum() * float(g[1] - g[0]))
        pairs.append((d.log_prob(torch.stack([g, g], 1)[..., None])[:, b].exp(), target))
    return d, pairs


def test_the_models_emission_makes_the_step_the_models_move_times_its_emission():
    """emission="model": with a vague message, q(s_t | s_{t-1}) is the model's transition times its
    emission of the step, normalised; the Pyro guide, ``log_prob`` and ``sample_states`` agree."""
    from pyro import poutine

    torch.manual_seed(3)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig(emission="model", knot_spacing=0.02))
    with torch.no_grad():
        model.transition.log_var.fill_(math.log(0.3**2))
        guide.out_message.weight.zero_(), guide.out_message.bias[-4:].fill_(guide.model_config.max_log_var + 4)
    obs, act, rew = torch.rand(2, 9, 3), torch.randint(0, 3, (2, 9)), torch.rand(2, 9)
    g = torch.linspace(-5, 5, 20001)
    d, pairs = _tilted_step_against_the_product(model, guide, obs, act, rew, torch.tensor([[1.0], [-2.0]]), g, torch.zeros_like(g))
    for b, (q, target) in enumerate(pairs):
        assert torch.allclose(q.float(), target, atol=0.02 * float(target.max()))
        assert float(d.mean[b]) == pytest.approx(float((g * target).sum() * (g[1] - g[0])), abs=0.01)
    tr = poutine.trace(guide.guide).get_trace(obs, act, rew, register=False)
    tr.compute_log_prob()
    from_sites = sum(tr.nodes[f"s_{t + 1}"]["log_prob"] for t in range(9))
    assert torch.allclose(tr.nodes["s_1"]["log_prob"], guide.start_distribution(obs, act, rew).log_prob(tr.nodes["s_1"]["value"]), atol=1e-5)
    assert torch.allclose(from_sites, guide.log_prob(tr.nodes["_RETURN"]["value"], obs, act, rew), atol=1e-3)
    assert guide.sample_states(obs, act, rew, mean=True).shape == (2, 9, 1)


def test_the_models_emission_at_the_first_step_alone():
    """emission="first": with a vague message, q(s_1) is the model's prior times its emission of the
    first step, normalised; the steps after it are the move times the message, as with the learned
    emission; the Pyro guide and ``log_prob`` agree."""
    from pyro import poutine

    torch.manual_seed(4)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig(emission="first", knot_spacing=0.02))
    with torch.no_grad():
        guide.out_message.weight.zero_(), guide.out_message.bias[-4:].fill_(guide.model_config.max_log_var + 4)
    _, plain = build(ModelConfig(latent_dim=1), GuideConfig())  # the same networks, the learned emission
    plain.load_state_dict(guide.state_dict())
    plain.bind_model(model)
    obs, act, rew = torch.rand(2, 9, 3), torch.randint(0, 3, (2, 9)), torch.rand(2, 9)
    maps = guide.emission_maps()
    assert guide.evidence(maps, obs, act, rew, 3) is None and guide.evidence(maps, obs, act, rew, slice(1, None)) is None
    pre = torch.zeros(2, guide.config.combiner_hidden)
    d = guide.step_distribution(pre, guide.s0.expand(2, -1), start=True, evidence=guide.evidence(maps, obs, act, rew, 0))
    g = torch.linspace(-20, 20, 40001)
    loc, scale = model.prior_params()
    o_loc, o_scale = model.observation_params(g[:, None])
    for b in range(2):
        log_e = torch.distributions.Normal(o_loc, o_scale).log_prob(obs[b, 0]).sum(-1)
        r_loc, r_scale = model.reward_params(g[:, None], act[b, 0].expand(len(g)))
        log_p = torch.distributions.Normal(loc[0], scale[0]).log_prob(g) + log_e + torch.distributions.Normal(r_loc, r_scale).log_prob(rew[b, 0])
        target = torch.exp(log_p - log_p.max())
        target = target / (target.sum() * float(g[1] - g[0]))
        q = d.log_prob(torch.stack([g, g], 1)[..., None])[:, b].exp()
        assert torch.allclose(q.float(), target, atol=0.02 * float(target.max()))
    s_prev = torch.tensor([[1.0], [-2.0]])
    later, same = (gd.step_distribution(pre, s_prev, prev_action=act[:, 3]) for gd in (guide, plain))
    x = torch.tensor([[0.5], [-1.5]])
    assert torch.equal(later.log_prob(x), same.log_prob(x))
    tr = poutine.trace(guide.guide).get_trace(obs, act, rew, register=False)
    tr.compute_log_prob()
    assert type(tr.nodes["s_1"]["fn"]).__name__ == "TiltedNormal" and type(tr.nodes["s_2"]["fn"]).__name__ == "MixtureOfDiagNormals"
    from_sites = sum(tr.nodes[f"s_{t + 1}"]["log_prob"] for t in range(9))
    assert torch.allclose(tr.nodes["s_1"]["log_prob"], guide.start_distribution(obs, act, rew).log_prob(tr.nodes["s_1"]["value"]), atol=1e-5)
    assert torch.allclose(from_sites, guide.log_prob(tr.nodes["_RETURN"]["value"], obs, act, rew), atol=1e-3)


def test_the_automatic_emission_is_the_first_steps_for_a_1d_latent_with_the_models_move():
    """emission="auto" (the default) is made concrete when the guide is built, so that a checkpoint
    stores what was used: "first" for a 1-D latent with the model's move, else "learned"."""
    assert GuideConfig().emission == "auto"
    assert GuideConfig().resolved(1).emission == "first" and GuideConfig().resolved(2).emission == "learned"
    assert GuideConfig(move="learned").resolved(1).emission == "learned"
    assert GuideConfig(emission="model").resolved(1).emission == "model"
    assert DelipGuide(1, GuideConfig()).config.emission == "first" and DelipGuide(2, GuideConfig()).config.emission == "learned"


def test_the_models_emission_is_validated():
    for emission in ("model", "first"):
        with pytest.raises(ValueError, match="move='model'"):
            GuideConfig(emission=emission, move="learned")
        with pytest.raises(ValueError, match="1-D latent"):
            DelipGuide(2, GuideConfig(emission=emission))
    with pytest.raises(ValueError, match="emission must be"):
        GuideConfig(emission="exact")
    with pytest.raises(ValueError, match="knot_spacing must be > 0"):
        GuideConfig(emission="model", knot_spacing=0.0)
    with pytest.raises(ValueError, match="1-D latent"):
        DelipGuide(2, GuideConfig(emission="model"))
    with pytest.raises(RuntimeError, match="bind_model"):
        DelipGuide(1, GuideConfig(emission="model")).emission_maps()


def test_a_message_on_knots_is_linear_between_its_knots_and_a_density_when_normalised():
    """message="knots": the log-message is the head's value at each coarse knot, linear between
    knots, constant beyond them; normalised, it integrates to 1 over the knots' span."""
    guide = DelipGuide(1, GuideConfig(emission="model", message="knots", knot_half_width=4.0, message_spacing=0.5))
    assert guide.n_message_knots == 17 and guide.out_message.out_features == 17
    values = torch.randn(2, 3, 17, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    coarse = torch.linspace(-4, 4, 17, dtype=torch.float64)
    at = guide.log_message((values,), coarse)
    assert torch.allclose(at, values)
    mid = guide.log_message((values,), coarse[:-1] + 0.25)
    assert torch.allclose(mid, 0.5 * (values[..., :-1] + values[..., 1:]))
    assert torch.allclose(guide.log_message((values,), torch.tensor([-9.0, 9.0], dtype=torch.float64)), values[..., [0, -1]])
    per_point = guide.log_message((values,), coarse[None, None, [3, 3, 8]].expand(2, 3, 3))  # points per step
    assert torch.allclose(per_point, values[..., [3, 3, 8]])
    smooth = (-0.5 * coarse**2).expand(2, 3, 17)  # a log-density that varies slowly across a knot
    fine = torch.linspace(-4, 4, 8001, dtype=torch.float64)
    density = guide.log_message((smooth,), fine, normalised=True).exp()
    assert torch.allclose(density.sum(-1) * (fine[1] - fine[0]), torch.ones(2, 3, dtype=torch.float64), atol=2e-3)
    rough = guide.log_message((values,), fine, normalised=True).exp()  # exact for any values, not a Riemann sum
    assert torch.allclose(rough.sum(-1) * (fine[1] - fine[0]), torch.ones(2, 3, dtype=torch.float64), atol=2e-3)


def test_a_message_on_knots_tilts_the_models_move_and_emission():
    """message="knots": q(s_t | s_{t-1}) is the model's transition times its emission of the step
    times the message, normalised; the Pyro guide's sites and ``log_prob`` agree."""
    from pyro import poutine

    torch.manual_seed(5)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig(emission="model", message="knots", knot_spacing=0.02, message_spacing=0.5))
    coarse = torch.linspace(-24, 24, guide.n_message_knots)
    with torch.no_grad():
        model.transition.log_var.fill_(math.log(0.5**2))
        guide.out_message.weight.zero_(), guide.out_message.bias.copy_(-2.0 * (coarse - 1.0).abs())  # peaked at 1
    obs, act, rew = torch.rand(2, 9, 3), torch.randint(0, 3, (2, 9)), torch.rand(2, 9)
    g = torch.linspace(-6, 6, 24001)
    _, pairs = _tilted_step_against_the_product(model, guide, obs, act, rew, torch.tensor([[1.0], [-0.5]]), g, -2.0 * (g - 1.0).abs())
    for q, target in pairs:
        assert torch.allclose(q.float(), target, atol=0.02 * float(target.max()))
    tr = poutine.trace(guide.guide).get_trace(obs, act, rew, register=False)
    tr.compute_log_prob()
    from_sites = sum(tr.nodes[f"s_{t + 1}"]["log_prob"] for t in range(9))
    assert torch.allclose(tr.nodes["s_1"]["log_prob"], guide.start_distribution(obs, act, rew).log_prob(tr.nodes["s_1"]["value"]), atol=1e-5)
    assert torch.allclose(from_sites, guide.log_prob(tr.nodes["_RETURN"]["value"], obs, act, rew), atol=1e-3)


def test_a_message_on_knots_is_validated():
    with pytest.raises(ValueError, match="message='knots' needs emission='model'"):
        GuideConfig(message="knots")
    with pytest.raises(ValueError, match="message must be"):
        GuideConfig(message="grid")
    with pytest.raises(ValueError, match="message_spacing must be > 0"):
        GuideConfig(emission="model", message="knots", message_spacing=0.0)
    with pytest.raises(ValueError, match="message knots"):
        GuideConfig(emission="model", message="knots", message_spacing=1e-4)


def test_a_reckoned_message_is_offset_by_the_dead_reckoned_displacement():
    """message_frame "reckoned": c_t = sum_{k<t} w[a_k], and the message's means move by c_t."""
    torch.manual_seed(0)
    _, guide = build(ModelConfig(latent_dim=1), GuideConfig(message_frame="reckoned", move="learned"))
    with torch.no_grad():
        guide.reckon_moves.copy_(torch.tensor([[-1.0], [1.0], [0.25]]))
    act = torch.tensor([[1, 1, 0, 2, 1]])
    assert guide.reckoning(act)[0, :, 0].tolist() == [0.0, 1.0, 2.0, 1.0, 1.25]
    hid = torch.rand(1, 5, guide.config.combiner_hidden)
    c = guide.reckoning(act)
    (la, ma, va), (lb, mb, vb) = guide.message(hid), guide.message(hid, c)
    assert torch.equal(la, lb) and torch.equal(va, vb) and torch.allclose(mb - ma, c.unsqueeze(-2).expand_as(ma))
    assert DelipGuide(1, GuideConfig()).reckoning(act) is None  # the absolute frame has none
    # with the model's move, w is the model's action offsets, read and not trained
    model, bound = build(ModelConfig(latent_dim=1, transition="bounded"), GuideConfig(message_frame="reckoned", move="model"))
    with torch.no_grad():
        model.transition.offset.copy_(torch.tensor([[-1.5], [1.5], [0.0]]))
    c = bound.reckoning(act)
    assert c[0, :, 0].tolist() == [0.0, 1.5, 3.0, 1.5, 1.5] and not c.requires_grad


@pytest.mark.parametrize("emission", ["first", "model"])
def test_a_reckoned_guide_scores_its_draws_as_log_prob_does(emission):
    from pyro import poutine

    torch.manual_seed(2)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig(message_frame="reckoned", emission=emission))
    with torch.no_grad():
        model.transition.offset.copy_(torch.tensor([[-1.0], [1.0], [0.0]]))
    assert not hasattr(guide, "reckon_moves")  # it reckons by the model's offsets
    obs, act, rew = torch.rand(3, 9, 3), torch.randint(0, 3, (3, 9)), torch.rand(3, 9)
    tr = poutine.trace(guide.guide).get_trace(obs, act, rew, register=False)
    tr.compute_log_prob()
    from_sites = sum(tr.nodes[f"s_{t + 1}"]["log_prob"] for t in range(9))
    assert torch.allclose(tr.nodes["s_1"]["log_prob"], guide.start_distribution(obs, act, rew).log_prob(tr.nodes["s_1"]["value"]), atol=1e-5)
    assert torch.allclose(from_sites, guide.log_prob(tr.nodes["_RETURN"]["value"], obs, act, rew), atol=1e-4)
    with pytest.raises(ValueError, match="needs the step's shift"):
        guide.step_distribution(torch.zeros(1, guide.config.combiner_hidden), torch.zeros(1, 1), start=True,
                                evidence=guide.evidence(guide.emission_maps(), obs[:1], act[:1], rew[:1], 0))


def test_a_reckoned_message_is_validated():
    with pytest.raises(ValueError, match="message_frame must be"):
        GuideConfig(message_frame="relative")
    with pytest.raises(ValueError, match="message_frame='reckoned' needs the smoother combiner with the mixture message"):
        GuideConfig(message_frame="reckoned", combiner="residual")
    with pytest.raises(ValueError, match="message_frame='reckoned' needs the smoother combiner with the mixture message"):
        GuideConfig(message_frame="reckoned", emission="model", message="knots")


@pytest.mark.parametrize("emission, frame", [("first", "absolute"), ("learned", "absolute"), ("first", "reckoned")])
def test_a_first_step_message_of_its_own_scores_its_draws_as_log_prob_does(emission, frame):
    """start_components: q(s_1)'s message has its own head of that many components; the Pyro guide,
    log_prob and the teacher's cross-entropy all read it at t = 1 and the steps' head after."""
    from pyro import poutine

    torch.manual_seed(3)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig(start_components=7, emission=emission, message_frame=frame))
    obs, act, rew = torch.rand(3, 9, 3), torch.randint(0, 3, (3, 9)), torch.rand(3, 9)
    hid = torch.rand(3, guide.config.combiner_hidden)
    assert guide.message(hid, start=True)[0].shape == (3, 7) and guide.message(hid)[0].shape == (3, 4)
    tr = poutine.trace(guide.guide).get_trace(obs, act, rew, register=False)
    tr.compute_log_prob()
    from_sites = sum(tr.nodes[f"s_{t + 1}"]["log_prob"] for t in range(9))
    assert torch.allclose(tr.nodes["s_1"]["log_prob"], guide.start_distribution(obs, act, rew).log_prob(tr.nodes["s_1"]["value"]), atol=1e-5)
    assert torch.allclose(from_sites, guide.log_prob(tr.nodes["_RETURN"]["value"], obs, act, rew), atol=1e-4)
    # the start's head moves q(s_1) alone: log_prob changes by the first step's change only
    states = tr.nodes["_RETURN"]["value"]

    def first_step():
        return guide.start_distribution(obs, act, rew).log_prob(states[:, 0])

    before, first_before = guide.log_prob(states, obs, act, rew), first_step()
    with torch.no_grad():
        guide.out_message_start.bias[:7] += torch.arange(7.0)
    after, first_after = guide.log_prob(states, obs, act, rew), first_step()
    assert not torch.allclose(first_before, first_after, atol=1e-3)
    assert torch.allclose(after - before, first_after - first_before, atol=1e-4)
    # the teacher's cross-entropy: the first step by the start's head, the rest by the steps'
    points, weights = torch.linspace(-3, 3, 11), torch.softmax(torch.rand(3, 9, 11), -1)
    ce = guide.message_cross_entropy(obs, act, rew, points, weights)
    hid_all = torch.tanh(guide._pre_activations(obs, act, rew))
    shift = guide.reckoning(act)
    for t, start in ((0, True), (5, False)):
        m = guide.message(hid_all[:, t], None if shift is None else shift[:, t], start)
        expect = -(weights[:, t] * guide.log_message(m, points, normalised=True)).sum(-1)
        assert torch.allclose(ce[:, t], expect, atol=1e-5)


def test_a_first_step_message_of_its_own_is_validated_and_off_by_default():
    assert not hasattr(DelipGuide(1, GuideConfig()), "out_message_start")
    with pytest.raises(ValueError, match="start_components must be >= 1"):
        GuideConfig(start_components=0)
    with pytest.raises(ValueError, match="start_components needs the smoother combiner with the mixture message"):
        GuideConfig(start_components=8, combiner="residual")
    with pytest.raises(ValueError, match="start_components needs the smoother combiner with the mixture message"):
        GuideConfig(start_components=8, emission="model", message="knots")


def test_the_start_by_regions_scores_where_its_draws_land_and_trains():
    """start_gradient regions: the guide's q(s_1) site carries a score function (its region's log
    mass, 0 where q(s_1) has one mode), Trace_ELBO backpropagates through it, and the draws'
    density is the pathwise guide's."""
    import pyro
    from pyro import poutine
    from pyro.infer import Trace_ELBO

    torch.manual_seed(5)
    obs, act, rew = torch.rand(4, 9, 3), torch.randint(0, 3, (4, 9)), torch.rand(4, 9)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig(start_gradient="regions"))
    with torch.no_grad():  # a two-mode message: components at -8 and +8
        guide.out_message.bias[4:8] = torch.tensor([-8.0, -8.0, 8.0, 8.0]) / guide.config.init_start_spread
        guide.out_message.bias[8:12] = -2.0
    tr = poutine.trace(guide.guide).get_trace(obs, act, rew, register=False)
    fn = tr.nodes["s_1"]["fn"]
    assert fn.regions and not tr.nodes["s_2"]["fn"].__dict__.get("regions", False)
    parts = fn.score_parts(tr.nodes["s_1"]["value"])
    assert parts.score_function.shape == (4,) and bool((parts.score_function < 0).all())  # each draw in one of two modes
    assert torch.allclose(parts.log_prob, fn.log_prob(tr.nodes["s_1"]["value"]))
    pyro.clear_param_store()
    loss = Trace_ELBO().differentiable_loss(model.model, guide.guide, obs, act, rew)
    loss.backward()
    assert torch.isfinite(guide.out_message.weight.grad).all() and float(guide.out_message.weight.grad.abs().sum()) > 0


def test_the_start_by_regions_is_validated():
    assert GuideConfig().start_gradient == "auto"
    with pytest.raises(ValueError, match="start_gradient must be 'auto', 'pathwise' or 'regions'"):
        GuideConfig(start_gradient="score")
    auto = GuideConfig(start_gradient="auto")  # regions only where q(s_1) holds the model's emission
    assert (auto.resolved(1).start_gradient, auto.resolved(2).start_gradient) == ("regions", "pathwise")
    assert replace(auto, emission="learned").resolved(1).start_gradient == "pathwise"
    assert replace(auto, move="learned").resolved(1).start_gradient == "pathwise"
    assert DelipGuide(1, auto).config.start_gradient == "regions"  # a checkpoint stores what was used
    saved = {k: v for k, v in auto.resolved(1).to_dict().items() if k != "start_gradient"}
    assert GuideConfig.from_saved(saved).start_gradient == "pathwise"  # checkpoints that predate the field
    with pytest.raises(ValueError, match="start_gradient='regions' needs q\\(s_1\\) to hold the model's emission"):
        GuideConfig(start_gradient="regions", emission="learned")
    with pytest.raises(ValueError, match="start_gradient regions splits a 1-D q\\(s_1\\)"):
        GuideConfig(start_gradient="regions").resolved(2)


def test_the_likelihood_input_is_where_the_models_maps_place_each_step():
    """likelihood_input P: a [B, T, P] profile in [-1, 0] with its top at 0. With the task's own model,
    an opening at a door that earns nothing is evidence against the goal's door (6) and not against
    the other doors; the guide traces with the input."""
    data = collect_random(200, seed=0, n_steps=30)
    torch.manual_seed(0)  # the reference fit's reward map at the goal depends on the networks' initial draw
    model, guide = build(ModelConfig(latent_dim=1, hidden_dim=32), GuideConfig(likelihood_input=97))
    fit_reference_model(model, data)
    points = torch.linspace(-guide.config.knot_half_width, guide.config.knot_half_width, 97)
    obs, act, rew = torch.tensor([[[0.0, 0.0, 1.0]]]), torch.tensor([[2]]), torch.zeros(1, 1)  # at a door, open, unpaid
    prof = guide.likelihood_profile(obs, act, rew)[0, 0]
    assert prof.shape == (97,) and float(prof.max()) == 0.0 and float(prof.min()) >= -1
    at = {d: float(prof[torch.argmin((points - d).abs())]) for d in (-12.0, -6.0, 6.0, 12.0, 0.0)}
    assert at[6.0] < -0.3 and at[0.0] < -0.5 and min(at[-12.0], at[-6.0], at[12.0]) > -0.2  # 6 nats and more against
    assert guide.rnn.input_size == 3 + 3 + 1 + 97
    obs, act, rew = data_tensors(collect_random(2, seed=1, n_steps=6))
    states = guide.sample_states(obs, act, rew, mean=True)
    assert states.shape == (2, 6, 1) and torch.isfinite(states).all()


def test_the_likelihood_input_is_validated_and_off_by_default():
    assert DelipGuide(1, GuideConfig()).rnn.input_size == 3 + 3 + 1
    with pytest.raises(ValueError, match="likelihood_input must be 0"):
        GuideConfig(likelihood_input=1)
    with pytest.raises(ValueError, match="likelihood_input needs a 1-D latent"):
        DelipGuide(2, GuideConfig(likelihood_input=9), ModelConfig(latent_dim=2))
    unbound = DelipGuide(1, GuideConfig(likelihood_input=9, emission="learned", move="learned"))
    with pytest.raises(RuntimeError, match="call bind_model"):
        unbound.likelihood_profile(torch.rand(1, 2, 3), torch.zeros(1, 2, dtype=torch.long), torch.zeros(1, 2))
