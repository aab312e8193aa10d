"""The DRQN baseline: network and inputs, the TD loss, learning, pretraining heads, checkpoints, CLI."""

import itertools
import json

import numpy as np
import pytest
import torch

from delip_pyro.baselines.drqn.agent import DRQNAgent, evaluate_batched
from delip_pyro.baselines.drqn.network import (
    AUX_HEADS,
    DRQNConfig,
    DRQNNetwork,
    auxiliary_rewards,
    build_inputs,
    td_loss,
)
from delip_pyro.baselines.drqn.train import pretrained_body, stage_data, train_stage
from delip_pyro.checkpoint import CheckpointError, save_checkpoint
from delip_pyro.cli import main as delip
from delip_pyro.data import TrajectoryDataset, collect_random
from delip_pyro.envs import LEFT, OPEN, RIGHT, SIGNAL_NAMES, DoorsConfig
from delip_pyro.errors import TrainingError

torch.set_num_threads(1)
FAST = dict(hidden=16, lstm_hidden=16, eval_every=10, checkpoint_every=10)


@pytest.fixture(scope="module")
def short_data():
    return collect_random(60, seed=3, n_steps=12)


# --- network and inputs ----------------------------------------------------------------------
def test_network_shapes_follow_the_paper():
    net = DRQNNetwork(input_dim=7, n_heads=3)
    q, (h, c) = net(torch.randn(4, 10, 7))
    assert q.shape == (4, 10, 3, 3)
    assert h.shape == c.shape == (1, 4, 50)
    widths = [m.out_features for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert widths == [50, 50, 50, 9]  # two input layers, one after the LSTM, the (3-head) output
    assert net.lstm.hidden_size == 50
    # the body is everything but the head
    body = {id(p) for p in net.body_parameters()}
    assert body.isdisjoint(id(p) for p in net.head.parameters())
    assert len(body) + len(list(net.head.parameters())) == len(list(net.parameters()))


def test_inputs_hold_the_observation_and_the_previous_action_and_reward():
    obs = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)
    acts = np.array([[2, 0, 1], [1, 1, 0]])
    rews = np.array([[1.0, -1.0, 0.0], [0.0, 0.5, 0.0]], dtype=np.float32)
    x = build_inputs(obs, acts, rews)
    assert x.shape == (2, 3, 7) and DRQNConfig().input_dim == 7
    assert torch.equal(x[..., :3], torch.as_tensor(obs))
    assert torch.equal(x[:, 0, 3:], torch.zeros(2, 4))  # nothing precedes the first step
    assert x[0, 1, 3:].tolist() == [0, 0, 1, 1.0]  # a_0 = open, r_0 = +1
    assert x[0, 2, 3:].tolist() == [1, 0, 0, -1.0]
    assert x[1, 2, 3:].tolist() == [0, 1, 0, 0.5]
    assert torch.equal(build_inputs(obs, acts, None)[..., 6], torch.zeros(2, 3))  # reward-free
    assert build_inputs(obs, acts, rews, prev_action_reward=False).shape == (2, 3, 3)
    assert DRQNConfig(prev_action_reward=False).input_dim == 3


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="gamma"):
        DRQNConfig(gamma=1.0)
    with pytest.raises(ValueError, match="batch_size"):
        DRQNConfig(batch_size=0)


# --- the TD loss -------------------------------------------------------------------------------
def test_td_target_uses_the_target_network_and_ends_the_episode():
    torch.manual_seed(0)
    B, T, H, A, gamma = 3, 5, 1, 3, 0.9
    q_on = torch.randn(B, T, H, A, requires_grad=True)
    q_tg = torch.randn(B, T, H, A)
    acts = torch.randint(0, A, (B, T))
    rews = torch.randn(B, T, H)
    loss = td_loss(q_on, q_tg, acts, rews, gamma, huber=False)
    taken = q_on.detach().gather(-1, acts[..., None, None]).squeeze(-1)
    y = rews.clone()
    y[:, :-1] += gamma * q_tg[:, 1:].max(-1).values  # the last step is terminal: y = r
    assert torch.allclose(loss, (0.5 * (taken - y) ** 2).mean(dim=(0, 1)).sum())
    loss.backward()
    # gradient at the last step is (Q - r) / (B T): no bootstrap there
    g_last = q_on.grad[torch.arange(B), -1, 0, acts[:, -1]]
    assert torch.allclose(g_last, (taken[:, -1, 0] - rews[:, -1, 0]) / (B * T))
    # the online network's values at t + 1 do not enter the (plain DQN) target
    q_on2 = q_on.detach().clone()
    q_on2[:, 1:] += 100.0 * (torch.arange(A) != acts[:, 1:, None, None]).float()  # untaken actions only
    assert torch.allclose(td_loss(q_on2, q_tg, acts, rews, gamma, huber=False), loss)
    # the target network's values at t = 0 are never used; those at t = T - 1 are
    q_tg2 = q_tg.clone()
    q_tg2[:, 0] += 50.0
    assert torch.allclose(td_loss(q_on, q_tg2, acts, rews, gamma, huber=False), loss)
    q_tg2[:, -1] += 50.0
    assert not torch.allclose(td_loss(q_on, q_tg2, acts, rews, gamma, huber=False), loss)


def test_double_dqn_picks_with_the_online_and_values_with_the_target_network():
    q_on = torch.zeros(1, 2, 1, 3)
    q_on[0, 1, 0] = torch.tensor([0.0, 5.0, 1.0])  # online prefers action 1 at t = 1
    q_tg = torch.zeros(1, 2, 1, 3)
    q_tg[0, 1, 0] = torch.tensor([9.0, 2.0, 3.0])  # target's own max is action 0
    acts = torch.zeros(1, 2, dtype=torch.long)
    rews = torch.zeros(1, 2, 1)
    # y_0 = 0.5 * 2 (double) or 0.5 * 9 (plain); Q_0 = 0; y_1 = 0 and Q_1(a=0) = 0
    assert td_loss(q_on, q_tg, acts, rews, 0.5, double_dqn=True, huber=False).item() == pytest.approx(0.5 * 1.0 / 2)
    assert td_loss(q_on, q_tg, acts, rews, 0.5, double_dqn=False, huber=False).item() == pytest.approx(0.5 * 4.5**2 / 2)
    # Huber: quadratic within 1, linear beyond
    assert td_loss(q_on, q_tg, acts, rews, 0.5, huber=True).item() == pytest.approx((4.5 - 0.5) / 2)


def test_aux_rewards_are_the_next_observed_signals_and_only_those_train_the_heads(short_data):
    assert AUX_HEADS == SIGNAL_NAMES == ("left", "right", "door")
    r = auxiliary_rewards(short_data.observations)
    assert torch.equal(r, torch.as_tensor(short_data.observations[:, 1:, :]))
    st = stage_data(short_data, "pretrain", DRQNConfig())
    assert torch.equal(st.rewards, r)
    assert torch.equal(st.inputs[..., 6], torch.zeros_like(st.inputs[..., 6]))  # pretraining sees no reward
    # head k's loss depends on signal k only
    torch.manual_seed(1)
    B, T = st.n, short_data.n_steps
    q_on, q_tg = torch.randn(B, T, 3, 3), torch.randn(B, T, 3, 3)
    base = td_loss(q_on, q_tg, st.actions, st.rewards, 0.9, huber=False)
    for k in range(3):
        shifted = st.rewards.clone()
        shifted[..., k] += 1.0
        per_head = [td_loss(q_on[..., h:h + 1, :], q_tg[..., h:h + 1, :], st.actions, shifted[..., h:h + 1], 0.9,
                            huber=False) for h in range(3)]
        assert torch.allclose(td_loss(q_on, q_tg, st.actions, shifted, 0.9, huber=False), sum(per_head))
        assert not torch.allclose(per_head[k], td_loss(q_on[..., k:k + 1, :], q_tg[..., k:k + 1, :], st.actions,
                                                       st.rewards[..., k:k + 1], 0.9, huber=False))
    assert base.item() > 0


# --- learning ----------------------------------------------------------------------------------
def _tiny_mdp(copies: int = 4) -> TrajectoryDataset:
    """Two steps; start A or B (told apart only at t = 0); then a common observation.

    t = 0: in A, action 0 pays 1; in B, action 1 pays 0.5. t = 1: "open" pays +1 after A, -1 after
    B. With gamma = 0.5 the Q-values are Q0(A) = [1.5, 0.5, 0.5], Q0(B) = [0, 0.5, 0],
    Q1(A) = [0, 0, 1], Q1(B) = [0, 0, -1]; the t = 1 values need the LSTM's memory of the start.
    """
    obs, acts, rews = [], [], []
    for start, a0, a1 in itertools.product((0, 1), range(3), range(3)):
        o0 = [1.0, 0.0, 0.0] if start == 0 else [0.0, 1.0, 0.0]
        r0 = (1.0 if a0 == 0 else 0.0) if start == 0 else (0.5 if a0 == 1 else 0.0)
        r1 = (1.0 if start == 0 else -1.0) if a1 == OPEN else 0.0
        obs.append([o0, [0.0, 0.0, 1.0]])
        acts.append([a0, a1])
        rews.append([r0, r1])
    obs = np.tile(np.array(obs, np.float32), (copies, 1, 1))
    acts = np.tile(np.array(acts, np.int64), (copies, 1))
    rews = np.tile(np.array(rews, np.float32), (copies, 1))
    return TrajectoryDataset(obs, acts, rews, np.zeros(rews.shape, np.float32), {"env": {}})


def test_q_values_converge_to_the_known_values_of_a_tiny_mdp():
    data = _tiny_mdp()
    cfg = DRQNConfig(hidden=32, lstm_hidden=32, gamma=0.5, learning_rate=3e-3, batch_size=64, max_epochs=1500,
                     target_update_every=50, huber=False, holdout_fraction=0.05, eval_every=500)
    net = train_stage(data, cfg, seed=0, progress=False).network
    uniq = data.subset(slice(0, 18))
    with torch.no_grad():
        q, _ = net(build_inputs(uniq.observations, uniq.actions, uniq.rewards))
    q = q[:, :, 0].numpy()
    start_a = np.arange(18) < 9
    expect0 = np.where(start_a[:, None], [1.5, 0.5, 0.5], [0.0, 0.5, 0.0])
    expect1 = np.where(start_a[:, None], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0])
    assert np.abs(q[:, 0] - expect0).max() < 0.1
    assert np.abs(q[:, 1] - expect1).max() < 0.1


def test_pretrained_heads_seek_their_own_signal():
    cfg_env = DoorsConfig(init_std=12.0)  # start near the walls often enough to see them
    data = collect_random(400, seed=5, config=cfg_env, n_steps=20)
    cfg = DRQNConfig(batch_size=100, max_epochs=300, gamma=0.5, eval_every=300, **{k: v for k, v in FAST.items()
                                                                                   if k != "eval_every"})
    net = train_stage(data, cfg, seed=0, stage="pretrain", progress=False).network
    assert net.n_heads == 3
    with torch.no_grad():
        q, _ = net(build_inputs(data.observations, data.actions, None))
    q = q.numpy()  # [N, T, head, action]
    pos = data.positions
    near_left, near_right = pos < -13.5, pos > 13.5
    at_door = np.abs(pos[..., None] - np.array(cfg_env.doors)).min(-1) < 0.6
    assert near_left.sum() > 50 and near_right.sum() > 50 and at_door.sum() > 50
    q_left, q_right, q_door = q[..., 0, :], q[..., 1, :], q[..., 2, :]
    assert (q_left[near_left][:, LEFT] > q_left[near_left][:, RIGHT]).mean() > 0.9
    assert (q_right[near_right][:, RIGHT] > q_right[near_right][:, LEFT]).mean() > 0.9
    door_best = q_door[at_door][:, OPEN] > q_door[at_door][:, [LEFT, RIGHT]].max(-1)
    assert door_best.mean() > 0.8


def test_rewards_only_starts_from_the_pretrained_body_and_can_freeze_it(short_data):
    cfg = DRQNConfig(max_epochs=5, batch_size=20, **FAST)
    pre = train_stage(short_data, cfg, seed=0, stage="pretrain", progress=False).network
    body = pre.body_state_dict()
    for freeze in (True, False):
        net = train_stage(short_data, DRQNConfig(max_epochs=5, batch_size=20, freeze_body=freeze, **FAST), seed=1,
                          init_body=body, progress=False).network
        assert net.n_heads == 1
        same = [torch.equal(net.state_dict()[k], v) for k, v in body.items()]
        assert all(same) if freeze else not any(same)


# --- checkpoints and resume --------------------------------------------------------------------
def test_checkpoint_round_trip_and_agent_matches_the_sequence_network(short_data, tmp_path):
    ckpt = tmp_path / "drqn.pt"
    cfg = DRQNConfig(max_epochs=20, batch_size=20, **FAST)
    res = train_stage(short_data, cfg, seed=1, out=ckpt, progress=False)
    assert res.finished and res.stop_reason == "max_epochs" and ckpt.exists()
    agent = DRQNAgent.from_checkpoint(ckpt)
    for p, p2 in zip(res.network.state_dict().values(), agent.network.state_dict().values()):
        assert torch.equal(p, p2)
    # step by step, with the LSTM state carried, the agent sees what the whole-sequence call sees
    ep = short_data.subset(slice(0, 1))
    with torch.no_grad():
        q_seq, _ = agent.network(build_inputs(ep.observations, ep.actions, ep.rewards))
    agent.reset(ep.observations[0, 0], np.random.default_rng(0))
    for t in range(ep.n_steps):
        assert np.allclose(agent.q_values(), q_seq[0, t, 0].numpy(), atol=1e-6)
        assert agent.act() == int(q_seq[0, t, 0].argmax())
        if t + 1 < ep.n_steps:
            agent.observe(int(ep.actions[0, t]), ep.observations[0, t + 1], float(ep.rewards[0, t]))


def test_resume_continues_exactly(short_data, tmp_path):
    cfg = DRQNConfig(max_epochs=30, batch_size=20, target_update_every=7, **FAST)
    straight = train_stage(short_data, cfg, seed=2, out=tmp_path / "a.pt", progress=False).network
    part = tmp_path / "b.pt"
    train_stage(short_data, DRQNConfig(max_epochs=13, batch_size=20, target_update_every=7, **FAST), seed=2,
                out=part, progress=False)
    resumed = train_stage(short_data, cfg, seed=2, out=part, resume=True, progress=False)
    assert resumed.epochs == 30
    for p, p2 in zip(straight.state_dict().values(), resumed.network.state_dict().values()):
        assert torch.equal(p, p2)
    with pytest.raises(TrainingError, match="seed"):
        train_stage(short_data, cfg, seed=3, out=part, resume=True, progress=False)
    with pytest.raises(TrainingError, match="gamma"):
        train_stage(short_data, DRQNConfig(max_epochs=40, gamma=0.5, batch_size=20, target_update_every=7, **FAST),
                    seed=2, out=part, resume=True, progress=False)


def test_early_stopping_and_time_limit_stop_the_run(short_data):
    res = train_stage(short_data, DRQNConfig(max_epochs=10_000, patience=1, batch_size=20, **FAST), seed=0,
                      progress=False)
    assert res.stop_reason == "early_stopping" and res.epochs < 10_000
    res = train_stage(short_data, DRQNConfig(max_epochs=10_000, time_limit_s=0.3, batch_size=20, **FAST), seed=0,
                      progress=False)
    assert res.stop_reason == "time_limit" and not res.finished and res.epochs < 10_000


def test_bad_checkpoints_give_clear_errors(short_data, tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="junk.pt.*not a readable"):
        DRQNAgent.from_checkpoint(junk)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        DRQNAgent.from_checkpoint(tmp_path / "missing.pt")
    other = tmp_path / "model.pt"
    save_checkpoint(other, "delip-model", {"x": 1})
    with pytest.raises(CheckpointError, match="'delip-model' checkpoint, expected 'drqn'"):
        DRQNAgent.from_checkpoint(other)
    pre = tmp_path / "pre.pt"
    cfg = DRQNConfig(max_epochs=5, batch_size=20, **FAST)
    train_stage(short_data, cfg, seed=0, stage="pretrain", out=pre, progress=False)
    with pytest.raises(CheckpointError, match="'pretrain' DRQN checkpoint"):
        DRQNAgent.from_checkpoint(pre)
    with pytest.raises(CheckpointError, match="expected a 'pretrain' one"):
        pretrained_body(_trained(short_data, tmp_path), cfg)
    # a run stopped by its time limit is usable; an interrupted one (periodic checkpoint) is not
    state = torch.load(pre, weights_only=False)
    save_checkpoint(tmp_path / "limited.pt", "drqn", dict(state, stop_reason="time_limit", finished=False))
    assert set(pretrained_body(tmp_path / "limited.pt", cfg)) == set(DRQNNetwork(7, 16, 16).body_state_dict())
    save_checkpoint(tmp_path / "cut.pt", "drqn", dict(state, stop_reason="", finished=False))
    with pytest.raises(CheckpointError, match="interrupted"):
        pretrained_body(tmp_path / "cut.pt", cfg)


def _trained(data, tmp_path):
    path = tmp_path / "reward.pt"
    train_stage(data, DRQNConfig(max_epochs=2, batch_size=20, **FAST), seed=0, out=path, progress=False)
    return path


# --- evaluation and the command line -----------------------------------------------------------
def test_batched_evaluation_meets_the_same_episodes_for_every_policy():
    torch.manual_seed(0)
    net = DRQNNetwork(7)
    greedy = evaluate_batched(net, 8, seed=4)
    rnd = evaluate_batched(None, 8, seed=4)
    assert greedy["mean_full_information_return"] == rnd["mean_full_information_return"]
    assert np.allclose(rnd["regrets"] + rnd["returns"], greedy["regrets"] + greedy["returns"])
    assert evaluate_batched(None, 8, seed=4)["mean_return"] == rnd["mean_return"]


def test_batched_evaluation_gives_the_evaluation_loops_numbers():
    from delip_pyro.evaluation import evaluate_agent
    from delip_pyro.planning.agents import RandomAgent

    torch.manual_seed(1)
    net = DRQNNetwork(7, hidden=16, lstm_hidden=16)
    with torch.no_grad():  # large weights: Q-values that react to the inputs, so the actions vary
        for p in net.parameters():
            p.normal_(0.0, 1.0)
    for agent, network in ((DRQNAgent(net), net), (RandomAgent(), None)):
        loop = evaluate_agent(agent, 6, 9, progress=False)
        fast = evaluate_batched(network, 6, 9)
        assert fast["returns"].tolist() == loop["returns"] and fast["regrets"].tolist() == loop["regrets"]
        counts = [r["action_counts"] for r in loop["per_episode"]]
        assert fast["action_counts"].tolist() == counts
        assert len({tuple(c) for c in counts}) > 1  # the episodes differ, so matching them means something


def test_cli_full_env_rewards_only_and_plan(tmp_path, capsys):
    data = collect_random(40, seed=0, n_steps=10)
    data.save(tmp_path / "small.npz")
    data.without_rewards().save(tmp_path / "free.npz")
    opts = ["--max-epochs", "6", "--batch-size", "16", "--hidden", "16", "--lstm-hidden", "16", "--no-progress"]
    out = tmp_path / "full.pt"
    assert delip(["drqn-train", "--data", str(tmp_path / "small.npz"), "--seed", "0", "--out", str(out), *opts]) == 0
    assert DRQNAgent.from_checkpoint(out).network.n_heads == 1
    before = out.read_bytes()
    assert delip(["drqn-train", "--data", str(tmp_path / "small.npz"), "--seed", "0", "--out", str(out), *opts]) == 2
    assert "already exists" in capsys.readouterr().err and out.read_bytes() == before
    # Rewards-Only in one go: pretrain on the reward-free data, then learn the reward
    ro = tmp_path / "ro.pt"
    assert delip(["drqn-train", "--data", str(tmp_path / "small.npz"), "--pretrain-data", str(tmp_path / "free.npz"),
                  "--seed", "0", "--out", str(ro), *opts]) == 0
    pre = tmp_path / "ro.pretrain.pt"
    assert pre.exists()
    # ... and from the pretraining checkpoint: the body starts pretrained
    ro2 = tmp_path / "ro2.pt"
    assert delip(["drqn-train", "--data", str(tmp_path / "small.npz"), "--pretrained", str(pre), "--seed", "0",
                  "--out", str(ro2), "--max-epochs", "0", *opts[2:]]) == 0
    body = torch.load(pre, weights_only=False)["online"]
    got = torch.load(ro2, weights_only=False)["online"]
    assert all(torch.equal(body[k], got[k]) for k in body if not k.startswith("head."))
    # a reward-free dataset alone means pretraining
    alone = tmp_path / "alone.pt"
    assert delip(["drqn-train", "--data", str(tmp_path / "free.npz"), "--seed", "0", "--out", str(alone), *opts]) == 0
    assert torch.load(alone, weights_only=False)["stage"] == "pretrain"
    # mismatched architecture is refused with a clear message
    assert delip(["drqn-train", "--data", str(tmp_path / "small.npz"), "--pretrained", str(pre), "--seed", "0",
                  "--out", str(tmp_path / "x.pt"), "--hidden", "8", "--max-epochs", "1", "--no-progress"]) == 2
    assert "hidden=16" in capsys.readouterr().err
    # the shared evaluation loop runs the agent through `delip plan --drqn`
    res = tmp_path / "plan.json"
    assert delip(["plan", "--drqn", str(out), "--episodes", "2", "--seed", "0", "--out", str(res), "--no-progress"]) == 0
    result = json.loads(res.read_text())
    assert result["method"] == "drqn" and result["episodes"] == 2
    assert {"mean_return", "stderr_return", "mean_regret", "seconds_per_step"} <= set(result)
