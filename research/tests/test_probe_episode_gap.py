"""The episode-gap probe's exact likelihood (research/probe_episode_gap.py): a slow check, run by `make test-slow`."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from probe_episode_gap import exact_per_episode  # noqa: E402

from delip_pyro.data import collect_random, data_tensors  # noqa: E402
from delip_pyro.inference.init.exact_guide import exact_log_likelihood  # noqa: E402
from delip_pyro.inference.model import DelipModel, ModelConfig  # noqa: E402

pytestmark = pytest.mark.slow


def test_the_episodes_exact_likelihoods_sum_to_the_diagnostics():
    """Per episode, in chunks, the same total as the diagnostic's exact log-likelihood per step."""
    torch.manual_seed(0)
    data = collect_random(7, seed=2)
    model = DelipModel(ModelConfig(latent_dim=1))
    per_episode = exact_per_episode(model, data, points=81, chunk=3)
    obs, act, rew = data_tensors(data)
    assert per_episode.shape == (7,)
    assert per_episode.sum() / act.numel() == pytest.approx(exact_log_likelihood(model, obs, act, rew, points=81), rel=1e-6)
