"""Is a fitted DELIP model any good? Doors found, goal reward found, held-out ELBO, k-step accuracy.

The model's states are aligned with the true position (:mod:`.alignment`) and its predictions are
then read along the true position grid (:mod:`.regions` finds the doors in them).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch

from ..data import TrajectoryDataset, data_tensors
from ..envs import DoorsConfig, DoorsPOMDP
from ..inference.init.grid_hmm import model_on_grid, smooth
from ..inference.objectives import evaluate_elbo
from .alignment import align
from .regions import count_doors, goal_reward_peaks

HELDOUT_SEED_OFFSET = 1_000_003


@dataclass(frozen=True)
class DiagnosticConfig:
    """How the model-quality diagnostic reads a model."""

    episodes: int = 500  # fresh held-out random-policy episodes when no --data is given
    grid_step: float = 0.1
    alignment: Literal["affine", "isotonic"] = "affine"
    threshold: float = 0.5  # a predicted signal above this is "on"
    door_tolerance: float = 1.0  # a predicted door's centre must lie this close to a true door
    max_door_width: float = 3.0  # wider "on" regions are blurs, not doors (true width: 2)
    k_steps: tuple[int, ...] = (1, 5, 10)
    # the states aligned with position: "guide" (its mean states), "exact" (the model's own exact
    # posterior means on a grid, 1-D latents only: a poor guide cannot hide a good model, nor a good
    # guide a poor one) or "auto" (exact for a 1-D latent, else the guide's);
    # docs/findings.md#how-the-diagnostic-aligns-states
    states: Literal["auto", "guide", "exact"] = "auto"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["k_steps"] = list(self.k_steps)
        return d


@torch.no_grad()
def exact_state_means(model, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None, around: torch.Tensor, n_grid: int = 241) -> tuple[torch.Tensor, float]:
    """The posterior means ``E[s_t | o, r, a]`` ``[N, T, 1]`` under a 1-D ``model`` itself, by exact
    forward-backward on a grid spanning ``around`` (e.g. the guide's states), the prior's +-4 sd and a margin: the
    states a perfect guide would give, so the alignment judges the model alone. Also the model's
    log-likelihood ``log p(o, r | a)`` per step (the ELBO's target, without a guide's gap)."""
    if model.latent_dim != 1:
        raise ValueError("exact states need a 1-D latent; use states 'guide'")
    loc0, scale0 = model.prior_params()
    lo = min(float(around.min()), float(loc0 - 4 * scale0))
    hi = max(float(around.max()), float(loc0 + 4 * scale0))
    pad = 0.1 * (hi - lo)
    grid = torch.linspace(lo - pad, hi + pad, n_grid, dtype=torch.float64)
    log_p0, P, log_e = model_on_grid(model, grid, observations, actions, rewards)
    logp, gamma = smooth(log_p0, P, log_e, actions)
    return (gamma @ grid).float()[..., None], float(logp.mean()) / actions.shape[1]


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
    ``use_rewards=False`` leaves the reward term out of the ELBO (a reward-free, pretrain model)."""
    config = config or DiagnosticConfig()
    env = env or data.env_config
    pomdp = DoorsPOMDP(env)
    obs, act, rew = data_tensors(data, next(model.parameters()).device)
    states = guide.sample_states(obs, act, rew if guide.config.reward_input else None, mean=True)
    guide_r2 = align(states.cpu().numpy(), data.positions).r2
    has_r = data.has_rewards if use_rewards is None else (use_rewards and data.has_rewards)
    use_exact = config.states == "exact" or (config.states == "auto" and model.latent_dim == 1)
    exact_ll = None
    if use_exact:
        states, exact_ll = exact_state_means(model, obs, act, rew if has_r else None, around=states)
    al = align(states.cpu().numpy(), data.positions, config.alignment)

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
        "alignment": {"method": al.method, "states": "exact" if use_exact else "guide", "r2_position_on_latent": al.r2, "slope": al.slope, "intercept": al.intercept,
                      "guide_r2_position_on_latent": guide_r2},
        "observation_mae": float(np.abs(o_pred - o_true).mean()),
        "reward_mae": float(np.abs(r_pred - r_true).mean()),
        "heldout_elbo_per_step": evaluate_elbo(model, guide, data, seed=seed, use_rewards=has_r),
        "heldout_log_likelihood_per_step": exact_ll,  # exact, on a grid (1-D latents with exact states; else None)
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
