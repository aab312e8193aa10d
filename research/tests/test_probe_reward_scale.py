"""The reward-scale probe (research/probe_reward_scale.py): a slow check, run by `make test-slow`."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from probe_reward_scale import floored, posterior  # noqa: E402

from delip_pyro.data import collect_random, data_tensors  # noqa: E402
from delip_pyro.diagnostics.quality import exact_grid, exact_state_means  # noqa: E402
from delip_pyro.inference.guide import GuideConfig  # noqa: E402
from delip_pyro.inference.loading import build  # noqa: E402
from delip_pyro.inference.model import ModelConfig  # noqa: E402

pytestmark = pytest.mark.slow


def test_a_floor_raises_the_reward_sd_alone_and_zero_leaves_the_exact_posterior():
    torch.manual_seed(0)
    model, _ = build(ModelConfig(latent_dim=1), GuideConfig())
    s, a = torch.linspace(-10, 10, 7)[:, None], torch.tensor([0, 1, 2, 0, 1, 2, 0])
    loc, scale = model.reward_params(s, a)
    f_loc, f_scale = floored(model, 2.0)(s, a)
    assert torch.equal(f_loc, loc) and torch.allclose(f_scale, scale.clamp_min(2.0)) and bool((f_scale > scale).any())
    assert torch.equal(floored(model, 0.0)(s, a)[1], scale)
    obs, act, rew = data_tensors(collect_random(6, seed=1, n_steps=15))
    around = torch.zeros(1, 1)
    gamma, ll = posterior(model, exact_grid(model, around), obs, act, rew)
    means, want = exact_state_means(model, obs, act, rew, around)
    assert ll == pytest.approx(want, rel=1e-9)
    assert torch.allclose((gamma @ exact_grid(model, around)).float()[..., None], means)
