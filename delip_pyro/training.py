"""SVI training of the DELIP model and guide: Full-Env, reward-free pretraining, Rewards-Only.

One checkpoint file holds model, guide, optimizer state, configs, epoch, history and RNG states;
it is written atomically every ``checkpoint_every`` epochs and at the end, and ``resume`` continues
a run exactly. A non-finite loss or parameter stops the run with :class:`NonFiniteLossError` and
leaves the last good checkpoint as it was.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pyro
import torch
from pyro.infer import SVI, JitTrace_ELBO, Trace_ELBO
from pyro.optim import Adam, ClippedAdam

from .checkpoint import CheckpointError, capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint
from .config import add_dataclass_arguments, dataclass_from_arguments
from .data import BalancedBatchSampler, TrajectoryDataset
from .grid_em import GridEMConfig
from .guide import DelipGuide, GuideConfig
from .initialization import InitConfig, InitializationError, initialize_from_grid_em
from .io import run_metadata
from .model import DelipModel, ModelConfig
from .model import load_model as _load_model

CHECKPOINT_KIND = "delip-model"


class TrainingError(ValueError):
    """Training cannot start or continue; the message says why."""


class NonFiniteLossError(TrainingError):
    """The loss or a parameter became NaN or infinite; the last good checkpoint is kept."""


@dataclass(frozen=True)
class TrainConfig:
    """SVI settings. Paper: Adam, batch 100, 5 reward bins, clamp 1,000 epochs. Measured here
    (README): lr 3e-3 and KL annealing over 20 epochs from 0.1 gave the transition the right action
    structure within minutes, where lr 1e-3 without annealing did not (lr 1e-2 was unstable)."""

    mode: Literal["full", "pretrain", "rewards-only"] = "full"
    max_epochs: int = 10000
    max_steps: int = 0  # stop at the first epoch end with at least this many SVI steps; 0: none
    time_budget_s: float = 0.0  # wall-clock budget in seconds (a safety net: it makes results load-dependent); 0: none
    batch_size: int = 100
    n_bins: int = 5  # balanced mini-batches over return bins (the paper's sampler)
    lr: float = 3e-3
    beta1: float = 0.9
    beta2: float = 0.999
    clip_norm: float = 10.0  # ClippedAdam's gradient-norm clip; 0: plain Adam, no clipping
    lr_decay: float = 1.0  # ClippedAdam's per-step learning-rate decay
    weight_decay: float = 0.0
    clamp_epochs: int = 1000  # epochs with every log-variance clamped (see ModelConfig.clamp_mode)
    # epochs at the start with the transition held at its initial values, so the observation and
    # reward maps form around a latent that already moves with the actions ("map first"; needs
    # nonzero ModelConfig.init_action_offset). 0: off. Measured (README): with it the transition found
    # left/right opposite with steps near the position's scale
    freeze_transition_epochs: int = 10
    # epochs at the start with the whole model held, only the guide learning. None: every epoch after a
    # grid-em start (InitConfig), none after a random one. Measured (README, session 5): joint SVI
    # after the grid-em start raised the held-out ELBO while the model's exact log-likelihood fell
    # from 1.72 to 0.79 nats per step and its 4 doors went; the ELBO's model gradient reads the
    # guide's states, and the guide (R^2 0.5-0.6 of position) is the weaker part
    freeze_model_epochs: int | None = None
    annealing_epochs: int = 20  # KL annealing: latent sites scaled from min_annealing to 1; 0: off
    min_annealing: float = 0.1
    # deterministic annealing: the observation and reward sites scaled from temper_start to 1 over
    # the first temper_epochs (a flatter posterior while the maps form, against early commitment
    # to a wrong map); 0: off
    temper_epochs: int = 0
    temper_start: float = 0.1
    holdout_fraction: float = 0.1
    eval_episodes: int = 200  # held-out episodes scored each epoch (at most)
    patience: int = 100  # stop when the held-out ELBO has not improved for this many epochs; 0: never
    min_improvement: float = 1e-4  # nats per step, for patience
    checkpoint_every: int = 10
    elbo: Literal["trace", "jit"] = "trace"
    # how the guide learns: "elbo" = the ELBO's own guide gradient (the paper's); "sleep" = the sleep
    # phase of wake-sleep (maximise log q of trajectories the current model simulates for the batch's
    # actions; the model still learns by Trace_ELBO); "both" = their sum. Measured (README): with the
    # true model fixed, "sleep" infers position far better; in joint training it did not help.
    guide_objective: Literal["elbo", "sleep", "both"] = "elbo"
    sleep_weight: float = 1.0  # weight of the sleep term for "both" (unused by "sleep": that term alone trains the guide)
    num_threads: int = 1
    device: str = "cpu"
    pyro_validation: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("full", "pretrain", "rewards-only"):
            raise ValueError(f"mode must be full, pretrain or rewards-only, got {self.mode!r}")
        if self.elbo not in ("trace", "jit"):
            raise ValueError(f"elbo must be 'trace' or 'jit', got {self.elbo!r}")
        if self.guide_objective not in ("sleep", "elbo", "both"):
            raise ValueError(f"guide_objective must be 'sleep', 'elbo' or 'both', got {self.guide_objective!r}")
        if self.guide_objective != "elbo" and self.elbo == "jit":
            raise ValueError("guide_objective 'sleep' or 'both' needs elbo 'trace' (JitTrace_ELBO cannot host the sleep term)")
        if not self.sleep_weight > 0:
            raise ValueError(f"sleep_weight must be > 0, got {self.sleep_weight}")
        for name in ("max_epochs", "batch_size", "n_bins", "checkpoint_every", "num_threads", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.freeze_model_epochs is not None and self.freeze_model_epochs < 0:
            raise ValueError(f"freeze_model_epochs must be >= 0 or None, got {self.freeze_model_epochs}")
        for name in ("max_steps", "clamp_epochs", "freeze_transition_epochs", "temper_epochs", "annealing_epochs", "patience", "time_budget_s", "clip_norm", "weight_decay"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.temper_start <= 1:
            raise ValueError(f"temper_start must be in (0, 1], got {self.temper_start}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not 0 < self.holdout_fraction < 1:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}")

    def to_dict(self) -> dict:
        return asdict(self)


def data_tensors(data: TrajectoryDataset, device="cpu", with_rewards: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``(observations [N, T, 3], actions [N, T] long, rewards [N, T] or None)`` as tensors."""
    obs = torch.as_tensor(data.observations, dtype=torch.float32, device=device)
    act = torch.as_tensor(data.actions, dtype=torch.long, device=device)
    rew = None
    if with_rewards and data.rewards is not None:
        rew = torch.as_tensor(data.rewards, dtype=torch.float32, device=device)
    return obs, act, rew


def build(model_config: ModelConfig, guide_config: GuideConfig) -> tuple[DelipModel, DelipGuide]:
    """A fresh model and its guide (the guide shares the model's clamp rule)."""
    model = DelipModel(model_config)
    guide = DelipGuide(model_config.latent_dim, guide_config, model_config)
    return model, guide


def _check_finite_data(obs, act, rew) -> None:
    for name, x in (("observations", obs), ("rewards", rew)):
        if x is not None and not torch.isfinite(x).all():
            idx = torch.nonzero(~torch.isfinite(x))[0].tolist()
            raise NonFiniteLossError(f"the training data's {name} contain NaN or infinite values (first at {idx})")


@torch.no_grad()
def evaluate_elbo(
    model: DelipModel,
    guide: DelipGuide,
    data: TrajectoryDataset,
    seed: int = 0,
    batch_size: int = 100,
    use_rewards: bool | None = None,
    num_particles: int = 1,
) -> float:
    """Held-out ELBO in nats per trajectory step (higher is better); deterministic for a seed.

    ``use_rewards`` (default: when the data hold rewards) switches the reward site; pass False for
    a reward-free (pretrain) model, whose reward net was never trained.
    """
    if use_rewards is None:
        use_rewards = data.has_rewards
    device = next(model.parameters()).device
    obs, act, rew = data_tensors(data, device, with_rewards=True)
    if use_rewards and rew is None:
        raise TrainingError("evaluate_elbo: use_rewards=True but the data hold no rewards")
    state = torch.get_rng_state()
    torch.manual_seed(seed)
    elbo = Trace_ELBO(num_particles=num_particles)
    total = 0.0
    n, T = act.shape
    try:
        for start in range(0, n, batch_size):
            sl = slice(start, start + batch_size)
            r = rew[sl] if rew is not None else None
            total += elbo.loss(
                lambda o, a, r: model.model(o, a, r if use_rewards else None, register=False),
                lambda o, a, r: guide.guide(o, a, r, register=False),
                obs[sl],
                act[sl],
                r,
            )
    finally:
        torch.set_rng_state(state)
    return -total / (n * T)


class Trainer:
    """Runs SVI epochs over a dataset and keeps the checkpoint file ``out`` up to date."""

    def __init__(
        self,
        data: TrajectoryDataset,
        out: str | Path,
        seed: int,
        model_config: ModelConfig | None = None,
        guide_config: GuideConfig | None = None,
        config: TrainConfig | None = None,
        pretrained: str | Path | None = None,
        resume: bool = False,
        force: bool = False,
        progress: bool = True,
        log_path: str | Path | None = None,
        init_config: InitConfig | None = None,
        grid_config: GridEMConfig | None = None,
    ):
        self.config = config = config or TrainConfig()
        self.out = Path(out)
        self.seed = seed
        self.progress = progress
        self.log_path = Path(log_path) if log_path else self.out.with_name(self.out.name + ".log.jsonl")
        torch.set_num_threads(config.num_threads)
        pyro.enable_validation(config.pyro_validation)
        if self.out.exists() and not (resume or force):
            raise FileExistsError(f"{self.out}: already exists; pass --resume to continue it or --force to replace it")
        if resume and not self.out.exists():
            raise TrainingError(f"{self.out}: cannot resume, no such checkpoint")
        if config.mode == "full" and not data.has_rewards:
            raise TrainingError("mode 'full' needs a dataset with rewards (use mode 'pretrain' for reward-free data)")
        if config.mode == "rewards-only":
            if not data.has_rewards:
                raise TrainingError("mode 'rewards-only' needs a dataset with rewards")
            if pretrained is None and not resume:
                raise TrainingError("mode 'rewards-only' needs --pretrained CKPT (a pretrain or full checkpoint)")
        self.device = torch.device(config.device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise TrainingError("--device cuda was asked for, but no CUDA device is available")

        resumed = load_checkpoint(self.out, CHECKPOINT_KIND) if resume else None
        if resumed is not None:
            if resumed["seed"] != seed:
                raise TrainingError(f"{self.out}: was trained with seed {resumed['seed']}, not {seed}")
            model_config = ModelConfig.from_saved(resumed["model_config"])
            guide_config = GuideConfig(**resumed["guide_config"])
            self.pretrained_path = resumed.get("pretrained")
            try:
                init_config = InitConfig(**resumed.get("init_config", {"method": "random"}))
                grid_config = GridEMConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in resumed.get("grid_config", {}).items()})
            except TypeError as e:
                raise TrainingError(f"{self.out}: its start's settings do not fit this version ({e}); retrain it") from None
        elif config.mode == "rewards-only":
            pre = load_checkpoint(pretrained, CHECKPOINT_KIND)
            model_config = ModelConfig.from_saved(pre["model_config"])
            guide_config = GuideConfig(**pre["guide_config"])
            self.pretrained_path = str(pretrained)
        else:
            model_config = model_config or ModelConfig()
            guide_config = guide_config or GuideConfig()
            if config.mode == "pretrain" and guide_config.reward_input:
                guide_config = GuideConfig(**dict(guide_config.to_dict(), reward_input=False))
            self.pretrained_path = None
        self.model_config, self.guide_config = model_config, guide_config
        self.init_config, self.grid_config = init_config or InitConfig(), grid_config or GridEMConfig()
        if config.mode == "rewards-only":  # the pretrained model is the start
            self.init_config = InitConfig(method="random")
        self.freeze_model_epochs = config.freeze_model_epochs
        if self.freeze_model_epochs is None:
            self.freeze_model_epochs = math.inf if self.init_config.method == "grid-em" else 0

        torch.manual_seed(seed)
        np.random.seed(seed)
        self.model, self.guide = build(model_config, guide_config)
        if resumed is None and config.mode == "rewards-only":
            self.model.load_state_dict(pre["model_state"])
            self.guide.load_state_dict(pre["guide_state"])
        self.model.to(self.device)
        self.guide.to(self.device)

        self.train_data, self.heldout_data = data.split(config.holdout_fraction, seed=seed)
        self.use_rewards = config.mode != "pretrain"
        self.obs, self.act, self.rew = data_tensors(self.train_data, self.device, with_rewards=self.use_rewards)
        n_eval = min(config.eval_episodes, self.heldout_data.n_episodes)
        self.eval_data = self.heldout_data.subset(slice(0, n_eval))
        # pretraining ignores rewards, so its batches are uniform (as the paper's footnote says)
        balanced = self.use_rewards and self.train_data.has_rewards
        returns = self.train_data.returns() if balanced else np.zeros(self.train_data.n_episodes)
        self.sampler = BalancedBatchSampler(returns, config.batch_size, config.n_bins, seed=seed)
        if config.mode == "rewards-only":
            self.model.train_reward_only = True
            for p in self.model.parameters():
                p.requires_grad_(False)
            for p in self.model.reward.parameters():
                p.requires_grad_(True)
            for p in self.guide.parameters():
                p.requires_grad_(False)
        self.optim = self._make_optim()
        self.epoch = 0
        self.step = 0
        self.history: list[dict] = []
        self.best_heldout = -math.inf
        self.stale_epochs = 0
        self.elapsed_s = 0.0
        self.stop_reason = None
        self.init_report = None
        if resumed is None and self.init_config.method == "grid-em":
            self._initialize()
        pyro.clear_param_store()
        if resumed is not None:
            self._restore(resumed)
        self.svi = self._make_svi()

    def _svi_seconds(self) -> float:
        """Seconds spent in SVI (the elapsed time less the start's)."""
        return self.elapsed_s - ((self.init_report or {}).get("seconds_total") or 0.0)

    def _initialize(self) -> None:
        """The grid-EM start (:mod:`delip_pyro.initialization`); its time counts against the budget."""
        t0 = time.perf_counter()
        self._set_clamp(0)  # the guide's sleep phase simulates from the model as epoch 0 will see it
        try:
            self.init_report = initialize_from_grid_em(
                self.model, self.guide, self.obs, self.act, self.rew, self.init_config, self.grid_config, seed=self.seed, progress=self.progress
            )
        except InitializationError as e:
            raise TrainingError(str(e)) from None
        self.elapsed_s = self.init_report["seconds_total"] = time.perf_counter() - t0

    # ---- pieces -----------------------------------------------------------------------------
    def _make_optim(self):
        c = self.config
        args = {"lr": c.lr, "betas": (c.beta1, c.beta2), "weight_decay": c.weight_decay}
        if c.clip_norm > 0:
            return ClippedAdam(dict(args, clip_norm=c.clip_norm, lrd=c.lr_decay))
        return Adam(args)

    def _make_svi(self) -> SVI:
        c = self.config
        if c.guide_objective != "elbo" and c.mode != "rewards-only":
            self._elbo = Trace_ELBO()
            guide_fn = self._guide_fn if c.guide_objective == "both" else self._guide_fn_no_grad
            return SVI(self._model_fn, guide_fn, self.optim, loss=self._elbo.differentiable_loss, loss_and_grads=self._wake_sleep_loss_and_grads)
        return SVI(self._model_fn, self._guide_fn, self.optim, JitTrace_ELBO() if c.elbo == "jit" else Trace_ELBO())

    # (tensors positional, constants as keywords: what JitTrace_ELBO can trace)
    def _model_fn(self, obs, act, index, annealing, temper, rew=None, *, n_total):
        return self.model.model(obs, act, rew, index=index, n_total=n_total, annealing=annealing, likelihood_scale=temper)

    def _guide_fn(self, obs, act, index, annealing, temper, rew=None, *, n_total):
        return self.guide.guide(obs, act, rew, index=index, n_total=n_total, annealing=annealing, register=self.config.mode != "rewards-only")

    def _guide_fn_no_grad(self, *args, **kwargs):
        # the sleep objective trains the guide; the ELBO then only needs the states it draws
        with torch.no_grad():
            return self._guide_fn(*args, **kwargs)

    def sleep_loss(self, act: torch.Tensor, n_total: int) -> torch.Tensor:
        """The sleep term of a batch with actions ``act [B, T]``, summed and scaled like the ELBO's
        plate (``n_total / B``)."""
        return (n_total / act.shape[0]) * sleep_term(self.model, self.guide, act, self.use_rewards).sum()

    def _wake_sleep_loss_and_grads(self, model, guide, obs, act, index, annealing, temper, rew=None, *, n_total):
        """Backpropagate the ELBO (the model's objective) and the guide's sleep term; return the
        ELBO's loss, which is what the log reports."""
        elbo_loss = self._elbo.differentiable_loss(model, guide, obs, act, index, annealing, temper, rew, n_total=n_total)
        sleep = self.sleep_loss(act, n_total)
        weight = self.config.sleep_weight if self.config.guide_objective == "both" else 1.0
        (elbo_loss + weight * sleep).backward()
        return elbo_loss.detach()

    def _step_context(self):
        if self.config.elbo != "jit":
            return contextlib.nullcontext()
        # torch's default JIT executor spends minutes optimising the unrolled graph; this one does not
        return torch.jit.optimized_execution(False)

    def _annealing(self, epoch: int) -> float:
        return _ramp(epoch, self.config.min_annealing, self.config.annealing_epochs)

    def _temper(self, epoch: int) -> float:
        if self.config.mode == "rewards-only":
            return 1.0
        return _ramp(epoch, self.config.temper_start, self.config.temper_epochs)

    def _set_clamp(self, epoch: int) -> None:
        on = epoch < self.config.clamp_epochs
        if self.config.mode == "rewards-only":
            self.model.set_variance_clamp(on, parts=("reward",))
        else:
            self.model.set_variance_clamp(on)
            self.guide.set_variance_clamp(on)

    def _set_frozen(self, epoch: int) -> None:
        """Hold the model (``freeze_model_epochs``) or its transition (``freeze_transition_epochs``)
        at the start; a prior that is not learned stays fixed throughout."""
        if self.config.mode == "rewards-only":
            return
        model_on = epoch >= self.freeze_model_epochs
        for name, p in self.model.named_parameters():
            if name.startswith("prior_"):
                p.requires_grad_(model_on and self.model_config.learn_prior)
            elif name.startswith("transition."):
                p.requires_grad_(model_on and epoch >= self.config.freeze_transition_epochs)
            else:
                p.requires_grad_(model_on)

    def _params_finite(self) -> bool:
        return all(torch.isfinite(p).all() for p in list(self.model.parameters()) + list(self.guide.parameters()))

    def state(self) -> dict:
        return {
            "seed": self.seed,
            "mode": self.config.mode,
            "model_config": self.model_config.to_dict(),
            "guide_config": self.guide_config.to_dict(),
            "train_config": self.config.to_dict(),
            "model_state": {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()},
            "guide_state": {k: v.detach().cpu().clone() for k, v in self.guide.state_dict().items()},
            "optim_state": self.optim.get_state(),
            "epoch": self.epoch,
            "step": self.step,
            "history": self.history,
            "best_heldout": self.best_heldout,
            "stale_epochs": self.stale_epochs,
            "elapsed_s": self.elapsed_s,
            "stop_reason": self.stop_reason,
            "sampler": self.sampler.state_dict(),
            "rng": capture_rng_state(),
            "pretrained": self.pretrained_path,
            "init_config": self.init_config.to_dict(),
            "grid_config": self.grid_config.to_dict(),
            "init_report": self.init_report,
            "data": {k: self.train_data.metadata.get(k) for k in ("seed", "policy", "env")}
            | {"episodes": self.train_data.n_episodes + self.heldout_data.n_episodes},
            "metadata": run_metadata(self.seed, self.config.to_dict(), model=self.model_config.to_dict(), guide=self.guide_config.to_dict(),
                                     init=self.init_config.to_dict(), grid=self.grid_config.to_dict()),
        }

    def save(self) -> None:
        if not self._params_finite():
            raise NonFiniteLossError(f"parameters are not finite at epoch {self.epoch}; {self.out} was not overwritten")
        save_checkpoint(self.out, CHECKPOINT_KIND, self.state())

    def _restore(self, ck: dict) -> None:
        self.model.load_state_dict(ck["model_state"])
        self.guide.load_state_dict(ck["guide_state"])
        self.optim.set_state(ck["optim_state"])
        self.epoch, self.step = ck["epoch"], ck["step"]
        self.history = list(ck["history"])
        self.best_heldout, self.stale_epochs = ck["best_heldout"], ck["stale_epochs"]
        self.elapsed_s = ck["elapsed_s"]
        self.sampler.load_state_dict(ck["sampler"])
        self.init_report = ck.get("init_report")
        restore_rng_state(ck["rng"])

    def _log(self, row: dict, fresh: bool) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "w" if fresh else "a") as f:
            f.write(json.dumps(row) + "\n")

    # ---- the loop ---------------------------------------------------------------------------
    def run(self, max_epochs: int | None = None) -> dict:
        """Train until ``max_epochs`` (default: the config's), the time budget or convergence."""
        c = self.config
        max_epochs = c.max_epochs if max_epochs is None else max_epochs
        _check_finite_data(self.obs, self.act, self.rew)
        n_total, T = self.act.shape
        fresh_log = self.epoch == 0
        t_start = time.perf_counter() - self.elapsed_s
        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            total = max_epochs
            if c.max_steps:  # the step limit may end the run first: size the bar (and its ETA) by it
                total = min(total, self.epoch + max(0, math.ceil((c.max_steps - self.step) / max(1, len(self.sampler)))))
            bar = tqdm(total=total, initial=self.epoch, unit="epoch", dynamic_ncols=True)
        self.stop_reason = None
        # this run's modules own the parameter names (the optimizer keeps its state per tensor)
        pyro.clear_param_store()
        if c.elbo == "jit":  # a compiled loss holds the names of the param store it was traced with
            self.svi = self._make_svi()
        try:
            while self.epoch < max_epochs:
                self._set_clamp(self.epoch)
                self._set_frozen(self.epoch)
                ann = torch.tensor(self._annealing(self.epoch), device=self.device)
                temper = torch.tensor(self._temper(self.epoch), device=self.device)
                losses = []
                for idx in self.sampler:
                    index = torch.as_tensor(idx, device=self.device)
                    args = (self.obs[index], self.act[index], index, ann, temper)
                    if self.rew is not None:
                        args += (self.rew[index],)
                    with self._step_context():
                        loss = self.svi.step(*args, n_total=n_total)
                    self.step += 1
                    if not math.isfinite(loss):
                        raise NonFiniteLossError(
                            f"the loss became {loss} at epoch {self.epoch + 1}, step {self.step}; "
                            f"stopped, and the last good checkpoint {self.out} was kept"
                        )
                    losses.append(loss)
                if not self._params_finite():
                    raise NonFiniteLossError(
                        f"parameters became NaN or infinite at epoch {self.epoch + 1}; stopped, "
                        f"and the last good checkpoint {self.out} was kept"
                    )
                self.epoch += 1
                train_elbo = -float(np.mean(losses)) / (n_total * T)
                held = evaluate_elbo(self.model, self.guide, self.eval_data, seed=self.seed + self.epoch, use_rewards=self.use_rewards)
                self.elapsed_s = time.perf_counter() - t_start
                if not math.isfinite(held):
                    raise NonFiniteLossError(f"the held-out ELBO became {held} at epoch {self.epoch}; the last good checkpoint {self.out} was kept")
                if held > self.best_heldout + c.min_improvement:
                    self.best_heldout, self.stale_epochs = held, 0
                else:
                    self.stale_epochs += 1
                row = {
                    "epoch": self.epoch,
                    "step": self.step,
                    "train_elbo_per_step": train_elbo,
                    "heldout_elbo_per_step": held,
                    "clamped": self.epoch - 1 < c.clamp_epochs,
                    "annealing": float(ann),
                    "likelihood_scale": float(temper),
                    "elapsed_s": round(self.elapsed_s, 2),
                    "seconds_per_step": round(self._svi_seconds() / max(1, self.step), 4),
                }
                self.history.append(row)
                self._log(row, fresh_log)
                fresh_log = False
                if bar is not None:
                    if c.time_budget_s and self.epoch > 0:  # the budget may end the run first: resize the bar (and its ETA)
                        per_epoch = max(self._svi_seconds(), 1e-9) / self.epoch  # the start's minutes are not an epoch's
                        left = math.ceil(max(0.0, c.time_budget_s - self.elapsed_s) / per_epoch)
                        bar.total = min(total, self.epoch + left)
                    bar.update(1)
                    bar.set_postfix(train=f"{train_elbo:.3f}", heldout=f"{held:.3f}", s_step=f"{row['seconds_per_step']:.3f}")
                if c.max_steps and self.step >= c.max_steps:
                    self.stop_reason = f"max_steps ({c.max_steps}) reached"
                elif c.patience and self.stale_epochs >= c.patience:
                    self.stop_reason = f"converged: held-out ELBO did not improve for {c.patience} epochs"
                elif c.time_budget_s and self.elapsed_s >= c.time_budget_s:
                    self.stop_reason = f"time budget of {c.time_budget_s:.0f} s reached"
                if self.stop_reason or self.epoch % c.checkpoint_every == 0:
                    self.save()
                if self.stop_reason:
                    break
            else:
                self.stop_reason = f"max_epochs ({max_epochs}) reached"
            self.save()
        finally:
            if bar is not None:
                bar.close()
        return {
            "epochs": self.epoch,
            "steps": self.step,
            "stop_reason": self.stop_reason,
            "heldout_elbo_per_step": self.history[-1]["heldout_elbo_per_step"] if self.history else None,
            "elapsed_s": self.elapsed_s,
            "seconds_per_step": self._svi_seconds() / max(1, self.step),
            "checkpoint": str(self.out),
            "init": self.init_report,
        }


def _ramp(epoch: int, start: float, epochs: int) -> float:
    """A schedule factor rising linearly from ``start`` at epoch 0 to 1 at ``epochs`` (1 throughout
    if ``epochs`` is 0): KL annealing and deterministic annealing."""
    if epochs == 0:
        return 1.0
    return min(1.0, start + (1.0 - start) * epoch / epochs)


def sleep_term(model: DelipModel, guide: DelipGuide, actions: torch.Tensor, with_rewards: bool = True) -> torch.Tensor:
    """``-log q(s | o, r, a)`` per trajectory ``[B]`` of episodes the model simulates for the action
    sequences ``actions [B, T]``: the sleep phase's loss. Gradients reach the guide only."""
    states, obs, rew = model.simulate(actions, with_rewards=with_rewards and guide.config.reward_input)
    return -guide.log_prob(states, obs, actions, rew)


def fit_guide(
    model: DelipModel, guide: DelipGuide, actions: torch.Tensor, steps: int, batch_size: int = 100, lr: float = 3e-3, with_rewards: bool = True,
    on_step=None,
) -> list[float]:
    """Train only the guide against a fixed model by the sleep objective: each step simulates
    ``batch_size`` episodes for action sequences drawn from ``actions [N, T]`` and maximises
    ``log q`` of their states. Returns the loss per step (nats per time step); ``on_step(loss)`` is
    called after each."""
    opt = torch.optim.Adam(guide.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        act = actions[torch.randint(0, len(actions), (batch_size,))]
        loss = sleep_term(model, guide, act, with_rewards).mean() / act.shape[1]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if on_step is not None:
            on_step(losses[-1])
    return losses


# ---- loading ------------------------------------------------------------------------------------
def load_model_and_guide(path: str | Path, device="cpu") -> tuple[DelipModel, DelipGuide, dict]:
    """``(model, guide, checkpoint dict)`` from a training checkpoint, both in eval mode."""
    ck = load_checkpoint(path, CHECKPOINT_KIND)
    try:
        model, guide = build(ModelConfig.from_saved(ck["model_config"]), GuideConfig(**ck["guide_config"]))
        model.load_state_dict(ck["model_state"])
        guide.load_state_dict(ck["guide_state"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise CheckpointError(f"{path}: not a usable DELIP model checkpoint: {e}") from None
    model.to(device).eval()
    guide.to(device).eval()
    return model, guide, ck


def load_model(path: str | Path, device="cpu") -> DelipModel:
    """The generative model of a training checkpoint, in eval mode (plain-torch methods ready).
    The same as :func:`delip_pyro.model.load_model`, which needs no Pyro."""
    return _load_model(path, device)


# ---- command line -------------------------------------------------------------------------------
def _cmd_train(args: argparse.Namespace) -> int:
    from .cli import CommandError

    data = TrajectoryDataset.load(args.data)
    try:
        trainer = Trainer(
            data,
            args.out,
            args.seed,
            dataclass_from_arguments(ModelConfig, args, prefix="model"),
            dataclass_from_arguments(GuideConfig, args, prefix="guide"),
            dataclass_from_arguments(TrainConfig, args),
            pretrained=args.pretrained,
            resume=args.resume,
            force=args.force,
            progress=not args.no_progress,
            init_config=dataclass_from_arguments(InitConfig, args, prefix="init"),
            grid_config=dataclass_from_arguments(GridEMConfig, args, prefix="grid"),
        )
        summary = trainer.run()
    except (CheckpointError, TrainingError) as e:
        raise CommandError(str(e)) from None
    print(json.dumps(summary, indent=2))
    return 0


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="training dataset (.npz from `delip collect`)")
    p.add_argument("--seed", type=int, required=True, help="random seed")
    p.add_argument("--out", required=True, help="checkpoint file to write (e.g. runs/x/model.pt)")
    p.add_argument("--pretrained", default=None, help="mode rewards-only: the reward-free (pretrain) checkpoint")
    p.add_argument("--resume", action="store_true", help="continue the run stored in --out")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_dataclass_arguments(p, TrainConfig, title="training (SVI)")
    add_dataclass_arguments(p, ModelConfig, prefix="model", title="generative model")
    add_dataclass_arguments(p, GuideConfig, prefix="guide", title="guide")
    add_dataclass_arguments(p, InitConfig, prefix="init", title="start (random, or from a grid-EM fit)")
    add_dataclass_arguments(p, GridEMConfig, prefix="grid", title="grid EM (with --init-method grid-em)")


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="fit the DELIP model and guide with SVI (Full-Env, pretrain, Rewards-Only)")
    add_train_arguments(p)
    p.set_defaults(func=_cmd_train)
