"""The episode-gap probe's position errors (research/probe_episode_gap.py): a slow check, run by `make test-slow`."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from probe_episode_gap import position_errors, site_terms  # noqa: E402

from delip_pyro.data import collect_random, data_tensors  # noqa: E402
from delip_pyro.diagnostics.alignment import align  # noqa: E402
from delip_pyro.inference.guide import GuideConfig  # noqa: E402
from delip_pyro.inference.loading import build  # noqa: E402
from delip_pyro.inference.model import ModelConfig  # noqa: E402

pytestmark = pytest.mark.slow


def test_the_episodes_errors_give_the_diagnostics_r2_and_a_share_of_it():
    """Per episode, the guide's squared error averages to the alignment's R^2; the worst episodes'
    share lies in (0, 1] and is 1 when every episode is counted."""
    torch.manual_seed(0)
    data = collect_random(12, seed=2, n_steps=20)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig())
    obs, act, rew = data_tensors(data)
    want = align(guide.sample_states(obs, act, rew, mean=True).numpy(), data.positions).r2
    some, every = position_errors(model, guide, data, top=3), position_errors(model, guide, data, top=12)
    assert some["guide"]["r2"] == pytest.approx(want, abs=1e-6)
    assert 0 < some["guide"]["worst_3_share"] <= 1 and every["guide"]["worst_12_share"] == pytest.approx(1.0)
    assert len(some["exact"]["worst"]) == 3


def test_the_site_terms_sum_to_each_episodes_elbo():
    """Observations, rewards, transition and entropy add up to the mean log weight of the same draws."""
    from delip_pyro.posterior import _log_weights

    torch.manual_seed(0)
    data = collect_random(6, seed=3, n_steps=15)
    model, guide = build(ModelConfig(latent_dim=1), GuideConfig())
    obs, act, rew = data_tensors(data)
    parts = site_terms(model, guide, obs, act, rew, particles=3, seed=5)
    assert set(parts) == {"observations", "rewards", "transition", "entropy"}
    torch.manual_seed(5)
    with torch.no_grad():
        want = (_log_weights(model, guide, obs, act, rew, 3, True).mean(0) / 15).numpy()
    assert sum(parts.values()) == pytest.approx(want, rel=1e-5, abs=1e-4)
