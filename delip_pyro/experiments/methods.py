"""The methods of the paper's experiment as sweep cells: DELIP, DRQN, Oracle and random.

Each ``run_*`` function takes ``(cell, config, deps, workdir)`` and returns the evaluation result
(the ``delip plan`` keys) plus ``train_seconds``. Variants:

- ``full-env``: learn everything from ``n`` random-policy episodes with rewards;
- ``rewards-only``: reuse the seed's reward-free pretraining (8,000 episodes), learn only the reward;
- ``changed-reward``: the same pretraining, but the goal moves to ``config.changed_goal_door``.

Seeds: a cell's training data come from ``(seed, n)`` (the same data for every method and for
both standard variants, so comparisons are paired); evaluation episodes from ``seed`` alone.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data import collect_random
from ..envs import DoorsConfig
from .summary import VARIANTS
from .sweep import Cell, Dependency, MethodSpec

EVAL_SEED_OFFSET = 10_000


@dataclass(frozen=True)
class ExperimentConfig:
    """The sweep and the budgets of its cells; the defaults are the paper's protocol."""

    variants: tuple[str, ...] = ("full-env", "rewards-only")
    methods: tuple[str, ...] = ("delip", "drqn", "oracle", "random")
    train_episodes: tuple[int, ...] = (25, 50, 100, 200, 400, 800, 1600, 3200, 8000)
    seeds: tuple[int, ...] = (0, 1, 2)
    eval_episodes: int = 100
    pretrain_episodes: int = 8000
    changed_goal_door: int = 1  # changed-reward variant: the goal moves to this door (index)
    simulations: int = 2000  # POMCP simulations per step (DELIP and Oracle)
    rollout_depth: int = 30
    particles: int = 1000
    delip_max_epochs: int = 10000
    delip_max_steps: int = 0  # SVI steps per training run (0: none); unlike the time budgets, load-independent
    delip_pretrain_max_steps: int = 0
    # the Rewards-Only reward fit's SVI steps (0: delip_max_steps); it needs more than the full fit's
    # 400 (docs/findings.md#does-longer-training-change-a-cell)
    delip_reward_max_steps: int = 0
    delip_time_budget_s: float = 900.0  # per training run (a cell, or a seed's pretraining)
    delip_pretrain_time_budget_s: float = 900.0
    delip_init: str = "grid-em"  # the model's start (InitConfig.method): "grid-em" or "random"
    # DELIP's model, guide and start beyond delip train's defaults: a JSON object of ModelConfig,
    # GuideConfig or InitConfig settings, as `delip train`'s options give them (e.g. delip_guide
    # '{"rnn_hidden": 32}'); None: the defaults. Rewards-Only cells keep their pretraining's model and guide
    delip_model: str | None = None
    delip_guide: str | None = None
    delip_start: str | None = None
    # Rewards-Only and the moved goal: the states the reward is learned at (TrainConfig.reward_states)
    delip_reward_states: str = "posterior"
    # the reward fit's SVI steps at the reward-free paths before its first redraw (TrainConfig.reward_redraw_after,
    # whose default this is; docs/findings.md#the-moved-goal-and-the-reward-fits-em)
    delip_reward_redraw_after: int = 400
    drqn_max_epochs: int = 10000  # DRQN epochs are mini-batch updates (see DRQNConfig)
    drqn_pretrain_max_epochs: int = 10000
    drqn_time_limit_s: float = 900.0
    # fresh held-out episodes on which each DELIP cell's model is diagnosed (doors, R^2, the ELBO
    # gap; docs/method.md#the-model-quality-diagnostic), recorded as the cell's "model_quality"; 0: skip
    quality_episodes: int = 200
    workers: int = 2

    def __post_init__(self) -> None:
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad:
            raise ValueError(f"unknown variants {bad}; known: {list(VARIANTS)}")
        bad = [m for m in self.methods if m not in REGISTRY]
        if bad:
            raise ValueError(f"unknown methods {bad}; known: {sorted(REGISTRY)}")
        if not self.train_episodes or min(self.train_episodes) < 2:
            raise ValueError("train_episodes must list sizes of at least 2 episodes (one is held out)")
        if not self.seeds:
            raise ValueError("seeds must list at least one seed")
        if self.delip_reward_states not in ("posterior", "guide"):
            raise ValueError(f"delip_reward_states must be 'posterior' or 'guide', got {self.delip_reward_states!r}")
        if self.delip_init not in ("grid-em", "random"):
            raise ValueError(f"delip_init must be 'grid-em' or 'random', got {self.delip_init!r}")
        delip_configs(self)  # refuses bad model, guide or start settings before any cell runs
        for name in ("eval_episodes", "pretrain_episodes", "simulations", "rollout_depth", "particles", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.delip_reward_redraw_after < 0:
            raise ValueError(f"delip_reward_redraw_after must be >= 0, got {self.delip_reward_redraw_after}")
        for name in ("delip_max_steps", "delip_pretrain_max_steps", "delip_reward_max_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (0: no step limit, or for the reward fit: delip_max_steps), got {getattr(self, name)}")
        if self.quality_episodes < 0:
            raise ValueError(f"quality_episodes must be >= 0 (0: skip the diagnostic), got {self.quality_episodes}")

    def env_config(self, variant: str) -> DoorsConfig:
        if variant == "changed-reward":
            return DoorsConfig(goal_door=self.changed_goal_door)
        return DoorsConfig()


PRESETS: dict[str, dict] = {
    # the paper's protocol (3 seeds, 100 evaluation episodes, 2,000 simulations, 1,000 particles,
    # 8,000 pretraining episodes, every variant) on 6 sizes, with training bounded by steps so that
    # no result depends on the machine's load; DELIP trains as `delip train` does by default, but
    # for a longer Rewards-Only reward fit (docs/findings.md#the-paper-experiment: its cost and why
    # these budgets)
    "paper": {
        "variants": ("full-env", "rewards-only", "changed-reward"),
        "train_episodes": (25, 50, 100, 400, 1600, 8000),
        "delip_max_steps": 400,
        "delip_pretrain_max_steps": 432,
        "delip_reward_max_steps": 800,
        "delip_time_budget_s": 0.0,
        "delip_pretrain_time_budget_s": 0.0,
        "drqn_time_limit_s": 0.0,
    },
    # every variant on few sizes and one seed, the paper's 8,000 pretraining episodes, short
    # training and cheaper planning (its cost and results: docs/findings.md#the-quick-experiment)
    "quick": {
        "variants": ("full-env", "rewards-only", "changed-reward"),
        "train_episodes": (50, 400, 3200),
        "seeds": (0,),
        "eval_episodes": 20,
        "pretrain_episodes": 8000,
        "simulations": 500,
        "particles": 500,
        "delip_max_epochs": 1000,
        "delip_max_steps": 1000,
        # the default training's length on 8,000 episodes (docs/findings.md#the-default-at-lr-3e-4)
        "delip_pretrain_max_steps": 432,
        "delip_time_budget_s": 1800.0,  # safety nets only: the step limits end training first
        "delip_pretrain_time_budget_s": 3600.0,
        "drqn_max_epochs": 1500,
        "drqn_pretrain_max_epochs": 1500,
        "drqn_time_limit_s": 600.0,
    },
    # seconds: for tests and `make demo`
    "tiny": {
        "variants": ("full-env", "rewards-only"),
        "train_episodes": (10, 20),
        "seeds": (0,),
        "eval_episodes": 2,
        "pretrain_episodes": 20,
        "simulations": 50,
        "rollout_depth": 10,
        "particles": 100,
        "delip_max_epochs": 2,
        "delip_time_budget_s": 30.0,
        "delip_pretrain_time_budget_s": 30.0,
        "delip_init": "random",  # 10 to 20 episodes see too few walls for the grid-em start
        "drqn_max_epochs": 20,
        "drqn_pretrain_max_epochs": 20,
        "drqn_time_limit_s": 30.0,
        "quality_episodes": 20,
        "workers": 1,
    },
}


def preset(name: str, **overrides) -> ExperimentConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return ExperimentConfig(**{**PRESETS[name], **overrides})


# --- seeds and data ---------------------------------------------------------------------------
def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def training_data(cell: Cell, config: ExperimentConfig):
    env = config.env_config(cell.variant)
    return collect_random(cell.train_episodes, _seed(cell.seed, 1, cell.train_episodes), env)


def eval_seed(cell: Cell) -> int:
    return EVAL_SEED_OFFSET + cell.seed


def _evaluate(agent, cell: Cell, config: ExperimentConfig) -> dict:
    from ..evaluation import evaluate_agent

    result = evaluate_agent(agent, config.eval_episodes, eval_seed(cell), config.env_config(cell.variant), progress=False)
    episodes = result.pop("per_episode", None) or []
    # how often each action was taken over every episode: tells a degenerate policy (e.g. always "open")
    result["action_counts"] = np.sum([e["action_counts"] for e in episodes], axis=0).tolist() if episodes else None
    return result


def _planning_configs(config: ExperimentConfig):
    from ..planning.filtering import FilterConfig
    from ..planning.pomcp import POMCPConfig

    return POMCPConfig(simulations=config.simulations, max_depth=config.rollout_depth), FilterConfig(n_particles=config.particles)


# --- dependencies: a seed's reward-free pretraining -------------------------------------------
def needs_pretraining(cell: Cell, config: ExperimentConfig) -> list[Dependency]:
    if cell.variant == "full-env":
        return []
    build = {"delip": "delip_pyro.experiments.methods:pretrain_delip", "drqn": "delip_pyro.experiments.methods:pretrain_drqn"}
    return [Dependency(f"{cell.method}-pretrain-s{cell.seed}", build[cell.method], (("seed", cell.seed),))]


def _reward_free(seed: int, config: ExperimentConfig):
    return collect_random(config.pretrain_episodes, _seed(seed, 2), DoorsConfig()).without_rewards()


def pretrain_delip(config: ExperimentConfig, path: Path, seed: int) -> None:
    path.mkdir(parents=True, exist_ok=True)
    delip_trainer(_reward_free(seed, config), path / "model.pt", seed, config, "pretrain").run()


def _delip_train_config(config: ExperimentConfig, mode: str):
    """The ``TrainConfig`` of a DELIP training run of the experiment (pretraining has its own limits)."""
    from ..inference.training import TrainConfig

    pre = mode == "pretrain"
    steps = {"pretrain": config.delip_pretrain_max_steps, "rewards-only": config.delip_reward_max_steps or config.delip_max_steps}
    return TrainConfig(mode=mode, max_epochs=config.delip_max_epochs, reward_states=config.delip_reward_states,
                       reward_redraw_after=config.delip_reward_redraw_after,
                       max_steps=steps.get(mode, config.delip_max_steps),
                       time_budget_s=config.delip_pretrain_time_budget_s if pre else config.delip_time_budget_s)


def _settings(name: str, text: str | None, cls: type, **fixed):
    """``cls`` with the settings of the JSON object ``text`` (the field ``name``) over ``fixed``."""
    if text is None:
        return cls(**fixed)
    try:
        given = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{name} must be a JSON object of {cls.__name__} settings, got {text!r} ({e})") from None
    if not isinstance(given, dict):
        raise ValueError(f"{name} must be a JSON object of {cls.__name__} settings, got {text!r}")
    known = {f.name for f in dataclasses.fields(cls)} - set(fixed)
    unknown = sorted(set(given) - known)
    if unknown:
        raise ValueError(f"{name}: {unknown} are not {cls.__name__} settings it may set; known: {sorted(known)}")
    try:
        return cls(**fixed, **given)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: {e}") from None


def delip_configs(config: ExperimentConfig) -> tuple:
    """``(ModelConfig, GuideConfig, InitConfig)`` of the experiment's DELIP training runs."""
    from ..inference.guide import GuideConfig
    from ..inference.init.start import InitConfig
    from ..inference.model import ModelConfig

    return (_settings("delip_model", config.delip_model, ModelConfig),
            _settings("delip_guide", config.delip_guide, GuideConfig),
            _settings("delip_start", config.delip_start, InitConfig, method=config.delip_init))


def delip_trainer(data, path: Path, seed: int, config: ExperimentConfig, mode: str, pretrained=None):
    """The ``Trainer`` of one DELIP run of the experiment, with its model, guide and start settings."""
    from ..inference.training import Trainer

    model, guide, start = delip_configs(config)
    return Trainer(data, path, seed, config=_delip_train_config(config, mode), pretrained=pretrained, progress=False, force=True,
                   model_config=model, guide_config=guide, init_config=start)


def pretrain_drqn(config: ExperimentConfig, path: Path, seed: int) -> None:
    from ..baselines.drqn.network import DRQNConfig
    from ..baselines.drqn.train import train_stage

    path.mkdir(parents=True, exist_ok=True)
    dc = DRQNConfig(max_epochs=config.drqn_max_epochs, pretrain_max_epochs=config.drqn_pretrain_max_epochs,
                    time_limit_s=config.drqn_time_limit_s)
    train_stage(_reward_free(seed, config), dc, seed, stage="pretrain", out=path / "drqn.pt", progress=False)


# --- the methods ------------------------------------------------------------------------------
def run_delip(cell: Cell, config: ExperimentConfig, deps: dict, workdir: Path) -> dict:
    from ..inference.loading import load_model
    from ..inference.training import DivergenceError
    from ..planning.agents import DELIPAgent

    workdir.mkdir(parents=True, exist_ok=True)
    data = training_data(cell, config)
    t0 = time.perf_counter()
    ckpt = workdir / "model.pt"
    if cell.variant == "full-env":
        mode, pretrained = "full", None
    else:
        (pre,) = deps.values()
        mode, pretrained = "rewards-only", pre / "model.pt"
    diverged = None
    try:
        delip_trainer(data, ckpt, cell.seed, config, mode, pretrained).run()
    except DivergenceError as e:  # the trainer kept its last good checkpoint: the cell plans with it, as a user would
        diverged = str(e)
    train_seconds = time.perf_counter() - t0
    quality = model_quality(ckpt, cell, config)
    pomcp, filt = _planning_configs(config)
    agent = DELIPAgent(load_model(ckpt), pomcp, filt, seed=cell.seed)
    return {**_evaluate(agent, cell, config), "train_seconds": train_seconds, "model_quality": quality, "diverged": diverged}


QUALITY_KEYS = ("doors_found", "spurious_door_regions", "goal_reward_found", "goal_reward_peak", "open_reward_max_elsewhere", "heldout_elbo_per_step",
                "heldout_iwae_per_step", "heldout_log_likelihood_per_step", "elbo_gap_per_step")


def model_quality(ckpt: Path, cell: Cell, config: ExperimentConfig) -> dict | None:
    """The model-quality diagnostic of a cell's DELIP checkpoint on fresh held-out episodes of its
    task: doors, goal, R^2 of position (the model's exact posterior and the guide) and the ELBO gap."""
    if not config.quality_episodes:
        return None
    from ..diagnostics.quality import HELDOUT_SEED_OFFSET, DiagnosticConfig, evaluate_model
    from ..inference.loading import load_model_and_guide

    model, guide, _ = load_model_and_guide(ckpt)
    held = collect_random(config.quality_episodes, HELDOUT_SEED_OFFSET + cell.seed, config.env_config(cell.variant))
    t0 = time.perf_counter()
    res = evaluate_model(model, guide, held, DiagnosticConfig(episodes=config.quality_episodes), seed=cell.seed)
    al = res["alignment"]
    return {**{k: res.get(k) for k in QUALITY_KEYS}, "r2_position": al["r2_position_on_latent"], "states": al["states"],
            "guide_r2_position": al["guide_r2_position_on_latent"], "guide_posterior_mean_r2": al["guide_posterior_mean_r2"], "episodes": config.quality_episodes,
            "seconds": time.perf_counter() - t0}


def run_drqn(cell: Cell, config: ExperimentConfig, deps: dict, workdir: Path) -> dict:
    from ..baselines.drqn.network import DRQNConfig
    from ..baselines.drqn.agent import DRQNAgent
    from ..baselines.drqn.train import pretrained_body, train_stage

    workdir.mkdir(parents=True, exist_ok=True)
    data = training_data(cell, config)
    dc = DRQNConfig(max_epochs=config.drqn_max_epochs, pretrain_max_epochs=config.drqn_pretrain_max_epochs,
                    time_limit_s=config.drqn_time_limit_s)
    body = None
    if cell.variant != "full-env":
        (pre,) = deps.values()
        body = pretrained_body(pre / "drqn.pt", dc)
    t0 = time.perf_counter()
    res = train_stage(data, dc, cell.seed, stage="train", out=workdir / "drqn.pt", init_body=body, progress=False)
    train_seconds = time.perf_counter() - t0
    agent = DRQNAgent(res.network, prev_action_reward=dc.prev_action_reward)
    return {**_evaluate(agent, cell, config), "train_seconds": train_seconds}


def run_oracle(cell: Cell, config: ExperimentConfig, deps: dict, workdir: Path) -> dict:
    from ..planning.agents import OracleAgent

    pomcp, filt = _planning_configs(config)
    return {**_evaluate(OracleAgent(config.env_config(cell.variant), pomcp, filt), cell, config), "train_seconds": 0.0}


def run_random(cell: Cell, config: ExperimentConfig, deps: dict, workdir: Path) -> dict:
    from ..planning.agents import RandomAgent

    return {**_evaluate(RandomAgent(), cell, config), "train_seconds": 0.0}


_M = "delip_pyro.experiments.methods:"
REGISTRY: dict[str, MethodSpec] = {
    "delip": MethodSpec(run=_M + "run_delip", needs=_M + "needs_pretraining"),
    "drqn": MethodSpec(run=_M + "run_drqn", needs=_M + "needs_pretraining"),
    "oracle": MethodSpec(run=_M + "run_oracle", learns=False),
    "random": MethodSpec(run=_M + "run_random", learns=False),
}

