"""Shapes and sites of the DELIP model and guide; the plain-torch and Pyro views agree."""

import math

import pyro
import pytest
import torch
from pyro import poutine

from delip_pyro.data import collect_random, data_tensors
from delip_pyro.inference.guide import GuideConfig
from delip_pyro.inference.loading import build
from delip_pyro.inference.model import ModelConfig


@pytest.fixture(scope="module")
def batch():
    return data_tensors(collect_random(6, seed=3, n_steps=12))


@pytest.mark.parametrize("D", [1, 3])
@pytest.mark.parametrize("combiner", ["residual", "full"])
def test_every_model_latent_is_in_the_guide_with_matching_shape(batch, D, combiner):
    obs, act, rew = batch
    model, guide = build(ModelConfig(latent_dim=D), GuideConfig(combiner=combiner))
    pyro.clear_param_store()
    g_tr = poutine.trace(guide.guide).get_trace(obs, act, rew)
    m_tr = poutine.trace(poutine.replay(model.model, trace=g_tr)).get_trace(obs, act, rew)
    latents = [n for n, s in m_tr.nodes.items() if s["type"] == "sample" and not s["is_observed"] and n != "trajectories"]
    assert latents == [f"s_{t + 1}" for t in range(12)]
    for name in latents:
        assert name in g_tr.nodes, name
        assert g_tr.nodes[name]["value"].shape == m_tr.nodes[name]["value"].shape == (6, D)
        assert m_tr.nodes[name]["fn"].event_shape == g_tr.nodes[name]["fn"].event_shape == (D,)
    assert m_tr.nodes["obs"]["value"].shape == (6, 12, 3)
    assert m_tr.nodes["reward"]["value"].shape == (6, 12)
    m_tr.compute_log_prob()
    g_tr.compute_log_prob()
    for tr in (m_tr, g_tr):
        assert all(math.isfinite(s["log_prob_sum"].item()) for n, s in tr.nodes.items() if n.startswith("s_") or n in ("obs", "reward"))


def test_reward_site_switches_off(batch):
    obs, act, _ = batch
    model, _ = build(ModelConfig(), GuideConfig())
    tr = poutine.trace(model.model).get_trace(obs, act, None)
    assert "reward" not in tr.nodes and "obs" in tr.nodes


@pytest.mark.parametrize("clamp_mode", ["fix", "floor"])
def test_plain_torch_view_equals_pyro_view_with_and_without_clamp(batch, clamp_mode):
    obs, act, rew = batch
    model, _ = build(ModelConfig(latent_dim=2, clamp_mode=clamp_mode, clamp_transition_log_var=-4.0), GuideConfig())
    with torch.no_grad():
        model.observation[-1].weight[3:] = 0.0
        model.observation[-1].bias[3:] = -5.0  # a variance well below the clamp
    for on in (True, False):
        model.set_variance_clamp(on)
        tr = poutine.trace(model.model).get_trace(obs, act, rew)
        s1, s2 = tr.nodes["s_1"]["value"], tr.nodes["s_2"]["value"]
        loc, scale = model.transition_params(s1, act[:, 0])
        fn = tr.nodes["s_2"]["fn"].base_dist
        assert torch.equal(fn.loc, loc) and torch.equal(fn.scale, scale)
        p_loc, p_scale = model.prior_params()
        assert torch.equal(tr.nodes["s_1"]["fn"].base_dist.loc, p_loc.expand(6, -1))
        o_loc, o_scale = model.observation_params(torch.stack([tr.nodes[f"s_{t + 1}"]["value"] for t in range(12)], 1).reshape(-1, 2))
        assert torch.allclose(tr.nodes["obs"]["fn"].base_dist.scale.reshape(-1, 3), o_scale, atol=1e-6)
        r_loc, r_scale = model.reward_params(s2, act[:, 1])
        assert torch.allclose(tr.nodes["reward"]["fn"].base_dist.loc[:, 1], r_loc, atol=1e-6)
        clamp_std = math.exp(-1.5)
        if on and clamp_mode == "fix":
            assert torch.allclose(o_scale, torch.full_like(o_scale, clamp_std)) and torch.allclose(scale, torch.full_like(scale, math.exp(-2.0)))
        elif on:
            assert (o_scale >= clamp_std - 1e-6).all()
        else:
            assert torch.allclose(o_scale, torch.full_like(o_scale, math.exp(-2.5)))


def test_plain_methods_shapes():
    model, _ = build(ModelConfig(latent_dim=2), GuideConfig())
    s, a = torch.randn(7, 2), torch.tensor([0, 1, 2, 0, 1, 2, 0])
    assert [x.shape for x in model.prior_params()] == [(2,), (2,)]
    assert [x.shape for x in model.transition_params(s, a)] == [(7, 2), (7, 2)]
    assert [x.shape for x in model.observation_params(s)] == [(7, 3), (7, 3)]
    assert [x.shape for x in model.reward_params(s, a)] == [(7,), (7,)]
    assert model.latent_dim == 2


def test_residual_guide_scores_replayed_values_exactly(batch):
    obs, act, rew = batch
    _, guide = build(ModelConfig(latent_dim=2), GuideConfig(combiner="residual"))
    tr = poutine.trace(guide.guide).get_trace(obs, act, rew)
    prev = guide.s0.expand(6, -1)
    for t in range(12):
        site = tr.nodes[f"s_{t + 1}"]
        cached = site["fn"].log_prob(site["value"])
        fresh = site["fn"].log_prob(site["value"].clone())  # not the cached tensor: scored from scratch
        assert torch.allclose(cached, fresh, atol=1e-5)
        assert torch.allclose(site["fn"]._inc.log_prob(site["value"] - prev), fresh, atol=1e-5)
        prev = site["value"]


def test_a_fitted_model_loads_and_runs_without_pyro(tmp_path):
    import subprocess
    import sys

    from delip_pyro.checkpoint import save_checkpoint
    from delip_pyro.inference.model import DelipModel

    m = DelipModel(ModelConfig(latent_dim=2))
    save_checkpoint(tmp_path / "m.pt", "delip-model", {"model_config": m.config.to_dict(), "model_state": m.state_dict()})
    code = (
        "import sys, torch; from delip_pyro.inference.loading import load_model; m = load_model(sys.argv[1]);"
        "loc, scale = m.transition_params(torch.zeros(3, 2), torch.tensor([0, 1, 2]));"
        "assert loc.shape == (3, 2) and not m.training; assert 'pyro' not in sys.modules, 'pyro was imported'"
    )
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "m.pt")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_clamp_can_leave_the_transition_free():
    model, guide = build(ModelConfig(latent_dim=1, clamp_transition=False), GuideConfig(clamp_guide=False))
    with torch.no_grad():
        model.transition.log_var.fill_(-6.0)
    model.set_variance_clamp(True)
    guide.set_variance_clamp(True)
    s, a = torch.zeros(3, 1), torch.tensor([0, 1, 2])
    assert torch.allclose(model.transition_params(s, a)[1], torch.full((3, 1), math.exp(-3.0)))
    assert torch.allclose(model.observation_params(s)[1], torch.full((3, 3), math.exp(-1.5)))
    assert guide.clamp_on.item() == 0.0


@pytest.mark.parametrize("combiner", ["residual", "full"])
def test_guide_log_prob_equals_the_traced_log_q(batch, combiner):
    obs, act, rew = batch
    _, guide = build(ModelConfig(latent_dim=2), GuideConfig(combiner=combiner))
    tr = poutine.trace(guide.guide).get_trace(obs, act, rew)
    tr.compute_log_prob()
    traced = sum(tr.nodes[f"s_{t + 1}"]["log_prob"] for t in range(12))
    states = torch.stack([tr.nodes[f"s_{t + 1}"]["value"] for t in range(12)], dim=1).detach()
    assert torch.allclose(guide.log_prob(states, obs, act, rew), traced, atol=1e-4)


def test_simulate_follows_the_transition_and_the_actions():
    model, _ = build(ModelConfig(latent_dim=1), GuideConfig())
    with torch.no_grad():
        model.transition.A.fill_(1.0)
        model.transition.offset.copy_(torch.tensor([[-1.0], [1.0], [0.0]]))
        model.transition.log_var.fill_(-12.0)  # below the bound: scale exp(-4.5)
        model.transition.low.fill_(-100.0)  # a box no walk from the prior's draws reaches (at +-20, 1.5 % of them did)
        model.transition.high.fill_(100.0)
    act = torch.tensor([[1] * 9 + [0], [0] * 5 + [2] * 5])
    s, o, r = model.simulate(act)
    assert s.shape == (2, 10, 1) and o.shape == (2, 10, 3) and r.shape == (2, 10)
    steps = torch.diff(s[..., 0], dim=1)
    expected = torch.tensor([[1.0] * 9, [-1.0] * 5 + [0.0] * 4])
    assert torch.allclose(steps, expected, atol=0.1)
    assert model.simulate(act, with_rewards=False)[2] is None


def test_transition_clamp_value_applies_to_the_transition_and_the_guide_steps_only(batch):
    obs, act, rew = batch
    model, guide = build(ModelConfig(latent_dim=1, clamp_transition_log_var=-5.0), GuideConfig(combiner="residual"))
    model.set_variance_clamp(True)
    guide.set_variance_clamp(True)
    s, a = torch.zeros(3, 1), torch.tensor([0, 1, 2])
    assert torch.allclose(model.transition_params(s, a)[1], torch.full((3, 1), math.exp(-2.5)))
    assert torch.allclose(model.observation_params(s)[1], torch.full((3, 3), math.exp(-1.5)))
    pre = sum(guide.features(obs, act, rew))
    inc = guide._increments(pre)
    assert torch.allclose(inc.scales[:, 1:], torch.tensor(math.exp(-2.5)))  # the steps
    assert torch.allclose(inc.scales[:, 0], torch.tensor(math.exp(-1.5)))  # the start


def test_likelihood_scale_weighs_the_observation_and_reward_sites(batch):
    obs, act, rew = batch
    model, _ = build(ModelConfig(latent_dim=1), GuideConfig())
    torch.manual_seed(0)
    full = poutine.trace(model.model).get_trace(obs, act, rew)
    half = poutine.trace(poutine.replay(model.model, trace=full)).get_trace(obs, act, rew, likelihood_scale=0.5)
    full.compute_log_prob()
    half.compute_log_prob()
    for site in ("obs", "reward"):
        assert torch.allclose(half.nodes[site]["log_prob_sum"], 0.5 * full.nodes[site]["log_prob_sum"])
    assert torch.equal(half.nodes["s_2"]["log_prob_sum"], full.nodes["s_2"]["log_prob_sum"])


def test_net_input_scale_and_checkpoints_from_before_it():
    model, _ = build(ModelConfig(latent_dim=1, net_input_scale=5.0), GuideConfig())
    raw, _ = build(ModelConfig(latent_dim=1, net_input_scale=1.0), GuideConfig())
    raw.load_state_dict(model.state_dict())
    s = torch.tensor([[10.0]])
    assert torch.equal(model.observation_params(s)[0], raw.observation_params(s / 5.0)[0])
    legacy = {k: v for k, v in ModelConfig().to_dict().items() if k != "net_input_scale"}
    assert ModelConfig.from_saved(legacy).net_input_scale == 1.0
    with pytest.raises(ValueError, match="net_input_scale"):
        ModelConfig(net_input_scale=0.0)


def test_reward_min_log_var_bounds_the_reward_scale_alone():
    model, _ = build(ModelConfig(latent_dim=1, reward_min_log_var=-4.0), GuideConfig())
    with torch.no_grad():  # every log-variance head far below both bounds
        model.reward[-1].bias[1] = -50.0
        model.observation[-1].bias[3:] = -50.0
        model.reward[-1].weight[1].zero_()
        model.observation[-1].weight[3:].zero_()
    s, a = torch.zeros(4, 1), torch.tensor([0, 1, 2, 0])
    assert torch.allclose(model.reward_params(s, a)[1], torch.full((4,), math.exp(-2.0)))
    assert torch.allclose(model.observation_params(s)[1], torch.full((4, 3), math.exp(-4.5)))  # min_log_var -9
    maps = model.emission_maps(s[:2])
    assert torch.allclose(maps[3], torch.full((3, 2), math.exp(-2.0), dtype=torch.float64))  # what the guide and grid read
    # by default the reward's sd stops at 0.1, the observations' noise; None gives min_log_var's 0.011
    default, _ = build(ModelConfig(latent_dim=1), GuideConfig())
    free, _ = build(ModelConfig(latent_dim=1, reward_min_log_var=None), GuideConfig())
    for m in (default, free):
        with torch.no_grad():
            m.reward[-1].bias[1] = -50.0
            m.reward[-1].weight[1].zero_()
    assert torch.allclose(default.reward_params(s, a)[1], torch.full((4,), 0.1), rtol=1e-3)
    assert torch.allclose(free.reward_params(s, a)[1], torch.full((4,), math.exp(-4.5)))
    legacy = {k: v for k, v in ModelConfig(reward_min_log_var=-4.0).to_dict().items() if k != "reward_min_log_var"}
    assert ModelConfig.from_saved(legacy).reward_min_log_var is None
    with pytest.raises(ValueError, match="reward_min_log_var"):
        ModelConfig(reward_min_log_var=-10.0)
