"""Is a fitted DELIP model any good? Doors found, goal reward found, held-out ELBO, k-step accuracy.

The model's states are aligned with the true position (:mod:`.alignment`) and its predictions are
then read along the true position grid (:mod:`.regions` finds the doors in them). The guide is
judged by its gap: the held-out ELBO, the importance-weighted bound (IWAE) and, for a 1-D latent,
the exact log-likelihood on a grid, ``ELBO <= IWAE <= exact``; for a larger latent, where no grid
exists, the guide's states are compared with a particle smoother's (:mod:`delip_pyro.inference.smoother`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch

from ..data import TrajectoryDataset, data_tensors
from ..envs import DoorsConfig, DoorsPOMDP
from ..inference.init.grid_hmm import model_on_grid, smooth
from ..inference.objectives import evaluate_elbo
from ..posterior import log_marginal_likelihood, repeat_draws
from .alignment import align
from .regions import count_doors, goal_reward_peaks
from ..inference.smoother import particle_smoother

HELDOUT_SEED_OFFSET = 1_000_003


@dataclass(frozen=True)
class DiagnosticConfig:
    """How the model-quality diagnostic reads a model."""

    episodes: int = 500  # fresh held-out random-policy episodes when no --data is given
    grid_step: float = 0.1
    alignment: Literal["affine", "isotonic"] = "affine"
    # the affine map's position estimate given the latent: its "median" (least absolute deviations)
    # or its "mean" (least squares); R^2 is the least-squares fit's either way
    # (docs/findings.md#the-alignments-fit)
    alignment_fit: Literal["median", "mean"] = "median"
    threshold: float = 0.5  # a predicted signal above this is "on"
    door_tolerance: float = 1.0  # a predicted door's centre must lie this close to a true door
    max_door_width: float = 3.0  # wider "on" regions are blurs, not doors (true width: 2)
    k_steps: tuple[int, ...] = (1, 5, 10)
    # the states aligned with position: "guide" (its mean states), "exact" (the model's own exact
    # posterior means on a grid, 1-D latents only: a poor guide cannot hide a good model, nor a good
    # guide a poor one) or "auto" (exact for a 1-D latent, else the guide's);
    # docs/findings.md#how-the-diagnostic-aligns-states
    states: Literal["auto", "guide", "exact"] = "auto"
    # guide draws per episode of the importance-weighted bound (posterior.log_marginal_likelihood),
    # on every held-out episode; 0: skip it
    iwae_particles: int = 64
    # a latent of D > 1, where no grid exists: the particle smoother's particles (0: skip it) and
    # the number of held-out episodes it smooths, the first ones (its cost grows with both)
    smoother_particles: int = 512
    smoother_episodes: int = 100
    # draws per episode of the guide's posterior mean E_q[s_t], whose R^2 is the like of the exact
    # posterior's (a mean of marginals); the mean path (each step's mean given the previous mean) is
    # reported beside it. 0: skip (docs/findings.md#the-guides-posterior-mean)
    guide_draws: int = 16
    # points of the exact posterior's grid (1-D latents). With the transition's sd at 0.08, 241 points
    # overstate the likelihood by up to 0.09 nats per step; 961 are within 0.01 of 1,921
    # (docs/findings.md#the-exact-grids-resolution)
    exact_points: int = 961

    def __post_init__(self) -> None:
        def count(v) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        problems = []
        if not (count(self.episodes) and self.episodes >= 1):
            problems.append(f"episodes must be a positive integer, got {self.episodes!r}")
        if not self.grid_step > 0:
            problems.append(f"grid_step must be > 0, got {self.grid_step!r}")
        for name in ("iwae_particles", "smoother_particles", "guide_draws"):
            v = getattr(self, name)
            if not (count(v) and v >= 0):
                problems.append(f"{name} must be an integer >= 0 (0: skip), got {v!r}")
        if not (count(self.exact_points) and self.exact_points >= 3):
            problems.append(f"exact_points must be an integer >= 3, got {self.exact_points!r}")
        if self.alignment_fit not in ("median", "mean"):
            problems.append(f"alignment_fit must be 'median' or 'mean', got {self.alignment_fit!r}")
        if not (count(self.smoother_episodes) and self.smoother_episodes >= 1):
            problems.append(f"smoother_episodes must be a positive integer, got {self.smoother_episodes!r}")
        if problems:
            raise ValueError("invalid diagnostic settings: " + "; ".join(problems))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["k_steps"] = list(self.k_steps)
        return d


@torch.no_grad()
def exact_grid(model, around: torch.Tensor, n_grid: int = 241, pad: float = 0.1) -> torch.Tensor:
    """The grid ``[n_grid]`` (float64) of :func:`exact_state_means` for a 1-D ``model``: it spans
    ``around``, the prior's +-4 sd and, for a bounded transition (``transition.bounded``, with
    ``low`` and ``high`` ``[D]``), its box, all widened by ``pad`` of the span on each side."""
    loc0, scale0 = (float(v.reshape(-1)[0]) for v in model.prior_params())
    lo = min(float(around.min()), loc0 - 4 * scale0)
    hi = max(float(around.max()), loc0 + 4 * scale0)
    tr = getattr(model, "transition", None)
    if getattr(tr, "bounded", False):
        low, high = float(tr.low.reshape(-1)[0]), float(tr.high.reshape(-1)[0])
        if math.isfinite(low):
            lo = min(lo, low)
        if math.isfinite(high):
            hi = max(hi, high)
    margin = pad * (hi - lo)
    return torch.linspace(lo - margin, hi + margin, n_grid, dtype=torch.float64)


@torch.no_grad()
def exact_posterior(model, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None, around: torch.Tensor,
                    n_grid: int = 241) -> tuple[torch.Tensor, torch.Tensor]:
    """The posterior means ``E[s_t | o, r, a]`` ``[N, T, 1]`` under a 1-D ``model`` itself, by exact
    forward-backward on :func:`exact_grid` (``around``: e.g. the guide's states), and each episode's
    ``log p(o, r | a)`` ``[N]`` (float64)."""
    if model.latent_dim != 1:
        raise ValueError("exact states need a 1-D latent; use states 'guide'")
    grid = exact_grid(model, around, n_grid)
    log_p0, P, log_e = model_on_grid(model, grid, observations, actions, rewards)
    logp, gamma = smooth(log_p0, P, log_e, actions)
    return (gamma @ grid).float()[..., None], logp


def exact_state_means(model, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None, around: torch.Tensor, n_grid: int = 241) -> tuple[torch.Tensor, float]:
    """:func:`exact_posterior`'s means, the states a perfect guide would give, so the alignment
    judges the model alone; and the model's log-likelihood per step (the ELBO's target)."""
    means, logp = exact_posterior(model, observations, actions, rewards, around, n_grid)
    return means, float(logp.mean()) / actions.shape[1]


def gap_standard_error(exact: np.ndarray, log_weights: np.ndarray, steps: int) -> float:
    """The standard error of a mean gap per step over episodes: ``exact [N]`` less ``log_weights [N]``
    (one draw an episode, or the mean of many), over ``steps`` steps an episode."""
    g = (np.asarray(exact, dtype=np.float64) - np.asarray(log_weights, dtype=np.float64)) / steps
    return float(g.std(ddof=1) / math.sqrt(len(g))) if len(g) > 1 else float("nan")


@torch.no_grad()
def guide_posterior_means(guide, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None, draws: int,
                          seed: int = 0, max_batch: int = 4000) -> torch.Tensor:
    """``E_q[s_t]`` per episode and step, ``[B, T, D]``: the mean of ``draws`` guide paths, drawn
    ``k`` copies of the episodes at a time (at most ``max_batch`` rows), under its own seed."""
    B = actions.shape[0]
    per = max(1, min(draws, max_batch // max(B, 1)))
    total, done = 0.0, 0
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        while done < draws:
            k = min(per, draws - done)
            paths = guide.sample_states(repeat_draws(observations, k), repeat_draws(actions, k), repeat_draws(rewards, k))
            total = total + paths.reshape(k, B, *paths.shape[1:]).sum(0)
            done += k
    return total / draws


@torch.no_grad()
def k_step_accuracy(model, states: torch.Tensor, observations: torch.Tensor, actions: torch.Tensor, k: int, threshold=0.5) -> float:
    """Open-loop accuracy of the discretised observation ``k`` steps ahead: from the guide's state at
    ``t``, roll the transition mean forward with the true actions, threshold ``mu^o`` and compare."""
    N, T, D = states.shape
    if k >= T:
        return float("nan")
    s = states[:, : T - k].reshape(-1, D)
    for j in range(k):
        s, _ = model.transition_params(s, actions[:, j : T - k + j].reshape(-1))
    pred = model.observation_params(s)[0] > threshold
    true = observations[:, k:].reshape(-1, observations.shape[-1]) > threshold
    return float((pred == true).all(-1).float().mean())


@torch.no_grad()
def evaluate_model(
    model, guide, data: TrajectoryDataset, config: DiagnosticConfig | None = None, env: DoorsConfig | None = None, seed: int = 0, use_rewards: bool | None = None
) -> dict:
    """All of the diagnostic's figures for ``model`` and ``guide`` on held-out ``data`` (a dict).
    ``use_rewards=False`` leaves the reward term out of the ELBO, the IWAE and the exact and the
    smoother's likelihoods (a reward-free, pretrain model)."""
    config = config or DiagnosticConfig()
    env = env or data.env_config
    pomdp = DoorsPOMDP(env)
    obs, act, rew = data_tensors(data, next(model.parameters()).device)
    guide_rew = rew if guide.config.reward_input else None
    states = guide.sample_states(obs, act, guide_rew, mean=True)
    guide_r2 = align(states.cpu().numpy(), data.positions).r2
    guide_mean_r2 = None
    if config.guide_draws > 0:
        guide_mean_r2 = align(guide_posterior_means(guide, obs, act, guide_rew, config.guide_draws, seed).cpu().numpy(), data.positions).r2
    has_r = data.has_rewards if use_rewards is None else (use_rewards and data.has_rewards)
    use_exact = config.states == "exact" or (config.states == "auto" and model.latent_dim == 1)
    exact_ll = exact_per_episode = None
    if use_exact:
        states, exact_per_episode = exact_posterior(model, obs, act, rew if has_r else None, around=states, n_grid=config.exact_points)
        exact_ll = float(exact_per_episode.mean()) / act.shape[1]
    al = align(states.cpu().numpy(), data.positions, config.alignment, config.alignment_fit)
    elbo = evaluate_elbo(model, guide, data, seed=seed, use_rewards=has_r)
    iwae = elbo_k = None
    se = {"one_draw": None, "many_draws": None}
    if config.iwae_particles > 0:
        lml = log_marginal_likelihood(model, guide, data, n_particles=config.iwae_particles, seed=seed, use_rewards=has_r)
        iwae = float(lml["iwae"].mean()) / act.shape[1]
        elbo_k = float(lml["elbo"].mean()) / act.shape[1]  # the same ELBO, from iwae_particles draws an episode
        if exact_per_episode is not None:  # the one-draw gap's spread from the first of those draws, independent of the ELBO's own
            ex = exact_per_episode.cpu().numpy()
            se = {"one_draw": gap_standard_error(ex, lml["first_draw"], act.shape[1]), "many_draws": gap_standard_error(ex, lml["elbo"], act.shape[1])}
    smoother = None
    if model.latent_dim > 1 and config.smoother_particles > 0:
        n = min(config.smoother_episodes, data.n_episodes)
        sm = particle_smoother(model, obs[:n], act[:n], rew[:n] if has_r else None, n_particles=config.smoother_particles, seed=seed)
        guide_states = guide.sample_states(obs[:n], act[:n], rew[:n] if guide.config.reward_input else None, mean=True)
        smoother = {
            "episodes": n,
            "particles": sm.n_particles,
            "r2_position_on_latent": align(sm.means.cpu().numpy(), data.positions[:n]).r2,
            "guide_r2_position_on_latent": align(guide_states.cpu().numpy(), data.positions[:n]).r2,  # on the same episodes
            "log_likelihood_per_step": sm.log_likelihood_per_step(),
        }

    x = np.round(np.arange(env.x_min, env.x_max + 1e-9, config.grid_step), 6)
    s_grid = torch.as_tensor(al.to_latent(x), dtype=torch.float32, device=states.device)
    o_pred = model.observation_params(s_grid)[0].cpu().numpy()
    o_true = pomdp.signal_means(x)
    r_pred = np.stack(
        [model.reward_params(s_grid, torch.full((len(x),), a, dtype=torch.long, device=states.device))[0].cpu().numpy() for a in range(3)],
        axis=1,
    )
    r_true = pomdp.reward_table(x)
    doors = count_doors(x, o_pred[:, 2], env.doors, config.threshold, config.door_tolerance, config.max_door_width)

    goal_peak, goal_elsewhere = goal_reward_peaks(x, r_pred[:, 2], env)
    wall_left = x - env.step_size < env.x_min
    wall_right = x + env.step_size > env.x_max
    out = {
        **doors,
        "goal_reward_found": bool(goal_peak > config.threshold and goal_elsewhere < config.threshold),
        "goal_reward_peak": goal_peak,
        "open_reward_max_elsewhere": goal_elsewhere,
        "wall_penalties_found": bool(r_pred[wall_left, 0].min() < -config.threshold and r_pred[wall_right, 1].min() < -config.threshold),
        "alignment": {"method": al.method, "fit": config.alignment_fit, "states": "exact" if use_exact else "guide", "r2_position_on_latent": al.r2, "slope": al.slope, "intercept": al.intercept,
                      "guide_r2_position_on_latent": guide_r2,  # on the guide's mean path
                      "guide_posterior_mean_r2": guide_mean_r2,  # on E_q[s_t], config.guide_draws draws (None: skipped)
                      "smoother_r2_position_on_latent": None if smoother is None else smoother["r2_position_on_latent"]},
        "observation_mae": float(np.abs(o_pred - o_true).mean()),
        "reward_mae": float(np.abs(r_pred - r_true).mean()),
        # the guide's gap, per step on every held-out episode: ELBO <= IWAE <= the exact log-likelihood
        "heldout_elbo_per_step": elbo,
        "heldout_iwae_per_step": iwae,  # None: skipped (iwae_particles 0)
        # the ELBO again, as the mean log-weight of the IWAE's draws: one draw an episode is heavy-tailed
        # (docs/findings.md#the-elbo-from-many-draws)
        "heldout_elbo_many_draws_per_step": elbo_k,
        "iwae_particles": config.iwae_particles,
        "iwae_episodes": data.n_episodes if iwae is not None else 0,
        "heldout_log_likelihood_per_step": exact_ll,  # exact, on a grid (1-D latents with exact states; else None)
        "elbo_gap_per_step": None if exact_ll is None else exact_ll - elbo,
        # the gaps' standard errors over the episodes (None without the exact likelihood or the IWAE's draws)
        "elbo_gap_se_per_step": se["one_draw"],
        "elbo_many_draws_gap_se_per_step": se["many_draws"],
        "iwae_gap_per_step": None if exact_ll is None or iwae is None else exact_ll - iwae,
        "elbo_many_draws_gap_per_step": None if exact_ll is None or elbo_k is None else exact_ll - elbo_k,
        # D > 1: the particle smoother on the first smoother["episodes"] episodes (else None)
        "smoother_log_likelihood_per_step": None if smoother is None else smoother["log_likelihood_per_step"],
        "smoother": smoother,
        "k_step_accuracy": {str(k): k_step_accuracy(model, states, obs, act, k, config.threshold) for k in (0,) + tuple(config.k_steps)},
        "no_door_baseline_accuracy": float(((obs > config.threshold).sum(-1) == 0).float().mean()),
        "episodes": data.n_episodes,
        "grid": {
            "x": x.tolist(),
            "observation_predicted": o_pred.round(4).tolist(),
            "observation_true": o_true.tolist(),
            "reward_predicted": r_pred.round(4).tolist(),
            "reward_true": r_true.tolist(),
        },
    }
    return out
