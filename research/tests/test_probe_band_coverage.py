"""The band-coverage probe (research/probe_band_coverage.py): a slow check, run by `make test-slow`."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from probe_band_coverage import coverages, main, set_motion_sd, task_model_inference_data  # noqa: E402

from delip_pyro.data import collect_random  # noqa: E402
from delip_pyro.envs import DoorsConfig  # noqa: E402
from delip_pyro.inference.guide import GuideConfig  # noqa: E402
from delip_pyro.inference.loading import build  # noqa: E402
from delip_pyro.inference.model import ModelConfig  # noqa: E402
from delip_pyro.posterior import band_coverage  # noqa: E402
from delip_pyro.testing import fit_reference_model  # noqa: E402

pytestmark = pytest.mark.slow


def test_the_task_models_own_band_is_calibrated():
    held = collect_random(40, seed=3)
    cover = band_coverage(task_model_inference_data(held, DoorsConfig(), n_draws=100, points=481, seed=0), 0.9)
    assert 0.8 <= cover["coverage"] <= 0.97, cover
    assert cover["median_error_of_mean"] < 0.3


def test_a_known_good_models_exact_band_covers_and_its_motion_noise_reads_in_position_units():
    torch.manual_seed(0)
    model, guide = build(ModelConfig(latent_dim=1, hidden_dim=32, transition="bounded"), GuideConfig())
    fit_reference_model(model, collect_random(300, seed=0))
    row = coverages(model, guide, collect_random(20, seed=7), DoorsConfig(), 0.9, n_draws=50, points=481, seed=0)
    assert row["motion_sd_in_position"][:2] == pytest.approx([0.1, 0.1], abs=0.01)  # latent = position
    assert 0.5 <= row["exact"]["coverage"] <= 1.0, row
    assert set(row["guide"]) == set(row["exact"]) == set(row["task_model"])
    held = collect_random(20, seed=7)
    set_motion_sd(model, held, 0.2, points=481, seed=0)
    wider = coverages(model, guide, held, DoorsConfig(), 0.9, n_draws=50, points=481, seed=0)
    assert wider["motion_sd_in_position"][:2] == pytest.approx([0.2, 0.2], abs=0.01)
    assert wider["exact"]["median_width"] > row["exact"]["median_width"]


def test_a_bad_band_probability_is_refused_before_any_work(capsys):
    with pytest.raises(SystemExit):
        main(["missing.pt:0", "--hdi-prob", "1.5"])
    assert "--hdi-prob must be in (0, 1)" in capsys.readouterr().err
