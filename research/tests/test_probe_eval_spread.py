"""The held-out spread probe (research/probe_eval_spread.py): a slow check, run by `make test-slow`."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from probe_eval_spread import main, set_seeds, summarise  # noqa: E402

from delip_pyro.diagnostics.quality import HELDOUT_SEED_OFFSET  # noqa: E402

pytestmark = pytest.mark.slow


def test_the_first_set_is_the_benchmarks_and_the_sets_differ_between_seeds():
    seeds = [set_seeds(s, 4) for s in range(5)]
    assert all(ss[0] == HELDOUT_SEED_OFFSET + s for s, ss in enumerate(seeds))
    flat = [d for ss in seeds for d in ss]
    assert len(set(flat)) == len(flat)


def test_the_summary_is_each_figures_mean_spread_and_range():
    rows = [{"guide_r2": r, "elbo_gap": g, "exact": 4.0, "doors": 4, "spurious": 0} for r, g in ((0.9, 0.5), (0.96, 0.7), (0.93, 0.6))]
    s = summarise(rows)
    assert s["guide_r2"] == {"mean": pytest.approx(0.93), "sd": pytest.approx(0.03), "min": 0.9, "max": 0.96}
    assert s["elbo_gap"]["sd"] == pytest.approx(0.1) and s["exact"]["sd"] == 0.0


def test_one_set_is_refused_before_any_work(capsys):
    with pytest.raises(SystemExit):
        main(["missing.pt:0", "--sets", "1"])
    assert "--sets must be >= 2" in capsys.readouterr().err
