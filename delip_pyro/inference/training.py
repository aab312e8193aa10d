"""SVI training of the DELIP model and guide: Full-Env, reward-free pretraining, Rewards-Only.

One checkpoint file holds model, guide, optimizer state, configs, epoch, history and RNG states;
it is written atomically every ``checkpoint_every`` epochs and at the end, and ``resume`` continues
a run exactly. A non-finite loss or parameter stops the run with :class:`NonFiniteLossError` and
leaves the last good checkpoint as it was.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import pyro
import torch
from pyro import poutine
from pyro.infer import Trace_ELBO
from pyro.optim import Adam, ClippedAdam

from ..checkpoint import capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint
from ..data import BalancedBatchSampler, TrajectoryDataset, data_tensors
from ..errors import TrainingError
from ..io import run_metadata
from .guide import GuideConfig
from .init.grid_em import GridEMConfig
from .init.exact_guide import GridPosterior, exact_log_likelihood, exact_log_likelihoods, exact_start_log_posteriors, latent_grid
from .init.start import InitConfig, InitializationError, initialize_from_grid_em
from .loading import CHECKPOINT_KIND, build
from .model import ModelConfig
from .init.grid_hmm import posterior_cells
from .objectives import auxiliary_svi, elbo_svi, evaluate_elbo, exact_posterior_svi, grid_reverse_kl, ramp, sleep_term
from .reward_states import PathGuide, PathScore, posterior_paths


class NonFiniteLossError(TrainingError):
    """The loss or a parameter became NaN or infinite; the last good checkpoint is kept."""


class DivergenceError(TrainingError):
    """The held-out ELBO kept falling while the model's exact likelihood fell; the last good checkpoint is kept."""


@dataclass(frozen=True)
class TrainConfig:
    """SVI settings. Paper: Adam, batch 100, 5 reward bins, clamp 1,000 epochs. Measured here
    (docs/findings.md#what-the-random-start-learns): lr 3e-3 and KL annealing over 20 epochs from 0.1 gave
    the transition the right action structure within minutes, where lr 1e-3 without annealing did
    not (lr 1e-2 was unstable)."""

    mode: Literal["full", "pretrain", "rewards-only"] = "full"
    max_epochs: int = 10000
    # stop at the first epoch end with at least this many SVI steps; 0: none; None: by the mode
    # (step_limit). 400 ends joint SVI after the grid-EM start while it still refines the model: about 6
    # epochs of 8,000 episodes, after which the position's R^2 fell with earlier guides
    # (docs/findings.md#does-joint-svi-keep-the-model); with today's, 800 raise the likelihood but widen
    # the guide's gap on 3 seeds of 6 and bend the second layout's seed 1 (docs/findings.md#the-default-at-800-steps).
    # 800 for the Rewards-Only reward fit, which at 400 had not converged and planned 4-11 points worse
    # (docs/findings.md#does-longer-training-change-a-cell). `delip train` drops it when --max-epochs
    # or --time-budget-s is given
    max_steps: int | None = None
    time_budget_s: float = 0.0  # wall-clock budget in seconds (a safety net: it makes results load-dependent); 0: none
    batch_size: int = 100
    n_bins: int = 5  # balanced mini-batches over return bins (the paper's sampler)
    # "none": the balanced batches as drawn (the paper's), so the rare bins' few episodes weigh as much
    # as the common bins' many; "stratified": each episode weighted by its bin's share of the data over
    # its share of the batch, so every step's ELBO is an unbiased estimate of the whole data's. With
    # the start's own variances it kept every door on 7 seeds of 7; after the default's start it
    # repaired one seed and bent another (docs/findings.md#the-papers-balanced-batches)
    batch_weights: Literal["none", "stratified"] = "none"
    # Adam's step size. None: by the start, as resolve_schedule says: 3e-4 after a grid-em start (at 3e-3
    # joint SVI bent the start's geometry within 72 steps on 3 seeds of 5, docs/findings.md#seeds-2-4-the-doors-go-in-the-first-epoch),
    # 3e-3 after a random one and for Rewards-Only
    lr: float | None = None
    # the guide's own step size (None: lr); a faster guide did not close the gap and bent the
    # model sooner (docs/findings.md#seeds-2-4-the-doors-go-in-the-first-epoch)
    guide_lr: float | None = None
    beta1: float = 0.9
    beta2: float = 0.999
    clip_norm: float = 10.0  # ClippedAdam's gradient-norm clip; 0: plain Adam, no clipping
    lr_decay: float = 1.0  # ClippedAdam's per-step learning-rate decay
    # the model's own per-step decay on top of lr_decay (ClippedAdam's lrd; the guide's step keeps
    # lr_decay alone), so joint training ends with a settling model the guide can catch up with
    # (docs/findings.md#the-teachers-weight-and-a-settling-model)
    model_lr_decay: float = 1.0
    weight_decay: float = 0.0
    # epochs with every log-variance clamped (see ModelConfig.clamp_mode). None: by the start, as
    # resolve_schedule says (the paper's 1,000 after a random start; none after a grid-em one)
    clamp_epochs: int | None = None
    # epochs with the transition's (and the guide's steps') variance clamped. None: as clamp_epochs
    # (held for the whole run after a grid-em start, the position drifted faster:
    # docs/findings.md#does-joint-svi-keep-the-model)
    transition_clamp_epochs: int | None = None
    # epochs at the start with the transition held at its initial values, so the observation and
    # reward maps form around a latent that already moves with the actions ("map first"; needs
    # nonzero ModelConfig.init_action_offset). 0: off. Measured (docs/findings.md#what-the-random-start-learns):
    # with it the transition found left/right opposite with steps near the position's scale
    freeze_transition_epochs: int = 10
    # epochs at the start with the whole model held, only the guide learning. None: none (joint
    # training from the first epoch; docs/findings.md#does-joint-svi-keep-the-model)
    freeze_model_epochs: int | None = None
    # epochs after joint training stops (by max_epochs, the step limit, patience or the time budget)
    # with the model held and the guide alone learning, so that it catches up with the model it ends
    # with (docs/findings.md#a-final-phase-of-the-guide-alone). None ("auto"): AUTO_FINAL_GUIDE_EPOCHS (2)
    # after a grid-em start where the teacher applies (what was measured), else 0; a resumed run keeps
    # its own. 0: none, the run ends in joint training
    final_guide_epochs: int | None = None
    # the exact messages' weight beside the ELBO in those epochs; 0, the guide by its ELBO alone, left
    # the narrowest gap (docs/findings.md#a-final-phase-of-the-guide-alone)
    final_teacher_weight: float = 0.0
    # in those epochs, the score term of q(s_1)'s regions taken against each training episode's exact
    # log-likelihood under the held model (a 1-D grid, once when the phase starts), which the draw does
    # not change, so the gradient keeps its mean and loses variance
    # (docs/findings.md#a-baseline-for-the-first-steps-score-term); "exact" needs that score term
    # (GuideConfig.start_gradient "regions"). "none" (against 0) is the default: "exact" raised the
    # second layout's guide R^2 but widened the task layout's gap
    final_score_baseline: Literal["exact", "none"] = "none"
    # in those epochs, this weight times KL(q(s_1) || p(s_1 | episode)) beside the ELBO, both on the
    # grid: the held model's exact posterior of the first state for every training episode once when the
    # phase starts, the guide's q(s_1) of the ELBO's own batch. Exact where the ELBO's draws see a start
    # the episode rules out only by chance. 0 (none) is the default: 10 narrowed the second layout's gap
    # on every seed and changed the task layout's little (its seed 1's R^2 fell to 0.947); 0.1-0.8 minutes a run
    # (docs/findings.md#the-first-steps-reverse-kl)
    final_start_kl: float = 0.0
    # epochs at the start with the observation and reward means held (their nets' hidden layers and
    # the mean rows of their last layers), while their variances, the transition and the guide learn.
    # 0: off. Measured (docs/findings.md#holding-the-maps): held throughout, joint SVI kept every
    # door on seeds where training the means bends them
    hold_maps_epochs: int = 0
    # KL annealing: latent sites scaled from min_annealing to 1; 0: off. None: by the start (20 after a
    # random start; none after a grid-em one, whose guide already matches the model's posterior)
    annealing_epochs: int | None = None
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
    # stop when the held-out ELBO has fallen this many epochs in a row and (1-D latents) the model's exact
    # held-out log-likelihood is more than divergence_tolerance nats per step below the last
    # checkpoint's; checkpoints wait while it falls. 0: never. The tolerance keeps a few held-out
    # episodes' noise from stopping a small dataset's run, whose epochs are single steps
    divergence_epochs: int = 5
    divergence_tolerance: float = 0.1
    checkpoint_every: int = 10
    # the objective: "trace" (Trace_ELBO), "jit" (its compiled twin) or "iwae": RenyiELBO with alpha 0,
    # the importance-weighted bound of iwae_particles guide draws per trajectory
    elbo: Literal["trace", "jit", "iwae"] = "trace"
    iwae_particles: int = 4
    # how the guide learns: "elbo" = the ELBO's own guide gradient (the paper's); "sleep" = the sleep
    # phase of wake-sleep (maximise log q of trajectories the current model simulates for the batch's
    # actions; the model still learns by Trace_ELBO); "both" = their sum. Measured
    # (docs/findings.md#is-the-guide-the-bottleneck): with the true model fixed, "sleep" infers position far
    # better; in joint training it did not help.
    guide_objective: Literal["elbo", "sleep", "both"] = "elbo"
    sleep_weight: float = 1.0  # weight of the sleep term for "both" (unused by "sleep": that term alone trains the guide)
    # where the model's gradient takes its states (not Rewards-Only): "guide", the ELBO of the amortised
    # guide (the paper's); "exact" (1-D latents): a path per episode from the model's exact grid posterior
    # at every step, so the model follows its exact likelihood's gradient, and the amortised guide
    # learns log q of the same paths (docs/findings.md#seeds-2-4-the-doors-go-in-the-first-epoch)
    model_states: Literal["guide", "exact"] = "guide"
    # epochs at the start taken as model_states "exact" (1-D latents), before model_states' own: the
    # model follows its exact likelihood while the guide learns the exact paths, then the ELBO takes over
    exact_states_epochs: int = 0
    # how the amortised guide learns while the model's gradient is at exact paths: "paths", log q of
    # those paths (the forward KL); "elbo", the guide's ELBO gradient with the model held in that term
    # (the reverse KL, the paper's guide objective), so the model follows its exact likelihood alone
    # "both": their sum, so the ELBO's fit is also pulled to cover every exact path (a guide that
    # commits to a wrong start pays for it in every later step: docs/findings.md#the-transitions-walls)
    exact_guide: Literal["paths", "elbo", "both"] = "paths"
    # while the ELBO trains model and guide (model_states "guide"), the guide's messages also learn the
    # current model's exact grid messages, the exact start's forward KL kept up as the model moves:
    # teacher_weight times their cross-entropy per step beside the ELBO, on teacher_episodes training
    # episodes drawn anew, and their messages recomputed, at each epoch's start (1-D latents, the
    # smoother guide). A guide refitted to a trained model placed the robot better than the jointly
    # trained one (docs/findings.md#the-exact-messages-as-a-teacher); 0: the ELBO alone. None ("auto"):
    # AUTO_TEACHER_WEIGHT where it applies (resolved()), which with the 32-unit BiLSTM kept the guide
    # with its sharper model (docs/findings.md#the-bilstms-size-and-the-sleep-term), else 0
    teacher_weight: float | None = None
    teacher_episodes: int = 1000
    # Rewards-Only: where the reward net learns. "posterior": at paths drawn once per episode from the
    # pretrained model's own reward-free posterior (exact on a grid for a 1-D latent, the particle
    # smoother otherwise), reward_paths of them; "guide": at the pretrained guide's states
    # (docs/findings.md#where-rewards-only-learns-the-reward)
    reward_states: Literal["posterior", "guide"] = "posterior"
    reward_paths: int = 16
    # "posterior": draw the paths anew every this many SVI steps (at an epoch's end) from the posterior
    # given the rewards too, under the reward net learned so far (Monte Carlo EM); 0: the reward-free
    # posterior's paths throughout
    reward_redraw_steps: int = 50
    # the first redraw waits until this many SVI steps have fitted the reward at the reward-free paths
    # (half the default 800; a shorter fit never redraws): EM then starts from a reward fitted to every
    # mode of a reward-free posterior that cannot tell two doors apart, not from a barely trained one
    # that may lock onto the wrong one (docs/findings.md#the-moved-goal-and-the-reward-fits-em)
    reward_redraw_after: int = 400
    num_threads: int = 1
    device: str = "cpu"
    pyro_validation: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("full", "pretrain", "rewards-only"):
            raise ValueError(f"mode must be full, pretrain or rewards-only, got {self.mode!r}")
        if self.elbo not in ("trace", "jit", "iwae"):
            raise ValueError(f"elbo must be 'trace', 'jit' or 'iwae', got {self.elbo!r}")
        if self.guide_objective not in ("sleep", "elbo", "both"):
            raise ValueError(f"guide_objective must be 'sleep', 'elbo' or 'both', got {self.guide_objective!r}")
        if self.guide_objective != "elbo" and self.elbo != "trace":
            raise ValueError("guide_objective 'sleep' or 'both' needs elbo 'trace' (only Trace_ELBO hosts the sleep term)")
        if self.batch_weights not in ("none", "stratified"):
            raise ValueError(f"batch_weights must be 'none' or 'stratified', got {self.batch_weights!r}")
        if self.batch_weights == "stratified" and self.elbo == "jit":
            raise ValueError("batch_weights 'stratified' needs elbo 'trace' or 'iwae' (a compiled loss would keep the first batch's weights)")
        if self.model_states not in ("guide", "exact"):
            raise ValueError(f"model_states must be 'guide' or 'exact', got {self.model_states!r}")
        if self.model_states == "exact" and (self.guide_objective != "elbo" or self.elbo != "trace"):
            raise ValueError("model_states 'exact' needs elbo 'trace' and guide_objective 'elbo' (the exact paths train the guide)")
        if self.exact_guide not in ("paths", "elbo", "both"):
            raise ValueError(f"exact_guide must be 'paths', 'elbo' or 'both', got {self.exact_guide!r}")
        if self.exact_guide != "paths" and self.model_states != "exact" and not self.exact_states_epochs:
            raise ValueError(f"exact_guide {self.exact_guide!r} needs model_states 'exact' or exact_states_epochs > 0 (it is how the guide learns in that phase)")
        if self.teacher_weight is not None and self.teacher_weight < 0:
            raise ValueError(f"teacher_weight must be >= 0 (or None: auto), got {self.teacher_weight}")
        if self.teacher_episodes < 1:
            raise ValueError(f"teacher_episodes must be >= 1, got {self.teacher_episodes}")
        if self.teacher_weight and not self._elbo_trains_the_guide():
            raise ValueError("teacher_weight > 0 needs elbo 'trace', guide_objective 'elbo', model_states 'guide' and a mode "
                             f"that trains the guide (got elbo {self.elbo!r}, guide_objective {self.guide_objective!r}, "
                             f"model_states {self.model_states!r}, mode {self.mode!r})")
        if self.reward_states not in ("posterior", "guide"):
            raise ValueError(f"reward_states must be 'posterior' or 'guide', got {self.reward_states!r}")
        if not self.sleep_weight > 0:
            raise ValueError(f"sleep_weight must be > 0, got {self.sleep_weight}")
        for name in ("max_epochs", "batch_size", "n_bins", "checkpoint_every", "num_threads", "eval_episodes", "reward_paths", "iwae_particles"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("freeze_model_epochs", "clamp_epochs", "transition_clamp_epochs", "annealing_epochs", "final_guide_epochs"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 or None (by the start), got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0 or None (by the mode), got {self.max_steps}")
        for name in ("reward_redraw_steps", "reward_redraw_after", "divergence_epochs", "divergence_tolerance", "freeze_transition_epochs", "hold_maps_epochs", "exact_states_epochs", "temper_epochs", "patience", "time_budget_s", "clip_norm", "weight_decay"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.temper_start <= 1:
            raise ValueError(f"temper_start must be in (0, 1], got {self.temper_start}")
        if self.lr is not None and not self.lr > 0:
            raise ValueError(f"lr must be > 0 or None (by the start), got {self.lr}")
        if not 0 < self.model_lr_decay <= 1:
            raise ValueError(f"model_lr_decay must be in (0, 1] (a per-step factor), got {self.model_lr_decay}")
        if self.model_lr_decay != 1 and not self.clip_norm > 0:
            raise ValueError("model_lr_decay needs clip_norm > 0 (the decay is ClippedAdam's; plain Adam has none)")
        if self.final_guide_epochs and self.mode == "rewards-only":
            raise ValueError("final_guide_epochs needs a mode that trains the guide (Rewards-Only holds it)")
        if self.final_score_baseline not in ("exact", "none"):
            raise ValueError(f"final_score_baseline must be 'exact' or 'none', got {self.final_score_baseline!r}")
        if self.final_teacher_weight < 0:
            raise ValueError(f"final_teacher_weight must be >= 0, got {self.final_teacher_weight}")
        if not self.final_start_kl >= 0:
            raise ValueError(f"final_start_kl must be >= 0, got {self.final_start_kl}")
        if self.final_start_kl and not self._elbo_trains_the_guide():
            raise ValueError("final_start_kl > 0 needs elbo 'trace', guide_objective 'elbo', model_states 'guide' and a mode that trains the guide")
        if self.final_teacher_weight and self.final_guide_epochs == 0:
            raise ValueError("final_teacher_weight > 0 needs final_guide_epochs > 0 (it is the weight in those epochs)")
        if self.final_teacher_weight and not self._elbo_trains_the_guide():
            raise ValueError("final_teacher_weight > 0 needs elbo 'trace', guide_objective 'elbo', model_states 'guide' and a mode that trains the guide")
        if self.guide_lr is not None and not self.guide_lr > 0:
            raise ValueError(f"guide_lr must be > 0 or None (the model's lr), got {self.guide_lr}")
        if not 0 < self.holdout_fraction < 1:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}")

    def to_dict(self) -> dict:
        return asdict(self)

    def _elbo_trains_the_guide(self) -> bool:
        """Whether Trace_ELBO alone trains the guide, at its own states (what the teacher is added to)."""
        return self.guide_objective == "elbo" and self.elbo == "trace" and self.model_states == "guide" and self.mode != "rewards-only"

    def teacher_applies(self, latent_dim: int, combiner: str) -> bool:
        """Whether the exact messages can teach this run's guide: a 1-D latent (a grid), the smoother
        guide (its messages), and the ELBO training the guide at its own states in every epoch."""
        return latent_dim == 1 and combiner == "smoother" and self._elbo_trains_the_guide() and not self.exact_states_epochs

    def resolved(self, latent_dim: int, combiner: str, saved: dict | None = None, grid_start: bool = True) -> "TrainConfig":
        """This configuration with ``teacher_weight`` and ``final_guide_epochs`` None made concrete: a
        resumed run's ``saved`` values, else where :meth:`teacher_applies` AUTO_TEACHER_WEIGHT and
        (after a grid-em start, ``grid_start``) AUTO_FINAL_GUIDE_EPOCHS, else 0."""
        out, applies = self, self.teacher_applies(latent_dim, combiner)
        if out.teacher_weight is None:
            weight = float(saved.get("teacher_weight") or 0.0) if saved is not None else AUTO_TEACHER_WEIGHT if applies else 0.0
            out = replace(out, teacher_weight=weight)
        if out.final_guide_epochs is None:
            n = int(saved.get("final_guide_epochs") or 0) if saved is not None else AUTO_FINAL_GUIDE_EPOCHS if applies and grid_start else 0
            if not n and self.final_teacher_weight:
                raise ValueError("final_teacher_weight > 0 needs final epochs of the guide alone, and final_guide_epochs auto gives none "
                                 "here (only after a grid-em start where the teacher applies): pass --final-guide-epochs N")
            out = replace(out, final_guide_epochs=n)
        return out

    def step_limit(self) -> int:
        """``max_steps`` made concrete: by the mode when None (800 SVI steps for Rewards-Only, 400 otherwise); 0: none."""
        if self.max_steps is not None:
            return self.max_steps
        return 800 if self.mode == "rewards-only" else 400

    def stopping_rule(self) -> str:
        """One line saying when training stops (whichever limit comes first) and how to change it."""
        limits = [f"{self.max_epochs:,} epochs"]
        if self.step_limit():
            limits.insert(0, f"{self.step_limit():,} SVI steps")
        if self.time_budget_s:
            limits.append(f"{self.time_budget_s:,.0f} s")
        if self.patience:
            limits.append(f"{self.patience} epochs without a better held-out ELBO")
        rule = limits[0] if len(limits) == 1 else f"{', '.join(limits[:-1])} or {limits[-1]}, whichever comes first"
        n = self.final_guide_epochs
        final = ("" if n == 0 else f"; then {AUTO_FINAL_GUIDE_EPOCHS if n is None else n} epoch{'' if n == 1 else 's'} of the guide alone"
                 + (" after a grid-em start" if n is None else ""))
        flags = "--max-epochs / --max-steps / --time-budget-s" + (" / --final-guide-epochs" if final else "")
        return f"training stops at {rule}{final} (override with {flags})"


@dataclass(frozen=True)
class Schedule:
    """A run's resolved schedule: until which epoch (exclusive) each part is held or clamped."""

    model_held_until: int
    transition_held_until: int
    clamp_until: int
    transition_clamp_until: int
    annealing_epochs: int
    lr: float
    guide_lr: float | None = None  # None: lr
    model_lr_decay: float = 1.0  # the model's step times this after every step (TrainConfig.model_lr_decay)
    final_guide_epochs: int = 0  # epochs of the guide alone after joint training stops (TrainConfig.final_guide_epochs)
    final_teacher_weight: float = 0.0  # the exact messages' weight in those epochs (TrainConfig.final_teacher_weight)
    final_score_baseline: str = "none"  # what q(s_1)'s score term is taken against in them (TrainConfig.final_score_baseline)
    final_start_kl: float = 0.0  # the weight of q(s_1)'s exact reverse KL in them (TrainConfig.final_start_kl)
    maps_held_until: int = 0  # the observation and reward means (TrainConfig.hold_maps_epochs)
    exact_states_until: int = 0  # the model's gradient at exact posterior paths (TrainConfig.exact_states_epochs)
    exact_throughout: bool = False  # ... in every epoch (TrainConfig.model_states "exact")
    exact_guide: str = "paths"  # how the guide learns meanwhile (TrainConfig.exact_guide)
    teacher_weight: float = 0.0  # the exact messages' weight beside the ELBO in the guide's loss (TrainConfig.teacher_weight)
    teacher_episodes: int = 0  # ... on this many training episodes, drawn anew each epoch

    def describe(self) -> str:
        """One line for the training log: which parts train, and which variances are clamped, when."""
        def span(n):
            return "none" if n <= 0 else f"epochs 1-{n}"

        optional = "" if self.maps_held_until <= 0 else f"observation and reward means held: {span(self.maps_held_until)}; "
        if self.exact_throughout or self.exact_states_until > 0:
            by = {"paths": "log q of those paths", "elbo": "its ELBO, the model held in that term",
                  "both": "its ELBO, the model held in that term, and log q of those paths"}[self.exact_guide]
            when = "every epoch" if self.exact_throughout else span(self.exact_states_until)
            optional += f"the model's gradient at exact posterior paths: {when} (the guide learns by {by}); "
        if self.teacher_weight:
            optional += (f"the guide's messages also learn the model's exact messages (weight {self.teacher_weight:g}, "
                         f"{self.teacher_episodes:,} episodes recomputed each epoch): every epoch; ")
        return (f"model held: {span(self.model_held_until)}; transition held: {span(self.transition_held_until)}; {optional}"
                f"variances clamped: {span(self.clamp_until)}; transition's variance clamped: {span(self.transition_clamp_until)}; "
                f"KL annealing: {span(self.annealing_epochs)}; the guide trains in every epoch; lr {self.lr:g}"
                + ("" if self.guide_lr is None else f", the guide's {self.guide_lr:g}")
                + ("" if self.model_lr_decay == 1 else f"; the model's lr times {self.model_lr_decay:g} a step ({self.model_lr_decay ** 400:.2g} by step 400)")
                + ("" if not self.final_guide_epochs else f"; then {self.final_guide_epochs} epoch{'' if self.final_guide_epochs == 1 else 's'} of the guide alone, the model held, "
                   + ("by its ELBO" if not self.final_teacher_weight else f"by its ELBO and the exact messages (weight {self.final_teacher_weight:g})")
                   + ("" if self.final_score_baseline != "exact" else ", q(s_1)'s score term against each episode's exact log-likelihood")
                   + ("" if not self.final_start_kl else f", beside q(s_1)'s exact reverse KL (weight {self.final_start_kl:g})")))

    def to_dict(self) -> dict:
        return asdict(self)


def resolve_schedule(config: TrainConfig, init_method: str) -> Schedule:
    """The settings left to the start (None) made concrete: after a grid-em start, joint training with
    every variance free and no annealing; after a random one, the paper's clamp and annealing."""
    grid = init_method == "grid-em"

    def pick(value, after_grid, after_random):
        return value if value is not None else (after_grid if grid else after_random)

    clamp = pick(config.clamp_epochs, 0, 1000)
    return Schedule(
        model_held_until=pick(config.freeze_model_epochs, 0, 0),
        transition_held_until=max(pick(config.freeze_model_epochs, 0, 0), config.freeze_transition_epochs),
        clamp_until=clamp,
        transition_clamp_until=pick(config.transition_clamp_epochs, 0, clamp),
        annealing_epochs=pick(config.annealing_epochs, 0, 20),
        lr=pick(config.lr, 3e-4, 3e-3),
        guide_lr=config.guide_lr,
        model_lr_decay=config.model_lr_decay,
        final_guide_epochs=config.final_guide_epochs or 0,  # None (auto) is resolved by TrainConfig.resolved
        final_teacher_weight=config.final_teacher_weight,
        final_score_baseline=config.final_score_baseline,
        final_start_kl=config.final_start_kl,
        maps_held_until=config.hold_maps_epochs,
        exact_states_until=config.exact_states_epochs,
        exact_throughout=config.model_states == "exact",
        exact_guide=config.exact_guide,
        teacher_weight=config.teacher_weight,
        teacher_episodes=config.teacher_episodes,
    )


# the exact messages' weight when teacher_weight is None and the teacher applies
# (docs/findings.md#the-bilstms-size-and-the-sleep-term)
AUTO_TEACHER_WEIGHT = 0.3
# the final epochs of the guide alone when final_guide_epochs is None, after a grid-em start where the
# teacher applies (docs/findings.md#a-final-phase-of-the-guide-alone)
AUTO_FINAL_GUIDE_EPOCHS = 2


def _check_final_terms(config: TrainConfig, guide_config: GuideConfig) -> None:
    """Refuse ``final_score_baseline`` "exact" where there are no final epochs or, with the resolved
    ``guide_config``, no score term of ``q(s_1)``'s regions to take it against; and ``final_start_kl``
    without final epochs."""
    applies = bool(config.final_guide_epochs) and guide_config.combiner == "smoother" and guide_config.start_gradient == "regions"
    if config.final_score_baseline == "exact" and not applies:
        raise TrainingError("--final-score-baseline exact needs final epochs of the guide alone (--final-guide-epochs) and the "
                            "smoother guide's q(s_1) with the regions' score term (--guide-start-gradient regions, a 1-D latent)")
    if config.final_start_kl and not config.final_guide_epochs:
        raise TrainingError("--final-start-kl needs final epochs of the guide alone (--final-guide-epochs)")


# what Rewards-Only may change: the rewards (where the goal is and what it and the walls pay)
REWARD_FIELDS = ("goal_door", "goal_reward", "wall_penalty", "horizon", "gamma")


def _check_pretrained(pre: dict, path, data: TrajectoryDataset) -> None:
    """Refuse a Rewards-Only start whose checkpoint ``path`` is not a reward-free model of the
    rewarded data's environment (the same corridor, doors and noise; the rewards may differ)."""
    if pre.get("guide_config", {}).get("reward_input"):
        raise TrainingError(f"{path}: its guide reads rewards (a mode {pre.get('mode', 'full')!r} checkpoint); "
                            "Rewards-Only starts from a reward-free model: train one with --mode pretrain")
    saved = (pre.get("data") or {}).get("env")
    if saved is None:
        return
    ours = data.env_config.to_dict()
    differ = [k for k in ours if k not in REWARD_FIELDS and k in saved and _as_tuple(saved[k]) != _as_tuple(ours[k])]
    if differ:
        what = ", ".join(f"{k} {saved[k]} there, {ours[k]} in the rewarded data" for k in differ)
        raise TrainingError(f"{path}: was pretrained on another environment ({what}); "
                            "Rewards-Only needs the pretraining's environment, with only the rewards changed")


def _as_tuple(v):
    return tuple(v) if isinstance(v, (list, tuple)) else v


def _check_finite_data(obs, act, rew) -> None:
    """Refuse training data holding NaN or infinite observations or rewards."""
    for name, x in (("observations", obs), ("rewards", rew)):
        if x is not None and not torch.isfinite(x).all():
            idx = torch.nonzero(~torch.isfinite(x))[0].tolist()
            raise NonFiniteLossError(f"the training data's {name} contain NaN or infinite values (first at {idx})")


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
        self._batch_weights = None  # the SVI step's per-episode weights [B] (batch_weights "stratified")
        self.out = Path(out)
        self.seed = seed
        self.progress = progress
        self.log_path = Path(log_path) if log_path else self.out.with_name(self.out.name + ".log.jsonl")
        torch.set_num_threads(config.num_threads)
        pyro.enable_validation(config.pyro_validation)
        self._check_request(data, pretrained, resume, force)
        resumed = load_checkpoint(self.out, CHECKPOINT_KIND) if resume else None
        pre = load_checkpoint(pretrained, CHECKPOINT_KIND) if resumed is None and config.mode == "rewards-only" else None
        self._set_configs(data, resumed, pre, pretrained, model_config, guide_config, init_config, grid_config)
        self._build_networks(pre)
        self._mask_held_means()
        self._prepare_data(data)
        self.path_guide = self.heldout_paths = self.path_score = None  # path_score: the held-out paths' scorer
        if config.mode == "rewards-only":
            self._hold_all_but_the_reward_net()
            if config.reward_states == "posterior":
                self._draw_posterior_paths()
        self.optim = self._make_optim()
        self._reset_progress()
        if resumed is None and self.init_config.method == "grid-em":
            self._initialize_and_score()
        pyro.clear_param_store()
        if resumed is not None:
            self._restore(resumed)
        self.svi = self._make_svi()

    # ---- setting up -------------------------------------------------------------------------
    def _check_request(self, data: TrajectoryDataset, pretrained, resume: bool, force: bool) -> None:
        """Refuse an output, a mode or a device that this run cannot use, before any work."""
        config = self.config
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
                raise TrainingError("mode 'rewards-only' needs --pretrained CKPT (a checkpoint of mode pretrain)")
        self.device = torch.device(config.device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise TrainingError("--device cuda was asked for, but no CUDA device is available")

    def _set_configs(self, data: TrajectoryDataset, resumed: dict | None, pre: dict | None, pretrained, model_config, guide_config,
                     init_config, grid_config) -> None:
        """The model's, guide's and start's settings: a resumed run's own, the pretrained model's
        (Rewards-Only), or the given ones with the data's sizes; and how long the model is held."""
        if resumed is not None:
            if resumed["seed"] != self.seed:
                raise TrainingError(f"{self.out}: was trained with seed {resumed['seed']}, not {self.seed}")
            model_config = ModelConfig.from_saved(resumed["model_config"])
            guide_config = GuideConfig.from_saved(resumed["guide_config"])
            self.pretrained_path = resumed.get("pretrained")
            init_config, grid_config = self._saved_start(resumed)
        elif pre is not None:
            model_config = ModelConfig.from_saved(pre["model_config"])
            guide_config = GuideConfig.from_saved(pre["guide_config"])
            self.pretrained_path = str(pretrained)
        else:
            model_config = replace(model_config or ModelConfig(), obs_dim=data.obs_dim, n_actions=data.n_actions)
            guide_config = guide_config or GuideConfig()
            if self.config.mode == "pretrain" and guide_config.reward_input:
                guide_config = GuideConfig(**dict(guide_config.to_dict(), reward_input=False))
            self.pretrained_path = None
        if (model_config.obs_dim, model_config.n_actions) != (data.obs_dim, data.n_actions):
            raise TrainingError(f"the model is of a task with {model_config.obs_dim} signals and {model_config.n_actions} actions, "
                                f"the data of one with {data.obs_dim} and {data.n_actions}")
        if pre is not None:
            _check_pretrained(pre, pretrained, data)
        if self.config.elbo == "jit" and guide_config.uses_model_move:
            raise TrainingError("--elbo jit cannot trace a guide whose move is the model's (--guide-move model); use --elbo trace")
        if guide_config.start_gradient == "auto" and self.config.elbo != "trace":  # only Trace_ELBO reads a score function
            guide_config = replace(guide_config, start_gradient="pathwise")
        if guide_config.start_gradient == "regions" and self.config.elbo != "trace":
            raise TrainingError(f"--guide-start-gradient regions needs --elbo trace (Trace_ELBO reads its score function), got {self.config.elbo!r}")
        if (self.config.model_states == "exact" or self.config.exact_states_epochs) and model_config.latent_dim != 1:
            raise TrainingError("--model-states exact and --exact-states-epochs need a 1-D latent (an exact grid posterior)")
        self.init_config, self.grid_config = init_config or InitConfig(), grid_config or GridEMConfig()
        if self.config.mode == "rewards-only":  # the pretrained model is the start
            self.init_config = InitConfig(method="random")
        try:
            self.config = self.config.resolved(model_config.latent_dim, guide_config.combiner, grid_start=self.init_config.method == "grid-em",
                                               saved=None if resumed is None else resumed.get("train_config", {}))
        except ValueError as e:
            raise TrainingError(str(e)) from None
        for name, weight in (("teacher-weight", self.config.teacher_weight), ("final-teacher-weight", self.config.final_teacher_weight),
                             ("final-start-kl", self.config.final_start_kl)):
            if weight and (model_config.latent_dim != 1 or guide_config.combiner != "smoother"):
                raise TrainingError(f"--{name} needs a 1-D latent (an exact grid posterior) and the smoother guide (its messages); "
                                    f"got latent dimension {model_config.latent_dim} and the {guide_config.combiner!r} combiner")
        try:
            guide_config = guide_config.resolved(model_config.latent_dim)
        except ValueError as e:
            raise TrainingError(f"--guide-{e}") from None
        _check_final_terms(self.config, guide_config)
        self.model_config, self.guide_config = model_config, guide_config
        if self.init_config.exact_targets == "messages" and guide_config.combiner != "smoother":
            raise TrainingError(f"--init-exact-targets messages needs the smoother combiner (the {guide_config.combiner!r} guide has no message)")
        self.schedule = resolve_schedule(self.config, self.init_config.method)

    def _saved_start(self, resumed: dict) -> tuple[InitConfig, GridEMConfig]:
        """The start's settings stored in a checkpoint (older checkpoints: the random start)."""
        try:
            init_config = InitConfig.from_saved(resumed.get("init_config", {"method": "random"}))
            grid_config = GridEMConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in resumed.get("grid_config", {}).items()})
        except TypeError as e:
            raise TrainingError(f"{self.out}: its start's settings do not fit this version ({e}); retrain it") from None
        return init_config, grid_config

    def _build_networks(self, pre: dict | None) -> None:
        """The seeded model and guide on the run's device, from the pretrained states if any."""
        torch.manual_seed(self.seed)
        np.random.seed(self.seed)
        self.model, self.guide = build(self.model_config, self.guide_config)
        if pre is not None:
            self.model.load_state_dict(pre["model_state"])
            self.guide.load_state_dict(pre["guide_state"])
        self.model.to(self.device)
        self.guide.to(self.device)

    def _prepare_data(self, data: TrajectoryDataset) -> None:
        """The train / held-out split, the training tensors, the episodes scored each epoch, the sampler."""
        config = self.config
        self.train_data, self.heldout_data = data.split(config.holdout_fraction, seed=self.seed)
        self.use_rewards = config.mode != "pretrain"
        self.obs, self.act, self.rew = data_tensors(self.train_data, self.device, with_rewards=self.use_rewards)
        n_eval = min(config.eval_episodes, self.heldout_data.n_episodes)
        self.eval_data = self.heldout_data.subset(slice(0, n_eval))
        # pretraining ignores rewards, so its batches are uniform (as the paper's footnote says)
        balanced = self.use_rewards and self.train_data.has_rewards
        returns = self.train_data.returns() if balanced else np.zeros(self.train_data.n_episodes)
        self.sampler = BalancedBatchSampler(returns, config.batch_size, config.n_bins, seed=self.seed)

    def _hold_all_but_the_reward_net(self) -> None:
        """Rewards-Only: only the reward net learns (and only it is registered with Pyro)."""
        self.model.train_reward_only = True
        for p in self.model.parameters():
            p.requires_grad_(False)
        for p in self.model.reward.parameters():
            p.requires_grad_(True)
        for p in self.guide.parameters():
            p.requires_grad_(False)

    def _draw_posterior_paths(self, with_rewards: bool = False) -> None:
        """Rewards-Only at the pretrained model's posterior: paths for the training episodes (the
        guide of SVI) and for the episodes scored each epoch, from the reward-free posterior or
        (``with_rewards``) the posterior given the rewards under the reward net so far."""
        self.paths_step = getattr(self, "step", 0)
        n, seed = self.config.reward_paths, self.seed + 7919 * self.paths_step
        obs, act, rew = data_tensors(self.eval_data, self.device, with_rewards=True)
        self.path_guide = PathGuide(posterior_paths(self.model, self.obs, self.act, n, seed=seed, rew=self.rew if with_rewards else None))
        self._hold_out(posterior_paths(self.model, obs, act, n, seed=seed + 1, rew=rew if with_rewards else None), obs, act, rew)

    def _hold_out(self, paths: torch.Tensor, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor) -> None:
        """Keep ``paths [N, M, T, D]`` of the held-out episodes ``obs``, ``act``, ``rew``, with the scorer of each epoch."""
        self.heldout_paths, self.path_score = paths, PathScore(self.model, paths, obs, act, rew)

    def _maybe_redraw_paths(self) -> None:
        """Monte Carlo EM: new paths given the rewards once ``reward_redraw_steps`` steps have passed
        since the last draw, and ``reward_redraw_after`` since the start."""
        every, after = self.config.reward_redraw_steps, self.config.reward_redraw_after
        if self.path_guide is not None and every and self.step - self.paths_step >= every and self.step >= after:
            self._draw_posterior_paths(with_rewards=True)
            self.best_heldout, self.stale_epochs = -math.inf, 0  # new paths, a new held-out score
            if self.config.elbo == "jit":  # a compiled loss keeps the paths it was traced with
                self.svi = self._make_svi()

    def _reset_progress(self) -> None:
        """The counters and records of a run that has not trained yet."""
        self.epoch = 0
        self.step = 0
        self.history: list[dict] = []
        self.best_heldout = -math.inf
        self.stale_epochs = 0
        self.elapsed_s = 0.0
        self.stop_reason = None
        self.init_report = None
        self.falling_epochs = 0
        self.saved_exact = None  # the exact held-out log-likelihood at the last checkpoint (1-D latents)
        self.joint_end = None  # {"epoch", "reason"}: where and why joint training stopped, if a phase of the guide alone follows
        self._episode_log_likelihoods = None  # [N]: the training episodes' exact log-likelihoods, the final epochs' baseline
        self._exact_starts = None  # (grid [G], log p(s_1 | episode) [N, G]) of the training episodes, for final_start_kl

    # ---- pieces -----------------------------------------------------------------------------
    def _svi_seconds(self) -> float:
        """Seconds spent in SVI (the elapsed time less the start's)."""
        return self.elapsed_s - ((self.init_report or {}).get("seconds_total") or 0.0)

    def _initialize_and_score(self) -> None:
        """The grid-EM start, then its exact held-out log-likelihood (1-D), which training should not lower."""
        self._initialize()
        self.init_report["exact_heldout_per_step"] = self._exact_heldout()

    def _initialize(self) -> None:
        """The grid-EM start (:mod:`delip_pyro.inference.init.start`); its time counts against the budget."""
        t0 = time.perf_counter()
        # the start's model and guide have every variance at its clamp (the paper's early training):
        # the guide's start, exact or sleep, was measured so (docs/findings.md#does-the-guide-localise)
        self.model.set_variance_clamp(True)
        self.guide.set_variance_clamp(True)
        try:
            self.init_report = initialize_from_grid_em(
                self.model, self.guide, self.obs, self.act, self.rew, self.init_config, self.grid_config, seed=self.seed, progress=self.progress
            )
        except InitializationError as e:
            raise TrainingError(str(e)) from None
        self.elapsed_s = self.init_report["seconds_total"] = time.perf_counter() - t0

    def _make_optim(self):
        """Pyro's ClippedAdam (plain Adam with ``clip_norm`` 0) with the configured settings; per
        parameter, the guide's (pyro.module "delip_guide") at its own step size and the model's with
        its own decay."""
        c, sch = self.config, self.schedule
        args = {"lr": sch.lr, "betas": (c.beta1, c.beta2), "weight_decay": c.weight_decay}
        if c.clip_norm > 0:
            args = dict(args, clip_norm=c.clip_norm, lrd=c.lr_decay)
        guide_args = args if sch.guide_lr is None else dict(args, lr=sch.guide_lr)
        model_args = args if sch.model_lr_decay == 1 else dict(args, lrd=c.lr_decay * sch.model_lr_decay)
        per_param = args if guide_args is args and model_args is args else (
            lambda name: guide_args if name.startswith("delip_guide") else model_args)
        return ClippedAdam(per_param) if c.clip_norm > 0 else Adam(per_param)

    def _make_svi(self):
        """SVI on the ELBO (beside the exact messages at this epoch's teacher weight), or
        (``guide_objective`` sleep or both) the wake-sleep objective."""
        c = self.config
        self._svi_exact, self._svi_final = self._exact_phase(), self.joint_end is not None
        if self._svi_exact:
            guide_loss = {"paths": self._guide_path_loss, "elbo": self._guide_elbo_loss, "both": self._guide_both_loss}[c.exact_guide]
            # a guide loss that runs the model (its ELBO) is backpropagated into the guide's parameters only
            params = None if c.exact_guide == "paths" else self._guide_params
            return exact_posterior_svi(self._model_fn, self.optim, self._exact_paths, guide_loss, params)
        teacher, start_kl = self._teacher_weight_now(), self._start_kl_now()
        if teacher or start_kl:
            def terms(act, index, n):
                return (teacher * self.teacher_loss(n) if teacher else 0.0) + (start_kl * self.start_kl_loss(index, n) if start_kl else 0.0)

            return auxiliary_svi(self._model_fn, self._guide_fn, self.optim, terms)
        if c.guide_objective != "elbo" and c.mode != "rewards-only":
            guide_fn = self._guide_fn if c.guide_objective == "both" else self._guide_fn_no_grad
            weight = c.sleep_weight if c.guide_objective == "both" else 1.0
            # sleep_loss is looked up at each step, so a replaced one takes effect
            return auxiliary_svi(self._model_fn, guide_fn, self.optim, lambda act, index, n: self.sleep_loss(act, n), weight)
        return elbo_svi(self._model_fn, self._guide_fn, self.optim, jit=c.elbo == "jit", iwae_particles=c.iwae_particles if c.elbo == "iwae" else 0)

    def _teacher_weight_now(self) -> float:
        """The exact messages' weight in this epoch: ``final_teacher_weight`` in the final epochs of the
        guide alone, else ``teacher_weight``."""
        return self.config.final_teacher_weight if self.joint_end is not None else self.config.teacher_weight

    def _start_kl_now(self) -> float:
        """The weight of q(s_1)'s exact reverse KL in this epoch: ``final_start_kl`` in the final epochs, else 0."""
        return self.config.final_start_kl if self.joint_end is not None else 0.0

    def _exact_phase(self) -> bool:
        """Whether this epoch's model gradient is taken at exact posterior paths (``model_states`` "exact",
        or within ``exact_states_epochs``)."""
        c = self.config
        return c.mode != "rewards-only" and (c.model_states == "exact" or self.epoch < c.exact_states_epochs)

    # (tensors positional, constants as keywords: what JitTrace_ELBO can trace)
    def _model_fn(self, obs, act, index, annealing, temper, rew=None, *, n_total):
        """The model's Pyro program on a batch, annealed and tempered; Rewards-Only at the posterior:
        its reward site alone at one of each episode's paths (the M-step; inference/reward_states.py)."""
        with self._weighted():
            if self.path_guide is not None:
                return self.model.reward_model(self.path_guide.states(index), act, rew, index=index, n_total=n_total, likelihood_scale=temper)
            return self.model.model(obs, act, rew, index=index, n_total=n_total, annealing=annealing, likelihood_scale=temper)

    def _guide_fn(self, obs, act, index, annealing, temper, rew=None, *, n_total):
        """The guide's Pyro program on a batch (registered unless only the reward net learns); none
        for Rewards-Only at the posterior, whose states are the posterior's paths."""
        if self.path_guide is not None:
            return None
        with self._weighted():
            return self.guide.guide(obs, act, rew, index=index, n_total=n_total, annealing=annealing, register=self.config.mode != "rewards-only",
                                    start_baseline=self._start_baseline(index))

    def _start_baseline(self, index: torch.Tensor) -> torch.Tensor | None:
        """In the final epochs with ``final_score_baseline`` "exact", the batch's exact log-likelihoods
        ``[B]`` under the held model (computed for every training episode once, when first asked); else None."""
        if self.joint_end is None or self.config.final_score_baseline != "exact":
            return None
        if self._episode_log_likelihoods is None:
            with torch.no_grad():
                self._episode_log_likelihoods = exact_log_likelihoods(self.model, self.obs, self.act, self.rew).to(self.obs.dtype)
        return self._episode_log_likelihoods[index]

    def _weighted(self):
        """The batch's per-episode weights (``batch_weights`` "stratified") on every site; else nothing."""
        return contextlib.nullcontext() if self._batch_weights is None else poutine.scale(scale=self._batch_weights)

    @torch.no_grad()
    def _exact_paths(self, obs, act, rew) -> torch.Tensor:
        """One path ``[B, T, 1]`` per episode from the current model's exact grid posterior (backward
        sampling on the global torch RNG, which checkpoints carry), spread uniformly within its cell."""
        grid = latent_grid(self.model, 241)
        cells = posterior_cells(self.model, grid, obs, act, rew, 1)[:, 0]
        h = float(grid[1] - grid[0])
        return (grid[cells] + h * (torch.rand(cells.shape, dtype=grid.dtype) - 0.5)).to(obs.dtype)[..., None]

    def _guide_path_loss(self, paths, obs, act, index, annealing, temper, rew, n_total: int) -> torch.Tensor:
        """The amortised guide's loss on exact paths, ``-log q`` summed and scaled like the ELBO's plate."""
        pyro.module("delip_guide", self.guide)  # its parameters join the SVI step's
        r = rew if self.guide.config.reward_input else None
        return -(n_total / act.shape[0]) * (self._weight_of(self.guide.log_prob(paths, obs, act, r))).sum()

    def _guide_elbo_loss(self, paths, obs, act, index, annealing, temper, rew, n_total: int) -> torch.Tensor:
        """The amortised guide's ELBO loss on the batch (Trace_ELBO; ``paths`` unused): the SVI step takes
        its gradient for the guide's parameters only (``_guide_params``)."""
        return Trace_ELBO().differentiable_loss(self._model_fn, self._guide_fn, obs, act, index, annealing, temper, rew, n_total=n_total)

    def _guide_both_loss(self, paths, obs, act, index, annealing, temper, rew, n_total: int) -> torch.Tensor:
        """The guide's ELBO loss plus its ``-log q`` of the exact paths (``exact_guide`` "both")."""
        args = (paths, obs, act, index, annealing, temper, rew, n_total)
        return self._guide_elbo_loss(*args) + self._guide_path_loss(*args)

    def _guide_params(self) -> list[torch.Tensor]:
        """The guide's trainable parameters, as its ELBO term's gradient targets."""
        return [p for p in self.guide.parameters() if p.requires_grad]

    def _weight_of(self, per_trajectory: torch.Tensor) -> torch.Tensor:
        """``per_trajectory [B]`` times the batch's weights, if any."""
        return per_trajectory if self._batch_weights is None else per_trajectory * self._batch_weights

    def _refresh_teacher(self) -> None:
        """``teacher_weight``: the current model's exact grid messages on ``teacher_episodes`` training
        episodes, drawn anew for this epoch (the seed and the epoch decide which, so a resumed run draws
        the same), as the exact start computes them for this guide."""
        c = self.config
        n_all = self.act.shape[0]
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        idx = torch.randperm(n_all, generator=gen)[: min(c.teacher_episodes, n_all)].to(self.act.device)
        rew = self.rew[idx] if self.rew is not None else None
        posterior = GridPosterior.for_guide(self.model, self.guide.config, self.obs[idx].cpu(), self.act[idx].cpu(),
                                            None if rew is None else rew.cpu(), points=self.init_config.exact_points)
        self.teacher = (idx, posterior)

    def teacher_loss(self, n_total: int) -> torch.Tensor:
        """The guide's messages' cross-entropy with the teacher's exact messages (draws from them) on a
        batch of the teacher's episodes, summed over steps and scaled like the ELBO's plate."""
        idx, posterior = self.teacher
        B, n_points = min(self.config.batch_size, len(idx)), self.init_config.exact_draws
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + 7919 * self.step + 1)
        b = torch.randint(0, len(idx), (B,), generator=gen)
        _, points = posterior.draw(b, n_points, gen, paths=False)
        e = idx[b.to(idx.device)]
        r = self.rew[e] if self.rew is not None and self.guide.config.reward_input else None
        weights = torch.full(points.shape, 1.0 / n_points, dtype=self.obs.dtype)
        ce = self.guide.message_cross_entropy(self.obs[e], self.act[e], r, points.to(self.obs.device), weights.to(self.obs.device))
        return (n_total / B) * ce.sum()

    def start_kl_loss(self, index: torch.Tensor, n_total: int) -> torch.Tensor:
        """``KL(q(s_1) || p(s_1 | episode))`` on the grid for the batch ``index [B]`` the ELBO just drew
        (the guide's ``last_start``), summed and scaled like the ELBO's plate; the exact posteriors of
        every training episode are computed once, under the held model."""
        if self._exact_starts is None:
            grid, log_p = exact_start_log_posteriors(self.model, self.obs, self.act, self.rew)
            self._exact_starts = grid, log_p.to(self.obs.dtype)
        grid, log_p = self._exact_starts
        return (n_total / len(index)) * self._weight_of(grid_reverse_kl(self.guide.last_start, grid, log_p[index])).sum()

    def _guide_fn_no_grad(self, *args, **kwargs):
        """The guide without gradients: the sleep objective trains it, the ELBO only needs its states."""
        with torch.no_grad():
            return self._guide_fn(*args, **kwargs)

    def sleep_loss(self, act: torch.Tensor, n_total: int) -> torch.Tensor:
        """The sleep term of a batch with actions ``act [B, T]``, summed and scaled like the ELBO's
        plate (``n_total / B``)."""
        return (n_total / act.shape[0]) * self._weight_of(sleep_term(self.model, self.guide, act, self.use_rewards)).sum()

    def _step_context(self):
        """The context of one SVI step: a JIT loss runs without torch's graph optimiser."""
        if self.config.elbo != "jit":
            return contextlib.nullcontext()
        # torch's default JIT executor spends minutes optimising the unrolled graph; this one does not
        return torch.jit.optimized_execution(False)

    def _annealing(self, epoch: int) -> float:
        """The KL-annealing factor of ``epoch`` (the latent sites' scale)."""
        return ramp(epoch, self.config.min_annealing, self.schedule.annealing_epochs)

    def _temper(self, epoch: int) -> float:
        """The deterministic-annealing factor of ``epoch`` (the likelihood sites' scale)."""
        if self.config.mode == "rewards-only":
            return 1.0
        return ramp(epoch, self.config.temper_start, self.config.temper_epochs)

    def _set_clamp(self, epoch: int) -> None:
        """The variance clamps of ``epoch`` by the schedule: every part's, then the transition's and the
        guide steps' (Rewards-Only: the reward net's only)."""
        on = epoch < self.schedule.clamp_until
        if self.config.mode == "rewards-only":
            self.model.set_variance_clamp(on, parts=("reward",))
        else:
            self.model.set_variance_clamp(on)
            transition_on = epoch < self.schedule.transition_clamp_until
            if self.model.config.clamp_transition:
                self.model.set_variance_clamp(transition_on, parts=("transition",))
            self.guide.set_variance_clamp(transition_on)

    def _set_frozen(self, epoch: int) -> None:
        """Hold the model (``freeze_model_epochs``) or its transition (``freeze_transition_epochs``)
        at the start; a prior that is not learned stays fixed throughout."""
        if self.config.mode == "rewards-only":
            return
        if self.joint_end is not None:  # the final phase of the guide alone
            self.model.requires_grad_(False)
            return
        model_on = epoch >= self.schedule.model_held_until
        self._maps_held = epoch < self.schedule.maps_held_until
        last = {f"{net}.{len(getattr(self.model, net)) - 1}." for net in ("observation", "reward")}
        for name, p in self.model.named_parameters():
            if name.startswith("prior_"):
                p.requires_grad_(model_on and self.model_config.learn_prior)
            elif name.startswith("transition."):
                p.requires_grad_(epoch >= self.schedule.transition_held_until)
            elif name.startswith(("observation.", "reward.")) and not name.startswith(tuple(last)):
                p.requires_grad_(model_on and not self._maps_held)
            else:
                p.requires_grad_(model_on)

    def _mask_held_means(self) -> None:
        """Zero, while the maps are held, the gradient of the mean rows of the observation and reward
        nets' last layers (their log-variance rows learn): the means stay the start's."""
        self._maps_held = False
        for net, n_means in ((self.model.observation, self.model.obs_dim), (self.model.reward, 1)):
            mask = torch.ones(net[-1].out_features)
            mask[:n_means] = 0.0
            net[-1].weight.register_hook(lambda g, m=mask[:, None]: g * m if self._maps_held else g)
            net[-1].bias.register_hook(lambda g, m=mask: g * m if self._maps_held else g)

    def _params_finite(self) -> bool:
        """Whether every model and guide parameter is finite."""
        return all(torch.isfinite(p).all() for p in list(self.model.parameters()) + list(self.guide.parameters()))

    def state(self) -> dict:
        """The checkpoint's content: networks, optimizer, settings, progress, RNG states, the data's provenance."""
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
            "schedule": self.schedule.to_dict(),
            "falling_epochs": self.falling_epochs,
            "saved_exact": self.saved_exact,
            "joint_end": self.joint_end,
            # Rewards-Only at the posterior: the paths in use (drawn under the reward net of their step)
            "posterior_paths": None if self.path_guide is None else {
                "train": self.path_guide.paths.cpu(), "heldout": self.heldout_paths.cpu(), "step": self.paths_step},
            "data": {k: self.train_data.metadata.get(k) for k in ("seed", "policy", "env")}
            | {"episodes": self.train_data.n_episodes + self.heldout_data.n_episodes},
            "metadata": run_metadata(self.seed, self.config.to_dict(), model=self.model_config.to_dict(), guide=self.guide_config.to_dict(),
                                     init=self.init_config.to_dict(), grid=self.grid_config.to_dict(), schedule=self.schedule.describe()),
        }

    def save(self) -> None:
        """Write the checkpoint atomically, unless a parameter is not finite (the last good one is kept)."""
        if not self._params_finite():
            raise NonFiniteLossError(f"parameters are not finite at epoch {self.epoch}; {self.out} was not overwritten")
        if self.config.divergence_epochs:
            self.saved_exact = self._exact_now()
        save_checkpoint(self.out, CHECKPOINT_KIND, self.state())

    def _restore(self, ck: dict) -> None:
        """Continue exactly where the checkpoint ``ck`` stopped (networks, optimizer, progress, RNG states)."""
        self.model.load_state_dict(ck["model_state"])
        self.guide.load_state_dict(ck["guide_state"])
        self.optim.set_state(ck["optim_state"])
        self.epoch, self.step = ck["epoch"], ck["step"]
        self.history = list(ck["history"])
        self.best_heldout, self.stale_epochs = ck["best_heldout"], ck["stale_epochs"]
        self.elapsed_s = ck["elapsed_s"]
        self.sampler.load_state_dict(ck["sampler"])
        self.init_report = ck.get("init_report")
        self.falling_epochs, self.saved_exact = ck.get("falling_epochs", 0), ck.get("saved_exact")
        self.joint_end = ck.get("joint_end")
        paths = ck.get("posterior_paths")
        if self.path_guide is not None and paths is not None:
            self.path_guide = PathGuide(paths["train"].to(self.device))
            self._hold_out(paths["heldout"].to(self.device), *data_tensors(self.eval_data, self.device, with_rewards=True))
            self.paths_step = paths["step"]
        restore_rng_state(ck["rng"])

    def _log(self, row: dict, fresh: bool) -> None:
        """Append ``row`` as a JSON line to the log file (``fresh``: start the file anew)."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "w" if fresh else "a") as f:
            f.write(json.dumps(row) + "\n")

    # ---- the loop ---------------------------------------------------------------------------
    def run(self, max_epochs: int | None = None) -> dict:
        """Train until ``max_epochs`` (default: the config's), the step limit, the time budget or
        convergence; returns the run's summary."""
        max_epochs = self.config.max_epochs if max_epochs is None else max_epochs
        _check_finite_data(self.obs, self.act, self.rew)
        self._check_joint_limits(max_epochs)
        fresh_log = self.epoch == 0
        t_start = time.perf_counter() - self.elapsed_s
        bar = self._progress_bar(max_epochs)
        self.stop_reason = None
        # this run's modules own the parameter names (the optimizer keeps its state per tensor)
        pyro.clear_param_store()
        if self.config.elbo == "jit":  # a compiled loss holds the names of the param store it was traced with
            self.svi = self._make_svi()
        try:
            first = True  # a run always trains one epoch, however much of the time budget the start took
            while not self._stopped(max_epochs, budget=not first):
                first = False
                row = self._train_epoch(t_start)
                self._maybe_redraw_paths()
                self._record(row, fresh_log)
                fresh_log = False
                self._update_bar(bar, row)
                self._check_divergence()
                if self.epoch % self.config.checkpoint_every == 0 and not self.falling_epochs:
                    self.save()
            self.save()
        finally:
            if bar is not None:
                bar.close()
        return self._summary()

    def _check_joint_limits(self, max_epochs: int) -> None:
        """Refuse, before any work, a resumed run whose limits would let joint training go on past
        where it stopped before its final epochs of the guide alone: it cannot go on from them."""
        if self.joint_end is None:
            return
        end, reason = self.joint_end["epoch"], self.joint_end["reason"]
        more = self._joint_extension(max_epochs, end, reason)
        if more:
            raise TrainingError(f"{self.out}: joint training stopped at epoch {end} ({reason}) and the guide alone trained after it; "
                                f"{more} cannot extend it from there. Train a new run with it, and give runs you mean to extend "
                                "--final-guide-epochs 0 (the final epochs can be added later with --resume)")

    def _joint_extension(self, max_epochs: int, end: int, reason: str) -> str | None:
        """The option that would extend joint training stopped at epoch ``end`` for ``reason``, or None."""
        c = self.config
        row = next((h for h in self.history if h["epoch"] == end), {})
        steps, elapsed = row.get("step"), row.get("elapsed_s")
        if reason.startswith("max_epochs"):
            return f"--max-epochs {max_epochs}" if max_epochs > end else None
        if reason.startswith("max_steps"):
            return f"--max-steps {c.step_limit()}" if steps is not None and (not c.step_limit() or c.step_limit() > steps) else None
        if reason.startswith("time budget") and elapsed is not None:
            other_limit = max_epochs <= end or (c.step_limit() and steps is not None and steps >= c.step_limit())
            if not other_limit and (not c.time_budget_s or c.time_budget_s > elapsed):
                return f"--time-budget-s {c.time_budget_s:g}"
        return None

    def _exact_heldout(self) -> float | None:
        """The model's exact log-likelihood per step on the episodes scored each epoch (1-D latents; else None)."""
        if self.model.latent_dim != 1 or self.config.mode == "rewards-only":
            return None
        obs, act, rew = data_tensors(self.eval_data, self.device, with_rewards=self.use_rewards)
        return exact_log_likelihood(self.model, obs, act, rew)

    def _exact_now(self) -> float | None:
        """The exact held-out log-likelihood of the model as it is: this epoch's logged value, else computed."""
        last = self.history[-1] if self.history else {}
        if last.get("step") == self.step and "exact_heldout_per_step" in last:
            return last["exact_heldout_per_step"]
        return self._exact_heldout()

    def _check_divergence(self) -> None:
        """Stop with the last good checkpoint kept if the held-out ELBO has fallen ``divergence_epochs``
        epochs in a row and the exact likelihood is ``divergence_tolerance`` below the last checkpoint's."""
        n = self.config.divergence_epochs
        # Rewards-Only holds the environment model: a falling held-out score is the reward's fit, not drift
        if not n or self.falling_epochs < n or self.config.mode == "rewards-only":
            return
        exact = self._exact_now()
        if exact is not None and (self.saved_exact is None or exact >= self.saved_exact - self.config.divergence_tolerance):
            return  # no checkpoint to compare with (none saved yet), or the likelihood held
        change = "" if exact is None else f" while the model's exact held-out log-likelihood fell from {self.saved_exact:.3f} to {exact:.3f} nats per step"
        raise DivergenceError(
            f"training diverged: the held-out ELBO fell {self.falling_epochs} epochs in a row (to {self.history[-1]['heldout_elbo_per_step']:.3f}){change}; "
            f"stopped at epoch {self.epoch}, and the last good checkpoint {self.out} was kept: --resume continues from it (perhaps with a lower --lr)"
        )

    def _train_epoch(self, t_start: float) -> dict:
        """One pass over the sampler's batches, then the held-out ELBO: the epoch's log row."""
        c = self.config
        # the exact-states epochs are over, or the final epochs of the guide alone begin: their objective
        if self._exact_phase() != self._svi_exact or (self.joint_end is not None) != self._svi_final:
            self.svi = self._make_svi()
        self._set_clamp(self.epoch)
        self._set_frozen(self.epoch)
        if self._teacher_weight_now():
            self._refresh_teacher()
        ann = torch.tensor(self._annealing(self.epoch), device=self.device)
        temper = torch.tensor(self._temper(self.epoch), device=self.device)
        losses = [self._svi_step(idx, ann, temper) for idx in self.sampler]
        if not self._params_finite():
            raise NonFiniteLossError(
                f"parameters became NaN or infinite at epoch {self.epoch + 1}; stopped, "
                f"and the last good checkpoint {self.out} was kept"
            )
        self.epoch += 1
        n_total, T = self.act.shape
        train_elbo = -float(np.mean(losses)) / (n_total * T)
        held = self._heldout_elbo()
        exact = self._exact_heldout()
        self.elapsed_s = time.perf_counter() - t_start
        if not math.isfinite(held):
            raise NonFiniteLossError(f"the held-out ELBO became {held} at epoch {self.epoch}; the last good checkpoint {self.out} was kept")
        previous = self.history[-1]["heldout_elbo_per_step"] if self.history else -math.inf
        self.falling_epochs = self.falling_epochs + 1 if held < previous else 0
        if held > self.best_heldout + c.min_improvement:
            self.best_heldout, self.stale_epochs = held, 0
        else:
            self.stale_epochs += 1
        return {
            "epoch": self.epoch,
            "step": self.step,
            "train_elbo_per_step": train_elbo,
            "heldout_elbo_per_step": held,
            # the model's exact log-likelihood on the same episodes (1-D latents; None otherwise): the
            # ELBO can rise while the model gets worse (docs/findings.md#why-is-the-model-held)
            "exact_heldout_per_step": exact,
            "clamped": self.epoch - 1 < self.schedule.clamp_until,
            "transition_clamped": self.epoch - 1 < self.schedule.transition_clamp_until,
            "model_trained": self.epoch - 1 >= self.schedule.model_held_until and self.joint_end is None,
            # where the model's gradient took its states, and by what the guide learned, this epoch
            "model_states": "exact" if self._svi_exact else ("posterior paths" if self.path_guide is not None else "guide"),
            "guide_learns": ({"paths": "exact paths", "elbo": "elbo", "both": "elbo and exact paths"}[c.exact_guide] if self._svi_exact
                             else "held" if c.mode == "rewards-only" else self._guide_learns_by()),
            "annealing": float(ann),
            "likelihood_scale": float(temper),
            "elapsed_s": round(self.elapsed_s, 2),
            "seconds_per_step": round(self._svi_seconds() / max(1, self.step), 4),
        }

    def _guide_learns_by(self) -> str:
        """What the guide learned by this epoch, where its own ELBO trains it: the ELBO, beside the exact
        messages and (in the final epochs) q(s_1)'s exact reverse KL where they are on."""
        terms = [self.config.guide_objective] + (["exact messages"] if self._teacher_weight_now() else [])
        terms += ["q(s_1)'s exact reverse KL"] if self._start_kl_now() else []
        return " and ".join(terms)

    def _heldout_elbo(self) -> float:
        """The held-out ELBO per step of this epoch: the guide's, or (Rewards-Only at the posterior)
        that of the posterior's paths."""
        if self.path_score is not None:
            return self.path_score()
        return evaluate_elbo(self.model, self.guide, self.eval_data, seed=self.seed + self.epoch, use_rewards=self.use_rewards)

    def _svi_step(self, idx: np.ndarray, ann: torch.Tensor, temper: torch.Tensor) -> float:
        """One SVI step on the episodes ``idx [B]``; its loss (a non-finite one stops the run)."""
        index = torch.as_tensor(idx, device=self.device)
        if self.config.batch_weights == "stratified":
            self._batch_weights = torch.as_tensor(self.sampler.stratified_weights(idx), dtype=self.obs.dtype, device=self.device)
        args = (self.obs[index], self.act[index], index, ann, temper)
        if self.rew is not None:
            args += (self.rew[index],)
        try:
            with self._step_context():
                loss = self.svi.step(*args, n_total=self.act.shape[0])
        except (RuntimeError, ValueError):
            if self._params_finite():
                raise
            loss = math.nan  # non-finite parameters broke a draw (a guide on the model's move samples through them)
        finally:
            self._batch_weights = None  # the held-out scores weigh every episode alike
        self.step += 1
        if not math.isfinite(loss):
            raise NonFiniteLossError(
                f"the loss became {loss} at epoch {self.epoch + 1}, step {self.step}; "
                f"stopped, and the last good checkpoint {self.out} was kept"
            )
        return loss

    def _record(self, row: dict, fresh_log: bool) -> None:
        """Keep the epoch's row in the history and the log file (a fresh run starts a new file)."""
        self.history.append(row)
        self._log(row, fresh_log)

    def _stopped(self, max_epochs: int, budget: bool = True) -> bool:
        """Whether training is over (``stop_reason`` says why; ``budget``: whether the time budget
        counts yet). Where joint training stops and ``final_guide_epochs`` follow, the guide alone
        trains for those epochs first."""
        n = self.config.final_guide_epochs
        if self.joint_end is None:
            reason = f"max_epochs ({max_epochs}) reached" if self.epoch >= max_epochs else self._stop_reason(budget)
            if reason is None:
                return False
            if not n:
                self.stop_reason = reason
                return True
            self.joint_end = {"epoch": self.epoch, "reason": reason}
        if self.epoch < self.joint_end["epoch"] + n:
            return False
        self.stop_reason = f"{self.joint_end['reason']}; then {n} epoch{'' if n == 1 else 's'} of the guide alone"
        return True

    def _stop_reason(self, budget: bool = True) -> str | None:
        """Why training stops after this epoch (the step limit, convergence, the time budget if
        ``budget``), or None."""
        c = self.config
        if c.step_limit() and self.step >= c.step_limit():
            return f"max_steps ({c.step_limit()}) reached"
        if c.patience and self.stale_epochs >= c.patience:
            return f"converged: held-out ELBO did not improve for {c.patience} epochs"
        if budget and c.time_budget_s and self.elapsed_s >= c.time_budget_s:
            return f"time budget of {c.time_budget_s:.0f} s reached"
        return None

    def _progress_bar(self, max_epochs: int):
        """A tqdm bar over epochs (None without ``progress``), sized by the step limit if it ends the run first."""
        if not self.progress:
            return None
        from tqdm.auto import tqdm

        c = self.config
        self._bar_epochs = max_epochs
        if c.step_limit():
            self._bar_epochs = min(max_epochs, self.epoch + max(0, math.ceil((c.step_limit() - self.step) / max(1, len(self.sampler)))))
        # the guide's final epochs follow joint training's (counted from where it stopped, if it has)
        self._bar_epochs = (self._bar_epochs if self.joint_end is None else self.joint_end["epoch"]) + c.final_guide_epochs
        return tqdm(total=self._bar_epochs, initial=self.epoch, unit="epoch", dynamic_ncols=True)

    def _update_bar(self, bar, row: dict) -> None:
        """Advance the bar by the epoch ``row``; with a time budget, resize it (and its ETA) by the epochs left."""
        if bar is None:
            return
        if self.config.time_budget_s and self.epoch > 0:
            per_epoch = max(self._svi_seconds(), 1e-9) / self.epoch  # the start's minutes are not an epoch's
            left = math.ceil(max(0.0, self.config.time_budget_s - self.elapsed_s) / per_epoch)
            bar.total = min(self._bar_epochs, self.epoch + left + self.config.final_guide_epochs)
        bar.update(1)
        exact = {} if row.get("exact_heldout_per_step") is None else {"exact": f"{row['exact_heldout_per_step']:.3f}"}
        bar.set_postfix(train=f"{row['train_elbo_per_step']:.3f}", heldout=f"{row['heldout_elbo_per_step']:.3f}", **exact,
                        s_step=f"{row['seconds_per_step']:.3f}")

    def _summary(self) -> dict:
        """What ``run`` returns: where and why it stopped, the last held-out ELBO, timings, the start's report."""
        return {
            "epochs": self.epoch,
            "steps": self.step,
            "stop_reason": self.stop_reason,
            "heldout_elbo_per_step": self.history[-1]["heldout_elbo_per_step"] if self.history else None,
            "exact_heldout_per_step": self._exact_now(),  # on the episodes scored each epoch, as the start's
            "elapsed_s": self.elapsed_s,
            "seconds_per_step": self._svi_seconds() / max(1, self.step),
            "checkpoint": str(self.out),
            "init": self.init_report,
        }
