"""Random-policy data: collection, the .npz format and its validation, balanced mini-batches."""

import json
import time

import numpy as np
import pytest

from delip_pyro.data import (
    SCHEMA_VERSION,
    BalancedBatchSampler,
    DatasetError,
    TrajectoryDataset,
    collect_random,
    quantise_returns,
)
from delip_pyro.envs import DoorsConfig, DoorsPOMDP


@pytest.fixture(scope="module")
def small():
    return collect_random(50, seed=3)


def test_collection_shapes_dtypes_and_metadata(small):
    assert small.observations.shape == (50, 100, 3) and small.observations.dtype == np.float32
    assert small.actions.shape == (50, 100) and small.actions.dtype == np.int64
    assert small.rewards.shape == (50, 100) and small.positions.shape == (50, 100)
    meta = small.metadata
    assert meta["seed"] == 3 and meta["policy"] == "uniform_random"
    assert DoorsConfig.from_dict(meta["env"]) == DoorsConfig()
    assert "package_version" in meta


def test_collection_is_consistent_with_the_dynamics(small):
    p = DoorsPOMDP()
    # rewards are those of the action at the recorded position
    np.testing.assert_allclose(small.rewards, p.reward(small.positions, small.actions), atol=0)
    # observations are the signals at the recorded position plus noise of the right size
    resid = small.observations - p.signal_means(small.positions)
    assert abs(resid.std() - 0.1) < 0.01
    # opening never moves; moving moves by about one step (unless clipped)
    d = np.diff(small.positions, axis=1)
    a = small.actions[:, :-1]
    assert np.all(d[a == 2] == 0)
    inner = (np.abs(small.positions[:, :-1]) < 13.5)
    assert np.all(np.abs(np.abs(d[(a != 2) & inner]) - 1) < 0.6)


def test_random_policy_is_uniform():
    data = collect_random(2000, seed=0)
    frac = np.bincount(data.actions.ravel(), minlength=3) / data.actions.size
    np.testing.assert_allclose(frac, 1 / 3, atol=0.005)


def test_same_seed_same_data():
    a, b = collect_random(20, seed=9), collect_random(20, seed=9)
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.observations, collect_random(20, seed=10).observations)


def test_8000_episodes_in_well_under_a_minute():
    # a coarse guard against an accidental per-episode Python loop; the figure lives in `delip collect`
    t0 = time.perf_counter()
    data = collect_random(8000, seed=1)
    assert data.n_episodes == 8000
    assert time.perf_counter() - t0 < 30


def test_round_trip_is_exact(tmp_path, small):
    path = small.save(tmp_path / "d.npz")
    back = TrajectoryDataset.load(path)
    for name in ("observations", "actions", "rewards", "positions"):
        np.testing.assert_array_equal(getattr(back, name), getattr(small, name))
        assert getattr(back, name).dtype == getattr(small, name).dtype
    assert back.metadata["schema_version"] == SCHEMA_VERSION
    assert back.metadata["seed"] == small.metadata["seed"]


def test_reward_free_round_trip(tmp_path, small):
    path = small.without_rewards().save(tmp_path / "nr.npz")
    back = TrajectoryDataset.load(path)
    assert not back.has_rewards and back.rewards is None
    with pytest.raises(DatasetError, match="no rewards"):
        back.returns()


def test_save_refuses_to_overwrite_unless_asked(tmp_path, small):
    path = small.save(tmp_path / "d.npz")
    with pytest.raises(FileExistsError, match="already exists"):
        small.save(path)
    small.subset(slice(0, 5)).save(path, overwrite=True)
    assert TrajectoryDataset.load(path).n_episodes == 5


def test_interrupted_save_keeps_the_old_file(tmp_path, small, monkeypatch):
    path = small.save(tmp_path / "d.npz")
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(KeyboardInterrupt):
        small.subset(slice(0, 3)).save(path, overwrite=True)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]  # no temp file left behind


def _write_npz(path, **arrays):
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def _good_arrays(small, **changes):
    meta = dict(small.metadata, schema_version=SCHEMA_VERSION)
    arrays = {
        "observations": small.observations,
        "actions": small.actions,
        "rewards": small.rewards,
        "positions": small.positions,
        "metadata_json": np.array(json.dumps(meta)),
    }
    arrays.update(changes)
    return {k: v for k, v in arrays.items() if v is not None}


def test_bad_files_raise_one_clear_error(tmp_path, small):
    cases = {}
    (tmp_path / "text.npz").write_text("hello, not a dataset")
    cases["text.npz"] = "not a readable delip dataset"
    good = small.save(tmp_path / "good.npz")
    (tmp_path / "truncated.npz").write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    cases["truncated.npz"] = "not a readable delip dataset"
    _write_npz(tmp_path / "nometa.npz", x=np.zeros(3))
    cases["nometa.npz"] = "no metadata_json"
    _write_npz(tmp_path / "shape.npz", **_good_arrays(small, actions=small.actions[:, :-1]))
    cases["shape.npz"] = "actions must have shape"
    _write_npz(tmp_path / "obsdim.npz", **_good_arrays(small, observations=small.observations[..., :2]))
    cases["obsdim.npz"] = "observations must have shape"
    obs = small.observations.copy()
    obs[2, 7, 1] = np.nan
    _write_npz(tmp_path / "nan.npz", **_good_arrays(small, observations=obs))
    cases["nan.npz"] = "observations contain NaN"
    rew = small.rewards.copy()
    rew[0, 0] = np.inf
    _write_npz(tmp_path / "inf.npz", **_good_arrays(small, rewards=rew))
    cases["inf.npz"] = "rewards contain NaN or infinite"
    act = small.actions.copy()
    act[4, 9] = 3
    _write_npz(tmp_path / "action.npz", **_good_arrays(small, actions=act))
    cases["action.npz"] = "episode 4, step 9 holds 3"
    _write_npz(tmp_path / "negaction.npz", **_good_arrays(small, actions=-small.actions - 1))
    cases["negaction.npz"] = "actions must lie in 0..2"
    newer = dict(small.metadata, schema_version=SCHEMA_VERSION + 1)
    _write_npz(tmp_path / "newer.npz", **_good_arrays(small, metadata_json=np.array(json.dumps(newer))))
    cases["newer.npz"] = f"schema version {SCHEMA_VERSION + 1} is newer"
    _write_npz(tmp_path / "badjson.npz", **_good_arrays(small, metadata_json=np.array("{not json")))
    cases["badjson.npz"] = "not valid JSON"
    _write_npz(tmp_path / "missing.npz", **_good_arrays(small, positions=None))
    cases["missing.npz"] = "missing arrays ['positions']"
    cases["absent.npz"] = "no such dataset file"
    for name, fragment in cases.items():
        path = tmp_path / name
        before = path.read_bytes() if path.exists() else None
        with pytest.raises(DatasetError) as info:
            TrajectoryDataset.load(path)
        assert str(path) in str(info.value), name
        assert fragment in str(info.value), (name, str(info.value))
        assert (path.read_bytes() if path.exists() else None) == before  # nothing overwritten


def test_split_is_disjoint_and_complete(small):
    train, held = small.split(0.2, seed=0)
    assert train.n_episodes == 40 and held.n_episodes == 10
    both = np.concatenate([train.observations, held.observations])
    assert sorted(map(bytes, both)) == sorted(map(bytes, small.observations))


def test_quantise_returns_uniform_bins():
    r = np.array([-10, -6, -2, 0, 2, 6, 10], dtype=float)
    np.testing.assert_array_equal(quantise_returns(r, 5), [0, 1, 2, 2, 3, 4, 4])
    np.testing.assert_array_equal(quantise_returns(np.ones(4), 5), [0, 0, 0, 0])


def test_balanced_sampler_gives_equal_bin_counts_on_a_skewed_dataset():
    # 1000 episodes: 950 near zero return, a few in each tail
    rng = np.random.default_rng(0)
    returns = np.concatenate([rng.normal(0, 0.5, 950), np.full(20, -20.0), np.full(15, 20.0), np.full(10, -10.0), np.full(5, 10.0)])
    s = BalancedBatchSampler(returns, batch_size=100, n_bins=5, seed=1)
    assert all(b.size > 0 for b in s.bins)
    for _ in range(20):
        batch = s.sample()
        assert batch.size == 100
        np.testing.assert_array_equal(np.bincount(s.bin_of[batch], minlength=5), [20, 20, 20, 20, 20])
    assert len(s) == 10


def test_balanced_sampler_handles_empty_bins_and_odd_sizes():
    returns = np.array([0.0] * 50 + [10.0] * 50)  # bins 1..3 empty
    s = BalancedBatchSampler(returns, batch_size=7, n_bins=5, seed=0)
    assert s.nonempty == [0, 4]
    counts = [np.bincount(s.bin_of[s.sample()], minlength=5) for _ in range(50)]
    for c in counts:
        assert c.sum() == 7 and c[1:4].sum() == 0 and sorted([c[0], c[4]]) == [3, 4]


def test_balanced_sampler_draws_without_replacement_when_it_can():
    returns = np.repeat(np.arange(5.0), 40)
    s = BalancedBatchSampler(returns, batch_size=100, n_bins=5, seed=0)
    batch = s.sample()
    assert np.unique(batch).size == 100


def test_stratified_weights_make_the_balanced_batch_an_unbiased_estimate_of_the_data():
    rng = np.random.default_rng(0)
    returns = np.concatenate([rng.normal(0, 0.5, 950), np.full(20, -20.0), np.full(15, 20.0), np.full(10, -10.0), np.full(5, 10.0)])
    s = BalancedBatchSampler(returns, batch_size=100, n_bins=5, seed=1)
    value = np.abs(returns)  # any per-episode quantity: the balanced batch overweights the tails' large ones
    batches = [s.sample() for _ in range(400)]
    weighted = [np.mean(s.stratified_weights(b) * value[b]) for b in batches]
    plain = [np.mean(value[b]) for b in batches]
    assert np.mean(weighted) == pytest.approx(value.mean(), rel=0.02)
    assert np.mean(plain) > 5 * value.mean()
    w = s.stratified_weights(batches[0])
    assert w.mean() == pytest.approx(1.0) and w[s.bin_of[batches[0]] == 2].max() == pytest.approx(950 / 1000 / 0.2)
    np.testing.assert_allclose(BalancedBatchSampler(returns, 100, n_bins=1).stratified_weights(batches[0]), 1.0)


def test_balanced_sampler_state_round_trip():
    returns = np.random.default_rng(0).normal(size=300)
    s = BalancedBatchSampler(returns, batch_size=30, seed=4)
    s.sample()
    state = s.state_dict()
    a = s.sample()
    s.load_state_dict(state)
    np.testing.assert_array_equal(s.sample(), a)


def test_roll_out_follows_given_starts_and_actions():
    from delip_pyro.data import roll_out

    d = roll_out([0.0, 10.0], [[1] * 5, [2] * 5], seed=0)
    assert d.positions.shape == (2, 5) and d.metadata["policy"] == "given_actions"
    assert np.allclose(d.positions[0], np.arange(5), atol=0.5) and np.allclose(d.positions[1], 10.0)
    with pytest.raises(ValueError, match="x0 \\[n\\] and actions \\[n, T\\]"):
        roll_out([0.0], [[1] * 5, [2] * 5], seed=0)
