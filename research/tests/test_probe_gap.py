"""The gap probe's pieces (research/probe_gap.py): a slow check, run by `make test-slow`."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from probe_gap import _kl_on_points, interp_log  # noqa: E402

pytestmark = pytest.mark.slow


def test_kl_on_points_is_the_gaussians_kl():
    """KL(N(0.3, 0.2) || N(0, 0.25)) on a window of points, from unnormalised log-densities."""
    x = torch.linspace(-3, 3, 2001).expand(2, -1)
    logq = -0.5 * ((x - 0.3) / 0.2) ** 2 + 7.0  # any constant: the points normalise it
    logp = -0.5 * (x / 0.25) ** 2
    exact = torch.log(torch.tensor(0.25 / 0.2)) + (0.2**2 + 0.3**2) / (2 * 0.25**2) - 0.5
    assert torch.allclose(_kl_on_points(logq, logp, x), exact.expand(2), atol=1e-4)


def test_interp_log_is_linear_between_grid_points_and_flat_beyond():
    grid = torch.tensor([0.0, 1.0, 2.0])
    log_f = torch.tensor([[0.0, 2.0, -2.0]])
    x = torch.tensor([[0.5, 1.5, 5.0, -1.0]])
    assert interp_log(grid, log_f, x).tolist() == [[1.0, 0.0, -2.0, 0.0]]
