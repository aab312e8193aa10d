"""SVI training: the ELBO improves, checkpoints round-trip, resume is exact, NaN safety, Rewards-Only."""

import math

import pyro
import pytest
import torch

from delip_pyro.checkpoint import load_checkpoint
from delip_pyro.data import collect_random
from delip_pyro.errors import TrainingError
from delip_pyro.inference.guide import GuideConfig
from delip_pyro.inference.init.start import InitConfig
from delip_pyro.inference.loading import load_model, load_model_and_guide
from delip_pyro.inference.model import DelipModel, ModelConfig
from delip_pyro.inference.objectives import evaluate_elbo
from delip_pyro.inference.training import AUTO_TEACHER_WEIGHT, NonFiniteLossError, TrainConfig, Trainer

SMALL = dict(batch_size=10, checkpoint_every=1, eval_episodes=10, clamp_epochs=1, patience=0)
RANDOM = InitConfig(method="random")  # these tests are about SVI; the grid-em start has its own (test_initialization)


@pytest.fixture(scope="module")
def data():
    return collect_random(50, seed=11, n_steps=15)


def _trainer(data, path, move=None, **kw):
    extra = {k: kw.pop(k) for k in list(kw) if k in ("pretrained", "resume", "force")}
    cfg = TrainConfig(**{**SMALL, **kw})
    guide = GuideConfig(rnn_hidden=10, combiner_hidden=16, **({"move": move} if move else {}))
    return Trainer(data, path, seed=4, model_config=ModelConfig(hidden_dim=32), guide_config=guide, config=cfg, progress=False, init_config=RANDOM, **extra)


def test_elbo_improves_on_a_small_dataset(data, tmp_path):
    tr = _trainer(data, tmp_path / "m.pt", lr=3e-3, max_epochs=15, guide_objective="elbo")
    before = evaluate_elbo(tr.model, tr.guide, tr.train_data, seed=0)
    tr.run()
    after = evaluate_elbo(tr.model, tr.guide, tr.train_data, seed=0)
    assert after > before + 1.0, (before, after)
    assert len(tr.history) == 15 and all(math.isfinite(h["heldout_elbo_per_step"]) for h in tr.history)
    assert (tmp_path / "m.pt.log.jsonl").read_text().count("\n") == 15


def test_checkpoint_round_trip_reproduces_the_elbo_exactly(data, tmp_path):
    tr = _trainer(data, tmp_path / "m.pt", max_epochs=2)
    tr.run()
    model, guide, ck = load_model_and_guide(tmp_path / "m.pt")
    assert not model.training and ck["epoch"] == 2
    assert evaluate_elbo(model, guide, tr.heldout_data, seed=3) == evaluate_elbo(tr.model, tr.guide, tr.heldout_data, seed=3)
    m = load_model(tmp_path / "m.pt")
    assert isinstance(m, DelipModel) and m.latent_dim == ModelConfig().latent_dim
    s = torch.zeros(4, m.latent_dim)
    assert torch.equal(m.observation_params(s)[0], tr.model.observation_params(s)[0])


def test_resume_continues_identically(data, tmp_path):
    straight = _trainer(data, tmp_path / "a.pt", max_epochs=3)
    straight.run()
    first = _trainer(data, tmp_path / "b.pt", max_epochs=3)
    first.run(max_epochs=2)
    resumed = _trainer(data, tmp_path / "b.pt", max_epochs=3, resume=True)
    assert resumed.epoch == 2
    resumed.run()
    a, b = load_checkpoint(tmp_path / "a.pt"), load_checkpoint(tmp_path / "b.pt")
    for key in ("model_state", "guide_state"):
        for name in a[key]:
            assert torch.equal(a[key][name], b[key][name]), (key, name)
    assert [h["heldout_elbo_per_step"] for h in a["history"]] == [h["heldout_elbo_per_step"] for h in b["history"]]


def test_refuses_to_overwrite_without_force(data, tmp_path):
    (tmp_path / "m.pt").write_bytes(b"precious")
    with pytest.raises(FileExistsError):
        _trainer(data, tmp_path / "m.pt", max_epochs=1)
    assert (tmp_path / "m.pt").read_bytes() == b"precious"


def test_nan_in_data_stops_and_keeps_the_checkpoint(data, tmp_path):
    tr = _trainer(data, tmp_path / "m.pt", max_epochs=2)
    tr.run(max_epochs=1)
    before = (tmp_path / "m.pt").read_bytes()
    tr.obs[0, 3, 1] = float("nan")
    with pytest.raises(NonFiniteLossError, match="NaN or infinite"):
        tr.run()
    assert (tmp_path / "m.pt").read_bytes() == before


@pytest.mark.parametrize("move", ["learned", "model"])
def test_nan_in_parameters_stops_and_keeps_the_checkpoint(data, tmp_path, move):
    tr = Trainer(data, tmp_path / "m.pt", seed=4, model_config=ModelConfig(hidden_dim=32), guide_config=GuideConfig(combiner_hidden=16, move=move),
                 config=TrainConfig(**SMALL, max_epochs=3), progress=False, init_config=RANDOM)
    tr.run(max_epochs=1)
    before = (tmp_path / "m.pt").read_bytes()
    with torch.no_grad():
        tr.model.transition.A.fill_(float("nan"))
    with pytest.raises(NonFiniteLossError, match="last good checkpoint"):
        tr.run()
    assert (tmp_path / "m.pt").read_bytes() == before
    assert load_checkpoint(tmp_path / "m.pt")["epoch"] == 1


def test_rewards_only_changes_only_the_reward_parameters(data, tmp_path):
    pre = _trainer(data.without_rewards(), tmp_path / "pre.pt", mode="pretrain", max_epochs=1)
    assert pre.guide.config.reward_input is False
    pre.run()
    with pytest.raises(TrainingError, match="pretrained"):
        _trainer(data, tmp_path / "r.pt", mode="rewards-only", max_epochs=1)
    ro = _trainer(data.subset(slice(0, 20)), tmp_path / "r.pt", mode="rewards-only", max_epochs=2, pretrained=tmp_path / "pre.pt")
    ro.run()
    a, b = load_checkpoint(tmp_path / "pre.pt"), load_checkpoint(tmp_path / "r.pt")
    changed = {n for n in a["model_state"] if not torch.equal(a["model_state"][n], b["model_state"][n])}
    assert changed and all(n.startswith("reward.") or n == "clamp_on" for n in changed), changed
    assert {n for n in changed if n.startswith("reward.")} == {n for n in a["model_state"] if n.startswith("reward.")}
    assert all(torch.equal(a["guide_state"][n], b["guide_state"][n]) for n in a["guide_state"])
    assert {(h["model_states"], h["guide_learns"]) for h in ro.history} == {("posterior paths", "held")}


def test_jit_elbo_trains(data, tmp_path):
    tr = _trainer(data, tmp_path / "m.pt", max_epochs=1, elbo="jit", guide_objective="elbo", move="learned")  # JIT traces the guide's own move only
    out = tr.run()
    assert math.isfinite(out["heldout_elbo_per_step"])
    out = tr.run(max_epochs=2)  # a second run re-traces: its param store was cleared
    assert out["epochs"] == 2 and math.isfinite(out["heldout_elbo_per_step"])


def test_wake_sleep_trains_the_model_by_the_elbo_and_the_guide_by_the_sleep_term(data, tmp_path):
    tr = _trainer(data, tmp_path / "m.pt", guide_objective="sleep", max_epochs=1)
    obs, act, rew = tr.obs[:10], tr.act[:10], tr.rew[:10]
    n = tr.act.shape[0]
    sleep_before = float(tr.sleep_loss(act, n))
    tr.run(max_epochs=12)
    torch.manual_seed(0)
    sleep_after = float(tr.sleep_loss(act, n))
    assert sleep_after < sleep_before - 1.0, (sleep_before, sleep_after)
    # in "sleep" mode the ELBO's guide gradient is not used: a first step (no Adam momentum yet)
    # with the sleep term removed moves no guide weight, and does move the model
    tr = _trainer(data, tmp_path / "fresh.pt", guide_objective="sleep", max_epochs=1)
    tr.sleep_loss = lambda act, n_total: torch.zeros(())
    g0 = [p.detach().clone() for p in tr.guide.parameters()]
    m0 = [p.detach().clone() for p in tr.model.parameters()]
    tr.svi.step(obs, act, torch.arange(10), torch.tensor(1.0), torch.tensor(1.0), rew, n_total=n)
    assert all(torch.equal(a, p) for a, p in zip(g0, tr.guide.parameters()))
    assert any(not torch.equal(a, p) for a, p in zip(m0, tr.model.parameters()))


def test_guide_objective_is_validated():
    with pytest.raises(ValueError, match="guide_objective"):
        TrainConfig(guide_objective="dream")
    with pytest.raises(ValueError, match="needs elbo 'trace'"):
        TrainConfig(guide_objective="sleep", elbo="jit")


def test_max_steps_stops_at_the_first_epoch_end_past_it(data, tmp_path):
    tr = _trainer(data, tmp_path / "m.pt", max_epochs=50, max_steps=9)  # 45 training episodes, batch 10: 5 steps per epoch
    out = tr.run()
    assert out["steps"] == 10 and out["epochs"] == 2 and "max_steps" in out["stop_reason"]


def test_freeze_transition_holds_it_for_the_first_epochs_only(data, tmp_path):
    tr = Trainer(
        data, tmp_path / "m.pt", seed=4, model_config=ModelConfig(hidden_dim=32, init_action_offset=1.0),
        guide_config=GuideConfig(combiner_hidden=16), config=TrainConfig(**SMALL, max_epochs=2, freeze_transition_epochs=2), progress=False, init_config=RANDOM,
    )
    t0 = {n: p.detach().clone() for n, p in tr.model.transition.named_parameters()}
    o0 = [p.detach().clone() for p in tr.model.observation.parameters()]
    tr.run()
    assert all(torch.equal(t0[n], p) for n, p in tr.model.transition.named_parameters())
    assert any(not torch.equal(a, p) for a, p in zip(o0, tr.model.observation.parameters()))
    tr.run(max_epochs=3)  # the third epoch trains it
    assert not torch.equal(t0["offset"], tr.model.transition.offset)
    with pytest.raises(ValueError, match="freeze_transition_epochs"):
        TrainConfig(freeze_transition_epochs=-1)


def test_held_maps_keep_the_means_while_their_variances_learn(data, tmp_path):
    tr = _trainer(data, tmp_path / "m.pt", max_epochs=2, hold_maps_epochs=2, freeze_transition_epochs=0)
    m0 = {n: p.detach().clone() for n, p in tr.model.named_parameters()}
    tr.run()
    K = tr.model.obs_dim
    now = dict(tr.model.named_parameters())
    # the hidden layers and the mean rows of the last layers stay; the log-variance rows and the transition learn
    for net, n_means in (("observation", K), ("reward", 1)):
        assert all(torch.equal(m0[f"{net}.{i}.{w}"], now[f"{net}.{i}.{w}"]) for i in (0, 2) for w in ("weight", "bias"))
        assert torch.equal(m0[f"{net}.4.weight"][:n_means], now[f"{net}.4.weight"][:n_means])
        assert torch.equal(m0[f"{net}.4.bias"][:n_means], now[f"{net}.4.bias"][:n_means])
        assert not torch.equal(m0[f"{net}.4.weight"][n_means:], now[f"{net}.4.weight"][n_means:])
    assert not torch.equal(m0["transition.offset"], now["transition.offset"])
    assert "observation and reward means held: epochs 1-2" in tr.schedule.describe()
    tr.run(max_epochs=3)  # then the means learn too
    assert not torch.equal(m0["observation.0.weight"], tr.model.observation[0].weight)
    assert not torch.equal(m0["observation.4.weight"][:K], tr.model.observation[4].weight[:K])
    with pytest.raises(ValueError, match="hold_maps_epochs"):
        TrainConfig(hold_maps_epochs=-1)


def test_freeze_model_trains_only_the_guide_first(data, tmp_path):
    tr = _trainer(data, tmp_path / "m.pt", max_epochs=2, freeze_model_epochs=2, freeze_transition_epochs=0)
    m0 = {n: p.detach().clone() for n, p in tr.model.named_parameters()}
    g0 = [p.detach().clone() for p in tr.guide.parameters()]
    tr.run()
    assert all(torch.equal(m0[n], p) for n, p in tr.model.named_parameters())
    assert any(not torch.equal(a, p) for a, p in zip(g0, tr.guide.parameters()))
    tr.run(max_epochs=3)  # then the model learns too, all but the fixed prior
    changed = {n for n, p in tr.model.named_parameters() if not torch.equal(m0[n], p)}
    assert {"transition.offset", "observation.0.weight", "reward.0.weight"} <= changed and not changed & {"prior_loc", "prior_log_var"}
    with pytest.raises(ValueError, match="freeze_model_epochs"):
        TrainConfig(freeze_model_epochs=-1)


def test_a_fixed_prior_stays_put_and_tempering_is_logged(data, tmp_path):
    tr = Trainer(
        data, tmp_path / "m.pt", seed=4, model_config=ModelConfig(hidden_dim=32, learn_prior=False),
        guide_config=GuideConfig(combiner_hidden=16), config=TrainConfig(**SMALL, max_epochs=3, temper_epochs=2, temper_start=0.2), progress=False, init_config=RANDOM,
    )
    loc, log_var = tr.model.prior_loc.detach().clone(), tr.model.prior_log_var.detach().clone()
    tr.run()
    assert torch.equal(loc, tr.model.prior_loc) and torch.equal(log_var, tr.model.prior_log_var)
    assert [round(h["likelihood_scale"], 6) for h in tr.history] == [0.2, 0.6, 1.0]


def test_the_defaults_bound_a_run_and_say_so():
    # `delip train --data D --seed 0 --out M` alone: a step limit ends it, whatever the epochs
    from delip_pyro.cli import build_parser
    from delip_pyro.cli.train import train_config

    def config(*limits):
        return train_config(build_parser("train").parse_args(["train", "--data", "d.npz", "--seed", "0", "--out", "m.pt", *limits]))

    assert config() == TrainConfig() and config().step_limit() == 400 and config().max_epochs == 10000
    assert config().stopping_rule().startswith("training stops at 400 SVI steps, 10,000 epochs")
    # the Rewards-Only reward fit's own default (docs/findings.md#does-longer-training-change-a-cell)
    rewards_only = config("--mode", "rewards-only")
    assert rewards_only.step_limit() == 800 and rewards_only.stopping_rule().startswith("training stops at 800 SVI steps")
    assert config("--mode", "rewards-only", "--max-steps", "300").step_limit() == 300
    # a limit given replaces the default step limit: --max-epochs 10000 alone is the paper's length
    assert config("--max-epochs", "10000") == TrainConfig(max_steps=0, max_epochs=10000)
    assert config("--time-budget-s", "60") == TrainConfig(max_steps=0, time_budget_s=60.0)
    assert config("--max-steps", "7") == TrainConfig(max_steps=7)
    assert config("--max-epochs", "3", "--max-steps", "7").max_steps == 7
    assert TrainConfig(max_steps=0, patience=0, final_guide_epochs=0).stopping_rule().startswith("training stops at 10,000 epochs (override with")
    assert "whichever comes first; then 2 epochs of the guide alone after a grid-em start (override with" in config().stopping_rule()
    assert TrainConfig(max_steps=0, patience=0, final_guide_epochs=1).stopping_rule() == (
        "training stops at 10,000 epochs; then 1 epoch of the guide alone (override with --max-epochs / --max-steps / --time-budget-s / --final-guide-epochs)")


def test_train_command_prints_the_stopping_rule_first(data, tmp_path, capsys):
    from delip_pyro.cli import main

    data.save(tmp_path / "d.npz")
    argv = ["train", "--data", str(tmp_path / "d.npz"), "--seed", "0", "--out", str(tmp_path / "m.pt"), "--init-method", "random",
            "--max-steps", "4", "--batch-size", "10", "--eval-episodes", "5", "--no-progress"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    first, _, summary = out.partition("\n")
    assert first == ("training stops at 4 SVI steps, 10,000 epochs or 100 epochs without a better held-out ELBO, "
                     "whichever comes first; then 2 epochs of the guide alone after a grid-em start "
                     "(override with --max-epochs / --max-steps / --time-budget-s / --final-guide-epochs)")
    assert '"stop_reason": "max_steps (4) reached"' in summary


def test_the_schedule_follows_the_start_unless_given():
    from delip_pyro.inference.training import resolve_schedule

    grid = resolve_schedule(TrainConfig(), "grid-em")
    assert (grid.model_held_until, grid.clamp_until, grid.transition_clamp_until, grid.annealing_epochs) == (0, 0, 0, 0)
    rand = resolve_schedule(TrainConfig(), "random")
    assert (rand.model_held_until, rand.clamp_until, rand.transition_clamp_until, rand.annealing_epochs) == (0, 1000, 1000, 20)
    given = resolve_schedule(TrainConfig(clamp_epochs=3, transition_clamp_epochs=7, freeze_model_epochs=2, annealing_epochs=5), "grid-em")
    assert (given.model_held_until, given.clamp_until, given.transition_clamp_until, given.annealing_epochs) == (2, 3, 7, 5)
    assert given.transition_held_until == max(2, TrainConfig().freeze_transition_epochs)
    assert "model held: epochs 1-2" in given.describe()
    assert (grid.lr, rand.lr, resolve_schedule(TrainConfig(lr=1e-2), "grid-em").lr) == (3e-4, 3e-3, 1e-2)
    assert grid.describe().endswith("lr 0.0003")


def test_a_falling_elbo_with_a_falling_likelihood_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    from delip_pyro.inference.training import DivergenceError

    data = collect_random(60, seed=0)
    tr = _trainer(data, tmp_path / "m.pt", max_epochs=1, divergence_epochs=2, checkpoint_every=1)
    tr.run()
    saved = tr.saved_exact
    assert saved is not None and (tmp_path / "m.pt").exists()
    assert tr.history[-1]["exact_heldout_per_step"] == pytest.approx(saved)  # the epoch's log row carries it
    before = (tmp_path / "m.pt").read_bytes()
    tr.history += [dict(tr.history[-1], heldout_elbo_per_step=-100.0 - k) for k in range(2)]
    tr.falling_epochs, tr.saved_exact = 2, saved + 100.0  # as if the model had been far better at the checkpoint
    with pytest.raises(DivergenceError, match="diverged.*last good checkpoint"):
        tr._check_divergence()
    assert (tmp_path / "m.pt").read_bytes() == before
    tr.saved_exact = saved - 100.0  # the exact likelihood rose: a falling ELBO alone is no divergence
    tr._check_divergence()
    tol = tr.config.divergence_tolerance
    tr.saved_exact = saved + tol / 2  # fell, by less than the tolerance: the held-out episodes' noise
    tr._check_divergence()
    tr.saved_exact = None  # no checkpoint saved yet: nothing to fall back to, and no divergence
    tr._check_divergence()
    tr.saved_exact = saved + 2 * tol
    with pytest.raises(DivergenceError):
        tr._check_divergence()
    with pytest.raises(ValueError, match="divergence_epochs"):
        TrainConfig(divergence_epochs=-1)


def test_stratified_batch_weights_scale_every_model_and_guide_site_per_episode(data, tmp_path):
    from pyro import poutine

    tr = _trainer(data, tmp_path / "m.pt", max_epochs=1, batch_weights="stratified")
    idx = tr.sampler.sample()
    index = torch.as_tensor(idx)
    args = (tr.obs[index], tr.act[index], index, torch.tensor(1.0), torch.tensor(1.0), tr.rew[index])
    n = tr.act.shape[0]
    w = torch.as_tensor(tr.sampler.stratified_weights(idx), dtype=torch.float32)
    assert not torch.allclose(w, torch.ones_like(w))  # the fixture's returns fall in several bins
    tr._batch_weights = w
    q = poutine.trace(tr._guide_fn).get_trace(*args, n_total=n)
    p = poutine.trace(poutine.replay(tr._model_fn, trace=q)).get_trace(*args, n_total=n)
    weighted = (p.log_prob_sum() - q.log_prob_sum()).detach()
    tr._batch_weights = None  # the same draws, unweighted, summed per episode
    q0 = poutine.trace(poutine.replay(tr._guide_fn, trace=q)).get_trace(*args, n_total=n)
    p0 = poutine.trace(poutine.replay(tr._model_fn, trace=q)).get_trace(*args, n_total=n)
    per_episode = sum(site["fn"].log_prob(site["value"]) for site in p0.nodes.values() if site["type"] == "sample")
    per_episode = (per_episode - sum(site["fn"].log_prob(site["value"]) for site in q0.nodes.values() if site["type"] == "sample")).detach()
    assert per_episode.shape == (len(idx),)
    assert float(weighted) == pytest.approx(float((n / len(idx)) * (w * per_episode).sum()), rel=1e-4)
    assert float(weighted) != pytest.approx(float((n / len(idx)) * per_episode.sum()), rel=1e-3)
    tr.run()  # trains, and the weights do not leak into the held-out scores
    assert tr._batch_weights is None and math.isfinite(tr.history[-1]["heldout_elbo_per_step"])
    with pytest.raises(ValueError, match="batch_weights"):
        TrainConfig(batch_weights="inverse")
    with pytest.raises(ValueError, match="stratified.*compiled"):
        TrainConfig(batch_weights="stratified", elbo="jit")


def test_the_iwae_objective_is_per_trajectory_and_trains(data, tmp_path):
    # RenyiELBO with alpha 0 keeps the plate over trajectories: its bound is the sum of each
    # trajectory's importance-weighted bound (posterior.log_marginal_likelihood), well above the ELBO
    import pyro
    from pyro.infer import RenyiELBO, Trace_ELBO

    from delip_pyro.posterior import log_marginal_likelihood

    tr = _trainer(data, tmp_path / "m.pt", max_epochs=1, elbo="iwae", iwae_particles=4)
    assert math.isfinite(tr.run()["heldout_elbo_per_step"])
    model, guide = tr.model, tr.guide
    obs, act, rew = tr.obs[:20], tr.act[:20], tr.rew[:20]

    def m(o, a, r):
        return model.model(o, a, r, register=False)

    def g(o, a, r):
        return guide.guide(o, a, r, register=False)

    pyro.set_rng_seed(0)
    iwae = -sum(RenyiELBO(alpha=0.0, num_particles=64).loss(m, g, obs, act, rew) for _ in range(3)) / 3 / act.numel()
    elbo = -sum(Trace_ELBO(num_particles=64).loss(m, g, obs, act, rew) for _ in range(3)) / 3 / act.numel()
    ref = log_marginal_likelihood(model, guide, tr.train_data, episodes=list(range(20)), n_particles=64)
    per_step = float(ref["iwae"].sum()) / act.numel()
    # a bound over the whole batch at once would sit within log(64) / (20 * 15) of the ELBO
    assert iwae > elbo + 10 * math.log(64) / act.numel() and abs(iwae - per_step) < 0.1 * (iwae - elbo), (elbo, iwae, per_step)


def test_exact_states_epochs_come_first_then_the_elbo_and_resume_in_their_phase(data, tmp_path):
    tr = _trainer(data, tmp_path / "m.pt", max_epochs=1, exact_states_epochs=1, clamp_epochs=0)
    assert tr._svi_exact and "exact posterior paths: epochs 1-1" in tr.schedule.describe()
    tr.run()  # epoch 1 at exact paths: the model follows log p(o, r, s | a) there, with no guide draw
    assert tr._svi_exact and tr.history[-1]["train_elbo_per_step"] != tr.history[-1]["heldout_elbo_per_step"]
    resumed = _trainer(data, tmp_path / "m.pt", max_epochs=2, exact_states_epochs=1, clamp_epochs=0, resume=True)
    assert not resumed._svi_exact  # the checkpoint's epoch 1 is past the phase
    resumed.run()
    assert resumed.epoch == 2 and not resumed._svi_exact
    fresh = _trainer(data, tmp_path / "f.pt", max_epochs=2, exact_states_epochs=1, clamp_epochs=0)
    fresh.run()
    assert not fresh._svi_exact and [h["heldout_elbo_per_step"] for h in fresh.history] == pytest.approx([h["heldout_elbo_per_step"] for h in resumed.history])
    assert [(h["model_states"], h["guide_learns"]) for h in fresh.history] == [("exact", "exact paths"), ("guide", "elbo")]
    with pytest.raises(ValueError, match="exact_states_epochs must be >= 0"):
        TrainConfig(exact_states_epochs=-1)
    with pytest.raises(TrainingError, match="exact-states-epochs need a 1-D latent"):
        Trainer(data, tmp_path / "d2.pt", seed=0, model_config=ModelConfig(latent_dim=2), config=TrainConfig(exact_states_epochs=2), progress=False)


def test_exact_guide_elbo_trains_the_guide_by_its_elbo_and_leaves_the_models_gradient_exact(data, tmp_path):
    # --exact-guide elbo: the guide's ELBO term reaches the guide's parameters only, so the model's
    # gradient is the point mass's at the exact paths, as with --exact-guide paths
    import pyro

    def grads(exact_guide):
        tr = _trainer(data, tmp_path / f"{exact_guide}.pt", max_epochs=1, model_states="exact", exact_guide=exact_guide, clamp_epochs=0)
        assert f"the guide learns by {'log q' if exact_guide == 'paths' else 'its ELBO'}" in tr.schedule.describe()
        idx = torch.arange(16)
        args = (tr.obs[idx], tr.act[idx], idx, torch.tensor(1.0), torch.tensor(1.0), tr.rew[idx])
        for p in list(tr.model.parameters()) + list(tr.guide.parameters()):
            p.grad = None
        torch.manual_seed(0)
        tr.svi.loss_and_grads(tr._model_fn, None, *args, n_total=len(tr.act))
        model_g = [p.grad.clone() for p in tr.model.parameters() if p.grad is not None]
        guide_g = [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in tr._guide_params()]
        return tr, args, model_g, guide_g

    pyro.clear_param_store()
    tr, args, model_e, guide_e = grads("elbo")
    pyro.clear_param_store()
    _, _, model_p, guide_p = grads("paths")
    assert len(model_e) == len(model_p) > 0
    assert all(torch.allclose(a, b) for a, b in zip(model_e, model_p))
    assert not all(torch.allclose(a, b) for a, b in zip(guide_e, guide_p))
    torch.manual_seed(0)
    paths = tr._exact_paths(*args[:2], args[5])
    want = torch.autograd.grad(tr._guide_elbo_loss(paths, *args[:5], args[5], len(tr.act)), tr._guide_params(), allow_unused=True)
    want = [torch.zeros_like(p) if g is None else g for p, g in zip(tr._guide_params(), want)]
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(guide_e, want))
    # "both": the sum of the two guide terms, the model's gradient still the exact one
    pyro.clear_param_store()
    tr_b, _, model_b, guide_b = grads("both")
    assert "and log q of those paths" in tr_b.schedule.describe()
    assert all(torch.allclose(a, b) for a, b in zip(model_b, model_p))
    assert all(torch.allclose(b, e + p, atol=1e-4) for b, e, p in zip(guide_b, guide_e, guide_p))
    with pytest.raises(ValueError, match="exact_guide must be 'paths', 'elbo' or 'both'"):
        TrainConfig(exact_guide="kl")
    for how in ("elbo", "both"):
        with pytest.raises(ValueError, match=f"exact_guide '{how}' needs model_states 'exact' or exact_states_epochs > 0"):
            TrainConfig(exact_guide=how)
    assert TrainConfig(exact_guide="elbo", exact_states_epochs=2).exact_guide == "elbo"


def test_exact_model_states_follow_the_exact_likelihoods_gradient(data, tmp_path):
    # Fisher's identity: the mean gradient of log p(o, r, s | a) at exact posterior paths is the
    # gradient of the exact log-likelihood, which --model-states exact makes the model's SVI gradient
    from pyro import poutine

    from delip_pyro.inference.init.exact_guide import latent_grid
    from delip_pyro.inference.init.grid_hmm import forward, model_on_grid

    tr = _trainer(data, tmp_path / "m.pt", max_epochs=3, model_states="exact", clamp_epochs=0)
    tr.run()
    model = tr.model
    obs, act, rew = tr.obs[:20], tr.act[:20], tr.rew[:20]
    params = list(model.observation.parameters())
    grid = latent_grid(model, 241)
    exact = forward(*model_on_grid(model, grid, obs.double(), act, rew.double()), act)[0].sum()
    g_exact = torch.cat([g.reshape(-1) for g in torch.autograd.grad(exact, params)])
    g_mc = torch.zeros_like(g_exact)
    torch.manual_seed(0)
    for _ in range(100):
        paths = tr._exact_paths(obs, act, rew)
        cond = poutine.condition(model.model, data={f"s_{t + 1}": paths[:, t] for t in range(act.shape[1])})
        lp = poutine.trace(cond).get_trace(obs, act, rew, register=False).log_prob_sum()
        g_mc += torch.cat([g.reshape(-1) for g in torch.autograd.grad(lp, params)]) / 100
    assert float(torch.nn.functional.cosine_similarity(g_mc, g_exact.float(), dim=0)) > 0.95
    with pytest.raises(ValueError, match="model_states must be"):
        TrainConfig(model_states="smc")
    with pytest.raises(ValueError, match="model_states 'exact' needs"):
        TrainConfig(model_states="exact", guide_objective="sleep")
    with pytest.raises(TrainingError, match="exact.*need a 1-D latent"):  # before the start's work
        Trainer(data, tmp_path / "d2.pt", seed=0, model_config=ModelConfig(latent_dim=2), config=TrainConfig(model_states="exact"), progress=False)
    with pytest.raises(TrainingError, match="guide-emission first puts the model's emission on knots of a 1-D latent"):
        Trainer(data, tmp_path / "d2.pt", seed=0, model_config=ModelConfig(latent_dim=2), guide_config=GuideConfig(emission="first"), progress=False)
    assert not (tmp_path / "d2.pt").exists()
    with pytest.raises(TrainingError, match="exact-targets messages needs the smoother"):  # before the start's work
        Trainer(data, tmp_path / "res.pt", seed=0, guide_config=GuideConfig(combiner="residual"), init_config=InitConfig(exact_targets="messages"),
                progress=False)
    assert not (tmp_path / "res.pt").exists()


def test_the_guide_can_learn_at_its_own_step_size(data, tmp_path):
    tr = _trainer(data, tmp_path / "m.pt", lr=1e-3, guide_lr=1e-2, max_epochs=1)
    tr.run()
    store = pyro.get_param_store()
    lrs = {store.param_name(p): o.param_groups[0]["lr"] for p, o in tr.optim.optim_objs.items()}
    guide = {n: lr for n, lr in lrs.items() if n.startswith("delip_guide")}
    model = {n: lr for n, lr in lrs.items() if n.startswith("delip_model")}
    assert guide and model and set(guide.values()) == {1e-2} and set(model.values()) == {1e-3}
    assert "lr 0.001, the guide's 0.01" in tr.schedule.describe()
    with pytest.raises(ValueError, match="guide_lr must be > 0"):
        TrainConfig(guide_lr=0.0)


def test_the_models_step_decays_alone(data, tmp_path):
    """model_lr_decay: the model's step shrinks by its factor at every step it takes; the guide's stays."""
    tr = _trainer(data, tmp_path / "m.pt", lr=1e-3, model_lr_decay=0.9, max_epochs=2, freeze_transition_epochs=0)
    tr.run()
    store = pyro.get_param_store()
    lrs = {store.param_name(p): o.param_groups[0]["lr"] for p, o in tr.optim.optim_objs.items()}
    guide = {n: lr for n, lr in lrs.items() if n.startswith("delip_guide")}
    model = {n: lr for n, lr in lrs.items() if n.startswith("delip_model")}
    assert tr.step >= 2 and guide and model
    assert set(guide.values()) == {1e-3}
    assert max(model.values()) == pytest.approx(1e-3 * 0.9 ** tr.step)
    assert "the model's lr times 0.9 a step" in tr.schedule.describe()
    with pytest.raises(ValueError, match="model_lr_decay must be in"):
        TrainConfig(model_lr_decay=1.5)
    with pytest.raises(ValueError, match="model_lr_decay needs clip_norm"):
        TrainConfig(model_lr_decay=0.99, clip_norm=0)


def test_final_guide_epochs_hold_the_model_after_joint_training_and_resume_in_that_phase(data, tmp_path):
    """--final-guide-epochs: after joint training stops, the guide alone trains for those epochs (the model
    as joint training left it); the log and the checkpoint say which epochs trained what; a resume mid-phase
    continues it identically, and a finished run's checkpoint resumed with the option adds the phase."""
    straight = _trainer(data, tmp_path / "a.pt", max_epochs=2, final_guide_epochs=2, freeze_transition_epochs=0)
    assert "then 2 epochs of the guide alone, the model held, by its ELBO" in straight.schedule.describe()
    straight.run()
    assert straight.epoch == 4 and [h["model_trained"] for h in straight.history] == [True, True, False, False]
    assert straight.stop_reason == "max_epochs (2) reached; then 2 epochs of the guide alone"
    ck = load_checkpoint(tmp_path / "a.pt")
    assert ck["joint_end"] == {"epoch": 2, "reason": "max_epochs (2) reached"}
    joint = _trainer(data, tmp_path / "b.pt", max_epochs=2, freeze_transition_epochs=0)
    joint.run()
    b = load_checkpoint(tmp_path / "b.pt")
    for name in b["model_state"]:  # the final phase left the model where joint training did
        assert torch.equal(ck["model_state"][name], b["model_state"][name]), name
    assert any(not torch.equal(ck["guide_state"][n], b["guide_state"][n]) for n in b["guide_state"])
    more = _trainer(data, tmp_path / "a.pt", max_epochs=3, final_guide_epochs=2, freeze_transition_epochs=0, resume=True)
    with pytest.raises(TrainingError, match="joint training stopped at epoch 2 .* --max-epochs 3 cannot extend it"):
        more.run()  # joint training cannot go on from the final epochs; refused before any work
    assert load_checkpoint(tmp_path / "a.pt")["epoch"] == 4
    later = _trainer(data, tmp_path / "b.pt", max_epochs=2, final_guide_epochs=1, freeze_transition_epochs=0, resume=True)
    later.run()  # the finished joint run, resumed with the option: one epoch of the guide alone
    assert later.epoch == 3 and later.history[-1]["model_trained"] is False
    part = _trainer(data, tmp_path / "c.pt", max_epochs=2, final_guide_epochs=2, freeze_transition_epochs=0)
    train_epoch = part._train_epoch

    def interrupted_after_the_third(t_start):
        if part.epoch == 3:  # a checkpoint in the final phase, then an interruption
            part.save()
            raise KeyboardInterrupt
        return train_epoch(t_start)

    part._train_epoch = interrupted_after_the_third
    with pytest.raises(KeyboardInterrupt):
        part.run()
    resumed = _trainer(data, tmp_path / "c.pt", max_epochs=2, final_guide_epochs=2, freeze_transition_epochs=0, resume=True)
    assert resumed.epoch == 3 and resumed.joint_end == {"epoch": 2, "reason": "max_epochs (2) reached"}
    resumed.run()
    assert [h["heldout_elbo_per_step"] for h in resumed.history] == [h["heldout_elbo_per_step"] for h in straight.history]
    with pytest.raises(ValueError, match="final_guide_epochs needs a mode that trains the guide"):
        TrainConfig(final_guide_epochs=1, mode="rewards-only")


def test_a_larger_time_budget_cannot_extend_joint_training_after_the_final_epochs(data, tmp_path):
    """Joint training stopped by its time budget, then the guide alone: a resume with a larger budget
    (or none) is refused before any work, and one with the same budget has nothing left to train."""
    first = _trainer(data, tmp_path / "t.pt", max_epochs=5, final_guide_epochs=1, time_budget_s=1e-3, freeze_transition_epochs=0)
    first.run()
    assert first.joint_end["reason"].startswith("time budget") and first.epoch == 2
    for budget in (3600.0, 0.0):
        more = _trainer(data, tmp_path / "t.pt", max_epochs=5, final_guide_epochs=1, time_budget_s=budget, freeze_transition_epochs=0, resume=True)
        with pytest.raises(TrainingError, match=f"--time-budget-s {budget:g} cannot extend it"):
            more.run()
    same = _trainer(data, tmp_path / "t.pt", max_epochs=5, final_guide_epochs=1, time_budget_s=1e-3, freeze_transition_epochs=0, resume=True)
    same.run()
    assert same.epoch == 2 and load_checkpoint(tmp_path / "t.pt")["epoch"] == 2


def test_the_final_phase_learns_by_the_elbo_alone_unless_its_teacher_weight_is_set(data, tmp_path):
    """--final-teacher-weight: the exact messages' weight in the final epochs (0 by default: the ELBO
    alone, no messages recomputed), whatever the joint epochs' teacher weight."""
    runs = {}
    for final in (0.0, 0.5):
        tr = _trainer(data, tmp_path / f"f{final}.pt", max_epochs=1, final_guide_epochs=1, teacher_weight=0.5, final_teacher_weight=final,
                      teacher_episodes=20, freeze_transition_epochs=0)
        refreshed = []
        refresh = tr._refresh_teacher
        tr._refresh_teacher = lambda: (refreshed.append(tr.epoch), refresh())[1]
        tr.run()
        runs[final] = tr
        assert [h["guide_learns"] for h in tr.history] == ["elbo and exact messages", "elbo and exact messages" if final else "elbo"]
        assert refreshed == ([0, 1] if final else [0])
    assert runs[0.0].history[0]["heldout_elbo_per_step"] == runs[0.5].history[0]["heldout_elbo_per_step"]  # the same joint epoch
    assert runs[0.0].history[1]["heldout_elbo_per_step"] != runs[0.5].history[1]["heldout_elbo_per_step"]
    assert "by its ELBO and the exact messages (weight 0.5)" in runs[0.5].schedule.describe()
    for bad, match in (({"final_teacher_weight": -1.0}, "final_teacher_weight must be >= 0"),
                       ({"final_teacher_weight": 0.3, "final_guide_epochs": 0}, "final_teacher_weight > 0 needs final_guide_epochs > 0"),
                       ({"final_teacher_weight": 0.3, "final_guide_epochs": 1, "elbo": "iwae"}, "final_teacher_weight > 0 needs elbo 'trace'")):
        with pytest.raises(ValueError, match=match):
            TrainConfig(**bad)
    with pytest.raises(TrainingError, match="final_guide_epochs auto gives none here"):  # after a random start
        _trainer(data, tmp_path / "none.pt", final_teacher_weight=0.3)
    assert not (tmp_path / "none.pt").exists()


def test_the_final_phase_is_on_by_default_where_it_was_measured():
    """final_guide_epochs None: AUTO_FINAL_GUIDE_EPOCHS after a grid-em start where the teacher applies
    (a 1-D latent, the smoother guide, the ELBO training it); none elsewhere; a resumed run keeps its own."""
    from delip_pyro.inference.training import AUTO_FINAL_GUIDE_EPOCHS

    auto = TrainConfig()
    assert auto.final_guide_epochs is None and AUTO_FINAL_GUIDE_EPOCHS > 0
    assert auto.resolved(1, "smoother").final_guide_epochs == AUTO_FINAL_GUIDE_EPOCHS
    assert TrainConfig(mode="pretrain").resolved(1, "smoother").final_guide_epochs == AUTO_FINAL_GUIDE_EPOCHS
    for other in (auto.resolved(1, "smoother", grid_start=False), auto.resolved(2, "smoother"), auto.resolved(1, "residual"),
                  TrainConfig(mode="rewards-only").resolved(1, "smoother"), TrainConfig(guide_objective="sleep").resolved(1, "smoother")):
        assert other.final_guide_epochs == 0
    assert auto.resolved(1, "smoother", saved={"final_guide_epochs": 0}).final_guide_epochs == 0  # a run from before the default
    assert auto.resolved(1, "smoother", saved={}).final_guide_epochs == 0
    assert TrainConfig(final_guide_epochs=2).resolved(1, "smoother", saved={"final_guide_epochs": 0}).final_guide_epochs == 2
    with pytest.raises(ValueError, match="final_guide_epochs must be >= 0 or None"):
        TrainConfig(final_guide_epochs=-1)


def test_a_spent_time_budget_still_trains_one_epoch_then_stops(data, tmp_path):
    """The start counts against --time-budget-s; a start that took all of it still leaves one SVI epoch."""
    tr = _trainer(data, tmp_path / "m.pt", max_epochs=5, max_steps=0, time_budget_s=1.0)
    tr.elapsed_s = 2.0  # as if the start had taken 2 s
    tr.run()
    assert tr.epoch == 1 and tr.stop_reason == "time budget of 1 s reached"


def test_a_guide_on_the_models_move_trains_and_resumes(data, tmp_path):
    """--guide-move model: SVI improves the ELBO with the transition learning (through the model's own
    sites), and the checkpoint reloads with the guide bound to its model; old checkpoints keep their move."""
    cfg = TrainConfig(**SMALL, max_epochs=4, lr=3e-3, freeze_transition_epochs=0)
    tr = Trainer(data, tmp_path / "m.pt", seed=4, model_config=ModelConfig(hidden_dim=32), guide_config=GuideConfig(combiner_hidden=16, move="model"),
                 config=cfg, progress=False, init_config=RANDOM)
    offset = tr.model.transition.offset.detach().clone()
    before = evaluate_elbo(tr.model, tr.guide, tr.train_data, seed=0)
    tr.run()
    assert evaluate_elbo(tr.model, tr.guide, tr.train_data, seed=0) > before
    assert not torch.equal(offset, tr.model.transition.offset)
    model, guide, ck = load_model_and_guide(tmp_path / "m.pt")
    assert guide.config.move == "model" and guide._move_model is model
    assert evaluate_elbo(model, guide, tr.heldout_data, seed=3) == evaluate_elbo(tr.model, tr.guide, tr.heldout_data, seed=3)
    old = {k: v for k, v in ck["guide_config"].items() if k not in ("move", "emission", "start_gradient")}  # older than all three
    assert GuideConfig.from_saved(old).move == "learned"
    with pytest.raises(TrainingError, match="--guide-move model"):  # refused before any work
        Trainer(data, tmp_path / "jit.pt", seed=4, guide_config=GuideConfig(move="model"), config=TrainConfig(**SMALL, elbo="jit"),
                progress=False, init_config=RANDOM)
    assert not (tmp_path / "jit.pt").exists()
    with pytest.raises(TrainingError, match="--guide-start-gradient regions needs --elbo trace"):  # RenyiELBO would drop its score function
        Trainer(data, tmp_path / "iwae.pt", seed=4, guide_config=GuideConfig(start_gradient="regions"), config=TrainConfig(**SMALL, elbo="iwae"),
                progress=False, init_config=RANDOM)
    assert not (tmp_path / "iwae.pt").exists()
    for elbo, used in (("iwae", "pathwise"), ("trace", "regions")):  # auto: regions only where Trace_ELBO reads them
        tr = Trainer(data, tmp_path / f"auto_{elbo}.pt", seed=4, guide_config=GuideConfig(start_gradient="auto"),
                     config=TrainConfig(**SMALL, elbo=elbo), progress=False, init_config=RANDOM)
        assert tr.guide_config.start_gradient == used and tr.guide.config.start_gradient == used


@pytest.mark.parametrize("emission, used", [("model", "model"), ("auto", "first")])
def test_a_guide_on_the_models_emission_trains_and_reloads(data, tmp_path, emission, used):
    """--guide-emission model, and the default (the first step's): SVI improves the ELBO, the
    checkpoint stores the emission used and reloads with the same guide (the same ELBO), and
    checkpoints that predate the field keep the learned emission."""
    cfg = TrainConfig(**SMALL, max_epochs=3, lr=3e-3, freeze_transition_epochs=0)
    tr = Trainer(data, tmp_path / "m.pt", seed=4, model_config=ModelConfig(hidden_dim=32),
                 guide_config=GuideConfig(combiner_hidden=16, emission=emission), config=cfg, progress=False, init_config=RANDOM)
    before = evaluate_elbo(tr.model, tr.guide, tr.train_data, seed=0)
    tr.run()
    assert evaluate_elbo(tr.model, tr.guide, tr.train_data, seed=0) > before
    model, guide, ck = load_model_and_guide(tmp_path / "m.pt")
    assert ck["guide_config"]["emission"] == used and guide.config.emission == used and guide._move_model is model
    assert evaluate_elbo(model, guide, tr.heldout_data, seed=3) == evaluate_elbo(tr.model, tr.guide, tr.heldout_data, seed=3)
    old = {k: v for k, v in ck["guide_config"].items() if k not in ("emission", "knot_spacing", "knot_half_width", "knot_window", "start_gradient")}
    assert GuideConfig.from_saved(old).emission == "learned"


def test_teacher_adds_the_exact_messages_cross_entropy_to_the_guides_gradient_only(data, tmp_path):
    # --teacher-weight w: the step's gradient is the ELBO's plus w times the cross-entropy of the
    # guide's messages with the current model's exact grid messages; the model's is the ELBO's alone
    def grads(weight):
        pyro.clear_param_store()
        tr = _trainer(data, tmp_path / f"w{weight}.pt", max_epochs=1, teacher_weight=weight or 0.0, teacher_episodes=20, clamp_epochs=0)
        tr._refresh_teacher()
        idx = torch.arange(10)
        args = (tr.obs[idx], tr.act[idx], idx, torch.tensor(1.0), torch.tensor(1.0), tr.rew[idx])
        for p in list(tr.model.parameters()) + list(tr.guide.parameters()):
            p.grad = None
        torch.manual_seed(0)
        tr.svi.loss_and_grads(tr._model_fn, tr._guide_fn, *args, n_total=len(tr.act))
        model_g = [p.grad.clone() for p in tr.model.parameters() if p.grad is not None]
        guide_g = [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in tr.guide.parameters()]
        return tr, model_g, guide_g

    tr, model_w, guide_w = grads(2.0)
    _, model_0, guide_0 = grads(None)
    assert len(model_w) == len(model_0) > 0 and all(torch.allclose(a, b) for a, b in zip(model_w, model_0))
    extra = torch.autograd.grad(tr.teacher_loss(len(tr.act)), list(tr.guide.parameters()), allow_unused=True)
    extra = [torch.zeros_like(p) if g is None else g for p, g in zip(tr.guide.parameters(), extra)]
    assert any(float(g.abs().max()) > 0 for g in extra)
    assert all(torch.allclose(w, z + 2.0 * e, rtol=1e-4, atol=1e-4) for w, z, e in zip(guide_w, guide_0, extra))
    # the teacher's episodes are drawn by the seed and the epoch, its batches by the step
    first = tr.teacher[0].clone()
    tr._refresh_teacher()
    assert torch.equal(first, tr.teacher[0]) and len(first) == 20
    tr.epoch += 1
    tr._refresh_teacher()
    assert not torch.equal(first, tr.teacher[0])


def test_teacher_trains_the_messages_towards_the_exact_ones_and_says_so(data, tmp_path):
    def trained(weight):
        pyro.clear_param_store()
        tr = _trainer(data, tmp_path / f"t{weight}.pt", max_epochs=25, lr=3e-3, teacher_weight=weight, teacher_episodes=30)
        tr.run()
        tr.epoch, tr.step = 99, 1234  # the same teacher episodes and batch for both runs' models
        tr._refresh_teacher()
        with torch.no_grad():
            return tr, float(tr.teacher_loss(len(tr.act)))

    taught, ce_taught = trained(10.0)
    plain, ce_plain = trained(0.0)
    assert ce_taught < ce_plain, (ce_taught, ce_plain)
    assert {h["guide_learns"] for h in taught.history} == {"elbo and exact messages"}
    assert {h["guide_learns"] for h in plain.history} == {"elbo"}
    assert "the guide's messages also learn the model's exact messages (weight 10, 30 episodes" in taught.schedule.describe()
    assert load_checkpoint(tmp_path / "t10.0.pt")["train_config"]["teacher_weight"] == 10.0


def test_teacher_is_validated(data, tmp_path):
    for bad, match in (({"teacher_weight": -1.0}, "teacher_weight must be >= 0"), ({"teacher_episodes": 0}, "teacher_episodes must be >= 1"),
                       ({"teacher_weight": 1.0, "elbo": "iwae"}, "teacher_weight > 0 needs elbo 'trace'"),
                       ({"teacher_weight": 1.0, "guide_objective": "sleep"}, "teacher_weight > 0 needs elbo 'trace'"),
                       ({"teacher_weight": 1.0, "model_states": "exact"}, "model_states 'guide'"),
                       ({"teacher_weight": 1.0, "mode": "rewards-only"}, "a mode that trains the guide")):
        with pytest.raises(ValueError, match=match):
            TrainConfig(**bad)
    with pytest.raises(TrainingError, match="--teacher-weight needs a 1-D latent"):
        Trainer(data, tmp_path / "d2.pt", seed=0, model_config=ModelConfig(latent_dim=2), config=TrainConfig(teacher_weight=1.0), progress=False)
    with pytest.raises(TrainingError, match="the 'residual' combiner"):
        Trainer(data, tmp_path / "r.pt", seed=0, guide_config=GuideConfig(combiner="residual"), config=TrainConfig(teacher_weight=1.0), progress=False)


def test_the_default_teacher_is_on_where_it_applies_and_recorded_as_a_number(data, tmp_path):
    auto = TrainConfig()
    assert auto.teacher_weight is None
    assert auto.resolved(1, "smoother").teacher_weight == AUTO_TEACHER_WEIGHT > 0
    for latent_dim, combiner, config in ((2, "smoother", auto), (1, "residual", auto), (1, "smoother", TrainConfig(mode="rewards-only")),
                                         (1, "smoother", TrainConfig(guide_objective="both")), (1, "smoother", TrainConfig(model_states="exact")),
                                         (1, "smoother", TrainConfig(exact_states_epochs=2)), (1, "smoother", TrainConfig(elbo="iwae"))):
        assert config.resolved(latent_dim, combiner).teacher_weight == 0.0, (latent_dim, combiner, config)
    assert TrainConfig(teacher_weight=1.5).resolved(2, "residual").teacher_weight == 1.5  # an explicit value is kept (and validated by the Trainer)
    assert auto.resolved(1, "smoother", saved={"teacher_weight": 0.0}).teacher_weight == 0.0  # a resumed run keeps its own
    assert auto.resolved(1, "smoother", saved={}).teacher_weight == 0.0  # ... and one saved before the option had none
    one_d = _trainer(data, tmp_path / "auto1.pt", max_epochs=1)
    one_d.run()
    assert load_checkpoint(tmp_path / "auto1.pt")["train_config"]["teacher_weight"] == AUTO_TEACHER_WEIGHT
    assert {h["guide_learns"] for h in one_d.history} == {"elbo and exact messages"}
    two_d = Trainer(data, tmp_path / "auto2.pt", seed=0, model_config=ModelConfig(latent_dim=2, hidden_dim=32), config=TrainConfig(**SMALL, max_epochs=1),
                    progress=False, init_config=RANDOM)
    assert two_d.config.teacher_weight == 0.0


def test_the_final_epochs_can_add_q_s1s_exact_reverse_kl(data, tmp_path):
    """--final-start-kl: in the final epochs, KL(q(s_1) || p(s_1 | episode)) on the grid beside the ELBO,
    the exact posteriors computed once under the held model; it lowers that KL where the ELBO alone does not."""
    from delip_pyro.inference.init.exact_guide import exact_start_log_posteriors
    from delip_pyro.inference.objectives import grid_reverse_kl

    runs = {}
    for weight in (0.0, 30.0):
        tr = _trainer(data, tmp_path / f"k{weight:g}.pt", max_epochs=1, final_guide_epochs=6, final_start_kl=weight, freeze_transition_epochs=0,
                      teacher_weight=0.0)
        tr.run()
        runs[weight] = tr
    plain, kl = runs[0.0], runs[30.0]
    assert plain.history[0] == {**kl.history[0], "elapsed_s": plain.history[0]["elapsed_s"], "seconds_per_step": plain.history[0]["seconds_per_step"]}
    assert [h["guide_learns"] for h in kl.history] == ["elbo"] + ["elbo and q(s_1)'s exact reverse KL"] * 6
    assert "beside q(s_1)'s exact reverse KL (weight 30)" in kl.schedule.describe() and plain._exact_starts is None
    grid, log_p = exact_start_log_posteriors(kl.model, kl.obs, kl.act, kl.rew)
    assert torch.allclose(kl._exact_starts[1], log_p.float()) and torch.allclose(log_p.exp().sum(-1), torch.ones(len(kl.act), dtype=log_p.dtype))

    def mean_kl(tr):
        with torch.no_grad():
            return float(grid_reverse_kl(tr.guide.start_distribution(tr.obs, tr.act, tr.rew), grid, log_p.float()).mean())

    assert mean_kl(kl) < 0.95 * mean_kl(plain)  # measured: 0.44 against 0.51
    with pytest.raises(TrainingError, match="--final-start-kl needs final epochs"):
        _trainer(data, tmp_path / "x.pt", max_epochs=1, final_guide_epochs=0, final_start_kl=1.0)
    with pytest.raises(ValueError, match="final_start_kl must be >= 0"):
        TrainConfig(final_start_kl=-1.0)
