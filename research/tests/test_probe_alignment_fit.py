"""The alignment-fit probe (research/probe_alignment_fit.py): a slow check, run by `make test-slow`."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from probe_alignment_fit import latent_landmarks, read  # noqa: E402

from delip_pyro.data import collect_random  # noqa: E402
from delip_pyro.diagnostics.quality import DiagnosticConfig  # noqa: E402
from delip_pyro.envs import DoorsPOMDP  # noqa: E402
from delip_pyro.inference.guide import GuideConfig  # noqa: E402
from delip_pyro.inference.loading import build  # noqa: E402
from delip_pyro.inference.model import ModelConfig  # noqa: E402
from delip_pyro.testing import fit_reference_model  # noqa: E402

pytestmark = pytest.mark.slow


class _TrueSignals:
    """The task's own signals along a latent equal to position, in a box of [-15, 15]."""

    class transition:
        low, high = torch.tensor([-15.0]), torch.tensor([15.0])

    def observation_params(self, s):
        m = torch.as_tensor(DoorsPOMDP().signal_means(s[:, 0].numpy()), dtype=torch.float32)
        return m, torch.full_like(m, 0.1)


def test_the_landmarks_are_the_signals_regions_along_the_latent():
    left, right, doors = latent_landmarks(_TrueSignals())
    assert doors == pytest.approx([-12.0, -6.0, 6.0, 12.0], abs=0.02)
    assert len(left) == len(right) == 1 and left[0] < -14 and right[0] > 14  # a wall's region runs on past the box


def test_a_known_good_model_reads_alike_under_both_fits():
    data = collect_random(300, seed=0)
    model, guide = build(ModelConfig(latent_dim=1, hidden_dim=32, transition="bounded"), GuideConfig())
    fit_reference_model(model, data)
    out = read(model, guide, collect_random(60, seed=7), DiagnosticConfig(iwae_particles=0, guide_draws=0, k_steps=(1,)))
    assert out["mean"]["doors"] == out["median"]["doors"] >= 2 and out["mean"]["goal"] == out["median"]["goal"]
    for fit in ("mean", "median"):  # latent = position: the map is the identity
        assert out[fit]["position_slope"] == pytest.approx(1.0, abs=0.05), (fit, out[fit])
    assert np.isfinite(out["median"]["r2"]) and out["median"]["r2"] == out["mean"]["r2"]
