"""Any task's sizes: the model, the guide and the learned simulator take the numbers of signals and
actions from the data, so a made-up task with 5 signals and 4 actions trains, loads and plans."""

import numpy as np
import pytest
import torch

from delip_pyro.checkpoint import load_checkpoint, save_checkpoint
from delip_pyro.cli import main
from delip_pyro.data import TrajectoryDataset, collect_random
from delip_pyro.errors import TrainingError
from delip_pyro.inference.init.start import InitConfig
from delip_pyro.inference.loading import load_model, load_model_and_guide
from delip_pyro.inference.model import DelipModel, ModelConfig
from delip_pyro.inference.training import TrainConfig, Trainer
from delip_pyro.planning.agents import DELIPAgent
from delip_pyro.planning.filtering import FilterConfig
from delip_pyro.planning.pomcp import POMCPConfig


def five_signal_task(n: int = 40, T: int = 15, seed: int = 0) -> TrajectoryDataset:
    """A made-up task: a position moved by 4 actions (-1, +1, 0, +2), 5 noisy signals saying which
    fifth of [-10, 10] it is in, and a reward for action 3 in the last fifth."""
    rng = np.random.default_rng(seed)
    acts = rng.integers(0, 4, size=(n, T))
    moves = np.array([-1.0, 1.0, 0.0, 2.0])
    steps = np.concatenate([np.zeros((n, 1)), np.cumsum(moves[acts[:, :-1]], axis=1)], axis=1)
    pos = rng.uniform(-8, 8, size=(n, 1)) + steps
    cell = np.clip(((pos + 10) / 4).astype(int), 0, 4)
    obs = np.eye(5)[cell] + 0.1 * rng.standard_normal((n, T, 5))
    rew = np.where((acts == 3) & (cell == 4), 1.0, 0.0)
    meta = {"obs_dim": 5, "n_actions": 4, "seed": seed, "policy": "uniform_random"}
    return TrajectoryDataset(obs.astype(np.float32), acts, rew.astype(np.float32), pos.astype(np.float32), meta)


def test_the_dataset_holds_its_sizes_and_checks_its_actions(tmp_path):
    data = five_signal_task()
    loaded = TrajectoryDataset.load(data.save(tmp_path / "d.npz"))
    assert (loaded.obs_dim, loaded.n_actions) == (5, 4) and len(loaded.summary()["action_fractions"]) == 4
    assert (collect_random(2, seed=0).obs_dim, collect_random(2, seed=0).n_actions) == (3, 3)  # the doors task's
    with pytest.raises(ValueError, match=r"actions must lie in 0..2"):
        TrajectoryDataset(data.observations, data.actions, data.rewards, data.positions, {"obs_dim": 5})


def test_a_task_with_five_signals_and_four_actions_trains_and_plans(tmp_path):
    five_signal_task().save(tmp_path / "d.npz")
    ckpt = tmp_path / "m.pt"
    assert main(["train", "--data", str(tmp_path / "d.npz"), "--seed", "0", "--out", str(ckpt), "--init-method", "random",
                 "--max-steps", "6", "--batch-size", "10", "--eval-episodes", "5", "--no-progress"]) == 0
    model = load_model(ckpt)
    assert (model.config.obs_dim, model.config.n_actions) == (5, 4)
    assert model.observation_params(torch.zeros(2, model.latent_dim))[0].shape == (2, 5)
    _, guide, ck = load_model_and_guide(ckpt)
    assert guide.rnn.input_size == 5 + 4 + 1 and ck["step"] >= 6
    agent = DELIPAgent(model, POMCPConfig(simulations=40, max_depth=5), FilterConfig(n_particles=50), seed=0)
    assert agent.simulator.n_actions == 4 and agent.simulator.compiled() is not None
    data = five_signal_task(n=1, seed=1)
    agent.reset(data.observations[0, 0].astype(np.float64), np.random.default_rng(0))
    for t in range(3):
        a = agent.act()
        assert 0 <= a < 4 and agent.last_search.visits.shape == (4,) and agent.last_search.visits.sum() > 0
        agent.observe(a, data.observations[0, t + 1].astype(np.float64), 0.0)


def test_the_data_set_the_sizes_and_a_mismatch_is_refused(tmp_path):
    data = five_signal_task()
    cfg = TrainConfig(max_epochs=1, batch_size=10, eval_episodes=5)
    tr = Trainer(data, tmp_path / "m.pt", seed=0, model_config=ModelConfig(hidden_dim=8), config=cfg, progress=False,
                 init_config=InitConfig(method="random"))
    assert (tr.model_config.obs_dim, tr.model_config.n_actions, tr.model_config.hidden_dim) == (5, 4, 8)
    tr.run()
    with pytest.raises(TrainingError, match="5 signals and 4 actions, the data of one with 3 and 3"):
        Trainer(collect_random(20, seed=0, n_steps=5), tmp_path / "ro.pt", seed=0, pretrained=tmp_path / "m.pt",
                config=TrainConfig(mode="rewards-only"), progress=False)


def test_a_checkpoint_without_the_sizes_is_of_the_doors_task(tmp_path):
    model = DelipModel(ModelConfig())
    saved = {k: v for k, v in model.config.to_dict().items() if k not in ("obs_dim", "n_actions")}
    save_checkpoint(tmp_path / "old.pt", "delip-model", {"model_config": saved, "model_state": model.state_dict()})
    assert "obs_dim" not in load_checkpoint(tmp_path / "old.pt")["model_config"]
    loaded = load_model(tmp_path / "old.pt")
    assert (loaded.config.obs_dim, loaded.config.n_actions) == (3, 3)
    assert torch.equal(loaded.observation_params(torch.ones(2, 1))[0], model.observation_params(torch.ones(2, 1))[0])
