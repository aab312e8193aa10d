"""The grid-EM start: the transition takes the moves, the nets the maps, and training starts from it."""

import numpy as np
import pytest
import torch
from pyro import poutine

from delip_pyro.checkpoint import load_checkpoint
from delip_pyro.cli import main as cli_main
from delip_pyro.data import collect_random
from delip_pyro.envs import DoorsPOMDP
from delip_pyro.inference.guide import GuideConfig
from delip_pyro.inference.init.grid_em import GridEMConfig, GridFit, LandmarkWarning
from delip_pyro.inference.init.start import InitConfig, InitializationError, exact_targets, fit_box, regress_maps, set_transition
from delip_pyro.inference.model import DelipModel, ModelConfig
from delip_pyro.errors import TrainingError
from delip_pyro.inference.init.exact_guide import exact_log_likelihoods
from delip_pyro.inference.training import AUTO_FINAL_GUIDE_EPOCHS, TrainConfig, Trainer


def _true_fit(env) -> GridFit:
    grid = GridEMConfig().grid()
    pomdp = DoorsPOMDP(env)
    x = np.clip(grid.numpy(), env.x_min, env.x_max)
    o = torch.as_tensor(pomdp.signal_means(x), dtype=torch.float64)
    return GridFit(grid, o, torch.as_tensor(pomdp.reward_table(x), dtype=torch.float64), (-1.0, 1.0, 0.0), torch.ones(len(grid)), [], 0.0, 28.0)


@pytest.mark.parametrize("latent_dim", [1, 2])
def test_regression_puts_the_maps_into_the_nets(latent_dim):
    env = collect_random(1, seed=0, n_steps=2).env_config
    fit = _true_fit(env)
    model = DelipModel(ModelConfig(latent_dim=latent_dim))
    torch.manual_seed(0)
    err = regress_maps(model, fit, InitConfig(method="grid-em", regress_steps=1000), seed=0)
    assert err["observation_rmse"] < 0.12 and err["reward_rmse"] < 0.25
    with torch.no_grad():
        s = torch.zeros(len(env.doors), latent_dim)
        s[:, 0] = torch.as_tensor(env.doors, dtype=torch.float32)
        assert (model.observation_params(s)[0][:, 2] > 0.5).all()  # a door signal at every door
        if latent_dim == 2:  # the extra coordinate is ignored
            s[:, 1] = 6.0
            assert (model.observation_params(s)[0][:, 2] > 0.5).all()


def test_regression_can_put_the_fits_variances_into_the_nets():
    env = collect_random(1, seed=0, n_steps=2).env_config
    fit = _true_fit(env)
    G = len(fit.grid)
    fit.o_var = torch.full((G, 3), 0.01, dtype=torch.float64)
    fit.o_var[:, 2] = torch.where(fit.grid.abs() < 10, 0.04, 0.01)  # the door signal wider in the middle
    fit.r_var = torch.full((G, 3), 1e-6, dtype=torch.float64)  # below the model's bound (-9)
    model = DelipModel(ModelConfig(reward_min_log_var=None))  # the reward's sd free down to min_log_var
    torch.manual_seed(0)
    regress_maps(model, fit, InitConfig(regress_steps=1500, variances="fit"), seed=0)
    with torch.no_grad():
        s = torch.tensor([[-13.0], [0.0], [13.0]])
        o_scale = model.observation_params(s)[1]
        r_scale = model.reward_params(s, torch.tensor([2, 2, 2]))[1]
    assert torch.allclose(o_scale[:, 0], torch.full((3,), 0.1), rtol=0.25)
    assert o_scale[1, 2] > 1.5 * o_scale[0, 2] and o_scale[1, 2] > 1.5 * o_scale[2, 2]
    assert (r_scale < 0.03).all()  # at the model's bound, sd 0.011
    fit.r_var = None
    with pytest.raises(InitializationError, match="init variances 'fit' needs a grid fit with its variances per cell"):
        regress_maps(model, fit, InitConfig(regress_steps=1, variances="fit"))
    with pytest.raises(InitializationError, match="init variances must be 'clamp' or 'fit', got 'free'"):
        InitConfig(variances="free")


def test_set_transition_uses_the_moves_on_the_first_coordinate():
    model = DelipModel(ModelConfig(latent_dim=2))
    set_transition(model, (0.9, -1.1, 0.05))
    s = torch.tensor([[3.0, 2.0], [3.0, 2.0], [3.0, 2.0]])
    loc, _ = model.transition_params(s, torch.tensor([0, 1, 2]))
    assert torch.allclose(loc, torch.tensor([[3.9, 2.0], [1.9, 2.0], [3.05, 2.0]]))
    with pytest.raises(InitializationError, match="needs the linear or bounded transition"):
        set_transition(DelipModel(ModelConfig(transition="gated")), (1.0, -1.0, 0.0))
    set_transition(model, (0.9, -1.1, 0.05), log_var=-5.0)  # every action's variance, as the start's clamp
    assert torch.equal(model.transition.log_var, torch.full((3, 2), -5.0))
    with pytest.raises(InitializationError, match="init transition_log_var -12.0 is outside the model's bounds \\[-9.0, 6.0\\]"):
        set_transition(model, (0.9, -1.1, 0.05), log_var=-12.0)


def test_the_start_leaves_the_transition_at_the_clamp_it_ran_under():
    from delip_pyro.inference.init.start import transition_log_var

    assert transition_log_var(DelipModel(ModelConfig()), InitConfig()) == -5.0  # clamp_transition_log_var
    assert transition_log_var(DelipModel(ModelConfig(clamp_transition_log_var=None)), InitConfig()) == -3.0  # clamp_log_var
    assert transition_log_var(DelipModel(ModelConfig(clamp_transition=False)), InitConfig()) is None  # its own, unclamped
    assert transition_log_var(DelipModel(ModelConfig()), InitConfig(transition_log_var=-3.0)) == -3.0  # an override


def test_init_config_rejects_bad_values():
    with pytest.raises(InitializationError, match="init method must be 'random' or 'grid-em'"):
        InitConfig(method="magic")
    with pytest.raises(InitializationError, match="init episodes must be >= 1"):
        InitConfig(episodes=0)
    with pytest.raises(InitializationError, match="init exact_targets must be 'auto', 'paths\\+messages' or 'messages'"):
        InitConfig(exact_targets="paths")
    with pytest.raises(InitializationError, match="init transition_log_var must be a finite number or None"):
        InitConfig(transition_log_var=float("nan"))
    with pytest.raises(InitializationError, match="init box must be 'grid' or 'fit'"):
        InitConfig(box="walls")
    with pytest.raises(InitializationError, match="init box_step must be > 0"):
        InitConfig(box_step=0.0)


def test_the_box_fit_moves_the_walls_in_to_the_worlds():
    """On a known model of the task (its walls at +-15) whose box is put at the grid's edges (+-20),
    the box fit finds walls near the world's, each side separately, and the likelihood rises."""
    from delip_pyro.inference.init.exact_guide import exact_log_likelihood
    from delip_pyro.testing import fit_reference_model

    torch.manual_seed(0)
    data = collect_random(160, seed=4)
    model = DelipModel(ModelConfig(latent_dim=1, transition="bounded"))
    fit_reference_model(model, data, steps=300)
    o, a, r = (torch.as_tensor(x).double() for x in (data.observations, data.actions, data.rewards))
    a = a.long()
    with torch.no_grad():
        model.transition.low.fill_(-20.0), model.transition.high.fill_(20.0)
    before = exact_log_likelihood(model, o, a, r)
    box = fit_box(model, o, a, r, InitConfig(box_step=1.0, box_span=8.0))
    assert box["low"] == pytest.approx(-15.0, abs=1.0) and box["high"] == pytest.approx(15.0, abs=1.0)
    assert [w for w, _ in box["tried"]["high"]] == [20.0 - k for k in range(9)]
    assert float(model.transition.low[0]) == box["low"] and float(model.transition.high[0]) == box["high"]
    assert exact_log_likelihood(model, o, a, r) > before + 0.01  # measured: 2.509 -> 2.524
    assert fit_box(DelipModel(ModelConfig(latent_dim=1, transition="linear")), o, a, r, InitConfig()) is None  # no box to fit


def test_the_exact_start_fits_the_messages_alone_for_the_models_move():
    assert exact_targets(InitConfig(), GuideConfig(move="model")) == "messages"
    assert exact_targets(InitConfig(), GuideConfig(move="learned")) == "paths+messages"
    assert exact_targets(InitConfig(), GuideConfig(combiner="residual", move="model")) == "paths+messages"  # no message of its own
    assert exact_targets(InitConfig(exact_targets="paths+messages"), GuideConfig(move="model")) == "paths+messages"


FAST_GRID = GridEMConfig(iters=4, walls_at=3, freeze_moves=1, smooth_iters=2)
FAST_INIT = InitConfig(method="grid-em", episodes=400, regress_steps=200, guide_steps=20)


@pytest.fixture(scope="module")
def data():
    return collect_random(450, seed=2, n_steps=60)


def _trainer(data, path, **kw):
    cfg = TrainConfig(batch_size=50, checkpoint_every=1, eval_episodes=20, patience=0, max_epochs=kw.pop("max_epochs", 1), **kw.pop("train", {}))
    return Trainer(data, path, seed=3, model_config=ModelConfig(latent_dim=1, hidden_dim=32), guide_config=GuideConfig(combiner_hidden=16),
                   config=cfg, progress=False, init_config=kw.pop("init", FAST_INIT), grid_config=kw.pop("grid", FAST_GRID), **kw)


def test_trainer_starts_from_the_grid_fit_and_resumes_without_refitting(data, tmp_path):
    path = tmp_path / "m.pt"
    joint = {"final_guide_epochs": 0}  # a run that ends in joint training, so a resume can train it further
    tr = _trainer(data, path, train=joint)
    report = tr.init_report
    assert report["method"] == "grid-em" and report["episodes"] == 400 and report["landmark_distance"] is not None
    # the landmarks were found in the data: the two wall signals
    assert report["landmarks"] == [0, 1] and report["landmark_search"]["source"] == "found"
    # the transition is the grid's moves, its variance the clamp the start ran under; the clock includes the start
    assert torch.allclose(tr.model.transition.offset[:, 0], torch.tensor(report["moves"]), atol=1e-4)
    assert torch.equal(tr.model.transition.log_var, torch.full((3, 1), -5.0)) and report["transition_log_var"] == -5.0
    assert tr.elapsed_s == pytest.approx(report["seconds_total"]) and tr.elapsed_s > 0
    summary = tr.run()
    assert summary["init"] == report and summary["seconds_per_step"] < tr.elapsed_s / summary["steps"]
    ck = load_checkpoint(path, "delip-model")
    assert ck["init_report"] == report and ck["init_config"]["method"] == "grid-em" and ck["grid_config"]["iters"] == 4
    assert ck["metadata"]["init"]["episodes"] == 400
    resumed = _trainer(data, path, resume=True, max_epochs=2, train=joint)
    assert resumed.init_report == report and resumed.init_config == FAST_INIT and resumed.grid_config == FAST_GRID
    resumed.run()
    fresh = _trainer(data, tmp_path / "again.pt", max_epochs=2, train=joint)  # same seed, same start, same run
    fresh.run()
    assert fresh.history[-1]["heldout_elbo_per_step"] == pytest.approx(resumed.history[-1]["heldout_elbo_per_step"], rel=1e-5)


def test_a_start_with_the_fits_variances_fits_the_guide_to_that_model(data, tmp_path):
    from dataclasses import replace

    from delip_pyro.inference.model import CLAMP_PARTS

    tr = _trainer(data, tmp_path / "v.pt", init=replace(FAST_INIT, variances="fit", regress_steps=600))
    # the guide's start saw the emission variances unclamped; the transition ran under its clamp
    on = dict(zip(CLAMP_PARTS, tr.model.clamp_on.tolist()))
    assert on["observation"] == 0.0 and on["reward"] == 0.0 and on["transition"] == 1.0
    with torch.no_grad():
        _, r_scale = tr.model.reward_params(torch.zeros(1, 1), torch.tensor([2]))  # "open" mid-corridor: reward 0
    assert 0.0999 < float(r_scale) < 0.15  # the fit's variance at the reward's own bound, sd 0.1; the clamp would give 0.22
    tr.run()  # training then lifts the clamps by its schedule
    assert tr.model.clamp_on.sum() == 0.0


def test_pretraining_without_rewards_starts_from_the_grid_fit(data, tmp_path):
    tr = _trainer(data.without_rewards(), tmp_path / "p.pt", train={"mode": "pretrain", "final_score_baseline": "exact"})
    assert tr.init_report["reward_rmse"] is None
    tr.run()
    # after a grid-em start the default ends with its final epochs of the guide alone
    assert [h["model_trained"] for h in tr.history] == [True] + [False] * AUTO_FINAL_GUIDE_EPOCHS
    assert tr.stop_reason == f"max_epochs (1) reached; then {AUTO_FINAL_GUIDE_EPOCHS} epochs of the guide alone"
    # in those epochs q(s_1)'s score term is taken against each episode's exact likelihood under the held model
    assert "score term against each episode's exact log-likelihood" in tr.schedule.describe()
    assert torch.allclose(tr._episode_log_likelihoods, exact_log_likelihoods(tr.model, tr.obs, tr.act, None).float())
    index = torch.arange(5)
    with poutine.trace() as tape:  # the guide's first step carries the batch's baselines
        tr._guide_fn(tr.obs[index], tr.act[index], index, torch.tensor(1.0), torch.tensor(1.0), n_total=len(tr.act))
    assert torch.equal(tape.trace.nodes["s_1"]["fn"].baseline, tr._episode_log_likelihoods[index])
    with pytest.raises(TrainingError, match="--final-score-baseline exact needs final epochs"):
        _trainer(data.without_rewards(), tmp_path / "x.pt", train={"mode": "pretrain", "final_score_baseline": "exact", "final_guide_epochs": 0})
    with pytest.raises(ValueError, match="final_score_baseline must be"):
        TrainConfig(final_score_baseline="mean")


def test_named_landmarks_too_rarely_seen_leave_the_start_unanchored_and_say_so(tmp_path):
    # the landmarks are named, but no episode places steps from both: the start runs unanchored
    # (it used to stop with an error, and a sweep cell of 100 episodes with it)
    small = collect_random(6, seed=0, n_steps=5)
    named = GridEMConfig(iters=4, walls_at=3, freeze_moves=1, smooth_iters=2, landmarks=(0, 1))
    with pytest.warns(LandmarkWarning, match=r"landmarks \[0, 1\] could not be placed \(too few steps are placed from both landmarks"):
        tr = _trainer(small, tmp_path / "m.pt", grid=named)
    report = tr.init_report
    assert report["landmarks"] is None and report["landmark_distance"] is None
    assert report["landmark_search"]["anchored"] is False and "too few steps" in report["landmark_search"]["reason"]


def test_a_start_without_landmarks_falls_back_and_says_so(tmp_path):
    # too few wall sightings to find the landmarks: the unanchored start, a warning, and the report says why
    small = collect_random(6, seed=0, n_steps=5)
    with pytest.warns(LandmarkWarning, match="no landmarks found in the data"):
        tr = _trainer(small, tmp_path / "m.pt", init=FAST_INIT)
    report = tr.init_report
    assert report["landmarks"] is None and report["landmark_distance"] is None
    assert report["landmark_search"]["source"] == "none found" and "landmark_min_steps" in report["landmark_search"]["reason"]


def test_delip_train_takes_the_start_on_the_command_line(tmp_path, capsys):
    small = collect_random(6, seed=0, n_steps=5)
    small.save(tmp_path / "d.npz")
    with pytest.warns(LandmarkWarning, match="could not be placed"):  # the grid options reach the start
        rc = cli_main(["train", "--data", str(tmp_path / "d.npz"), "--seed", "0", "--out", str(tmp_path / "m.pt"), "--init-method", "grid-em",
                       "--grid-iters", "2", "--grid-walls-at", "2", "--grid-landmarks", "0", "1", "--init-regress-steps", "200",
                       "--init-guide-steps", "20", "--max-epochs", "1", "--no-progress"])
    assert rc == 0 and (tmp_path / "m.pt").exists()
    report = load_checkpoint(tmp_path / "m.pt")["init_report"]  # the checkpoint says how the start went
    assert report["landmarks"] is None and report["landmark_search"]["anchored"] is False
    with pytest.raises(SystemExit):
        cli_main(["train", "--data", str(tmp_path / "d.npz"), "--seed", "0", "--out", str(tmp_path / "m.pt"), "--init-method", "magic"])


def test_a_two_dimensional_latent_starts_trains_is_diagnosed_and_plans(data, tmp_path):
    """D = 2: the grid fit sits in the first coordinate, the guide starts on its exact posterior."""
    import numpy as np

    from delip_pyro.diagnostics.quality import DiagnosticConfig, evaluate_model
    from delip_pyro.planning.agents import DELIPAgent
    from delip_pyro.planning.filtering import FilterConfig
    from delip_pyro.planning.pomcp import POMCPConfig

    cfg = TrainConfig(batch_size=50, checkpoint_every=1, eval_episodes=20, patience=0, max_epochs=1)
    tr = Trainer(data, tmp_path / "d2.pt", seed=3, model_config=ModelConfig(latent_dim=2, hidden_dim=32),
                 guide_config=GuideConfig(combiner_hidden=16), config=cfg, progress=False, init_config=FAST_INIT, grid_config=FAST_GRID)
    assert tr.init_report["guide_start"] == "exact" and tr.init_report["exact_heldout_per_step"] is None
    summary = tr.run()
    assert summary["steps"] > 0 and np.isfinite(summary["heldout_elbo_per_step"])
    assert tr.history[-1]["exact_heldout_per_step"] is None  # no grid in 2-D
    held = collect_random(30, seed=5, n_steps=60)
    res = evaluate_model(tr.model, tr.guide, held, DiagnosticConfig(states="guide", k_steps=(1,)), seed=0)
    assert 0.0 <= res["alignment"]["guide_r2_position_on_latent"] <= 1.0 and res["heldout_log_likelihood_per_step"] is None
    agent = DELIPAgent(tr.model.eval(), POMCPConfig(simulations=30, max_depth=4), FilterConfig(n_particles=40), seed=0)
    agent.reset(held.observations[0, 0].astype(np.float64), np.random.default_rng(0))
    a = agent.act()
    assert 0 <= a < 3 and agent.last_search.visits.sum() > 0


def test_a_start_with_a_fitted_box_reports_its_walls(data, tmp_path):
    from dataclasses import replace

    tr = _trainer(data, tmp_path / "b.pt", init=replace(FAST_INIT, box="fit", box_step=1.0, box_span=2.0))
    box = tr.init_report["box"]
    assert [w for w, _ in box["tried"]["high"]] == [20.0, 19.0, 18.0] and [w for w, _ in box["tried"]["low"]] == [-20.0, -19.0, -18.0]
    assert float(tr.model.transition.low[0]) == box["low"] and float(tr.model.transition.high[0]) == box["high"]
    best = max(box["tried"]["low"], key=lambda wl: wl[1])[0]
    assert box["low"] == best
    assert InitConfig().box == "fit"  # the default
    assert _trainer(data, tmp_path / "g.pt", init=replace(FAST_INIT, box="grid")).init_report["box"] is None  # the grid's edges
