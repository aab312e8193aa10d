"""Is a fitted DELIP model any good? Doors found, goal reward found, held-out ELBO, k-step accuracy.

The latent is identified only up to a transformation, so it is aligned with the true position of
held-out trajectories (used for this diagnostic only) by a *monotone* map, affine by default or
isotonic (1-D latent), never by free binning (which can "find" doors in a latent that ignores
position). The model's predictions are then read along the true position grid.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from .data import TrajectoryDataset, collect_random
from .envs import DoorsConfig, DoorsPOMDP
from .io import atomic_path, atomic_write_json, run_metadata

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
    # guide a poor one) or "auto" (exact for a 1-D latent, else the guide's)
    states: Literal["auto", "guide", "exact"] = "auto"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["k_steps"] = list(self.k_steps)
        return d


@dataclass
class Alignment:
    """A monotone map between true position and latent: ``to_latent(x [G]) -> [G, D]``."""

    method: str
    r2: float  # R^2 of the affine fit of position on the latent (how much of position it holds)
    slope: list
    intercept: list
    knots_x: np.ndarray | None = None
    knots_s: np.ndarray | None = None
    position_coef: list | None = None  # affine fit of position on the latent: x ~ [s, 1] @ coef

    def to_position(self, s: np.ndarray) -> np.ndarray:
        """The affine estimate of position from latents ``s [..., D] -> [...]``."""
        coef = np.asarray(self.position_coef)
        return np.asarray(s, dtype=np.float64) @ coef[:-1] + coef[-1]

    def to_latent(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self.method == "isotonic":
            return np.interp(x, self.knots_x, self.knots_s)[:, None]
        return x[:, None] * np.asarray(self.slope)[None, :] + np.asarray(self.intercept)[None, :]


def _pav(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pool-adjacent-violators: increasing block means of ``y`` and their sizes."""
    means, sizes = [], []
    for v in y:
        means.append(float(v))
        sizes.append(1)
        while len(means) > 1 and means[-2] > means[-1]:
            m2, s2 = means.pop(), sizes.pop()
            m1, s1 = means.pop(), sizes.pop()
            means.append((m1 * s1 + m2 * s2) / (s1 + s2))
            sizes.append(s1 + s2)
    return np.array(means), np.array(sizes)


def align(states: np.ndarray, positions: np.ndarray, method: str = "affine") -> Alignment:
    """Fit the monotone latent-position map from ``states [N, T, D]`` and ``positions [N, T]``."""
    s = states.reshape(-1, states.shape[-1]).astype(np.float64)
    x = positions.reshape(-1).astype(np.float64)
    X = np.concatenate([s, np.ones((len(s), 1))], axis=1)
    coef, *_ = np.linalg.lstsq(X, x, rcond=None)
    resid = x - X @ coef
    r2 = float(1 - resid.var() / x.var()) if x.var() > 0 else 0.0
    # the latent of each position: regress the latent on its own position estimate u = coef . [s, 1],
    # not on the true x. A posterior mean is calibrated (E[x | s] = s for the exact one) but shrunk
    # towards the prior where it is unsure, so regressing s on x would underestimate the slope and
    # misplace every door; on u the map is consistent: coef . [to_latent(x), 1] = x.
    u = X @ coef
    A = np.stack([u, np.ones_like(u)], axis=1)
    sc, *_ = np.linalg.lstsq(A, s, rcond=None)  # [2, D]
    if method == "affine":
        return Alignment("affine", r2, sc[0].tolist(), sc[1].tolist(), position_coef=coef.tolist())
    if method != "isotonic":
        raise ValueError(f"alignment must be 'affine' or 'isotonic', got {method!r}")
    if s.shape[1] != 1:
        raise ValueError("isotonic alignment needs a 1-D latent; use 'affine'")
    order = np.argsort(s[:, 0])
    s_sorted, x_sorted = s[order, 0], x[order]
    best = None
    for sign in (1.0, -1.0):  # position increasing or decreasing in the latent
        means, sizes = _pav(sign * x_sorted)
        fitted = np.repeat(means, sizes)
        sse = float(((sign * x_sorted - fitted) ** 2).sum())
        if best is None or sse < best[0]:
            ends = np.cumsum(sizes)
            starts = ends - sizes
            block_s = np.array([s_sorted[a:b].mean() for a, b in zip(starts, ends)])
            best = (sse, sign * means, block_s)
    _, kx, ks = best
    order = np.argsort(kx)
    return Alignment("isotonic", r2, sc[0].tolist(), sc[1].tolist(), knots_x=kx[order], knots_s=ks[order], position_coef=coef.tolist())


def on_regions(x: np.ndarray, signal: np.ndarray, threshold=0.5) -> list[tuple[float, float]]:
    """The ``(first, last)`` points ``x`` of each run of ``signal > threshold`` along the grid ``x``."""
    on = signal > threshold
    regions = []
    i = 0
    while i < len(x):
        if on[i]:
            j = i
            while j + 1 < len(x) and on[j + 1]:
                j += 1
            regions.append((float(x[i]), float(x[j])))
            i = j + 1
        else:
            i += 1
    return regions


def on_centres(x: np.ndarray, signal: np.ndarray, threshold=0.5) -> list[float]:
    """The centres of the runs of ``signal > threshold`` along ``x`` (see :func:`on_regions`)."""
    return [round(0.5 * (a + b), 2) for a, b in on_regions(x, signal, threshold)]


def goal_reward_peaks(x: np.ndarray, open_reward: np.ndarray, env: DoorsConfig) -> tuple[float, float]:
    """The predicted reward for "open" along ``x``: its peak in front of the goal door, and its
    peak more than a unit beyond that window (a found goal reward: the first above the threshold,
    the second below)."""
    near = np.abs(x - env.goal_position) < env.door_halfwidth
    far = np.abs(x - env.goal_position) >= env.door_halfwidth + 1.0
    return float(open_reward[near].max()), float(open_reward[far].max())


def count_doors(x: np.ndarray, door_signal: np.ndarray, doors, threshold=0.5, tolerance=1.0, max_width=3.0) -> dict:
    """Doors predicted at the right place: each "on" region (signal > threshold) narrower than
    ``max_width`` whose centre lies within ``tolerance`` of a true door matches that door; each region
    matches at most one door."""
    regions = on_regions(x, door_signal, threshold)
    found, used = [], set()
    for d in doors:
        for k, (a, b) in enumerate(regions):
            centre, width = 0.5 * (a + b), b - a
            if k not in used and width <= max_width and abs(centre - d) <= tolerance:
                found.append(float(d))
                used.add(k)
                break
    return {
        "doors_found": len(found),
        "found_doors": found,
        "predicted_door_regions": [[round(a, 2), round(b, 2)] for a, b in regions],
        "spurious_door_regions": len(regions) - len(used),
    }


@torch.no_grad()
def exact_state_means(model, observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor | None, around: torch.Tensor, n_grid: int = 241) -> tuple[torch.Tensor, float]:
    """The posterior means ``E[s_t | o, r, a]`` ``[N, T, 1]`` under a 1-D ``model`` itself, by exact
    forward-backward on a grid spanning ``around`` (e.g. the guide's states), the prior's +-4 sd and a margin: the
    states a perfect guide would give, so the alignment judges the model alone. Also the model's
    log-likelihood ``log p(o, r | a)`` per step (the ELBO's target, without a guide's gap)."""
    from .grid_hmm import model_on_grid, smooth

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
    true = observations[:, k:].reshape(-1, 3) > threshold
    return float((pred == true).all(-1).float().mean())


def fit_reference_model(model, data: TrajectoryDataset, steps: int = 1500, lr: float = 3e-3, seed: int = 0) -> float:
    """Make a 1-D ``DelipModel`` a known-good model of the task: prior and linear transition set to the
    true ones (latent = position), observation and reward nets regressed on the data's true
    positions, then frozen. For testing guides and posteriors apart from model learning. Returns the
    final negative log-likelihood per step of the regression."""
    if model.latent_dim != 1 or model.config.transition != "linear":
        raise ValueError("fit_reference_model needs a 1-D model with the linear transition")
    env = data.env_config
    gen = torch.Generator().manual_seed(seed)
    x = torch.as_tensor(data.positions.reshape(-1, 1), dtype=torch.float32)
    o = torch.as_tensor(data.observations.reshape(-1, 3), dtype=torch.float32)
    a = torch.as_tensor(data.actions.reshape(-1), dtype=torch.long)
    r = torch.as_tensor(data.rewards.reshape(-1), dtype=torch.float32)
    with torch.no_grad():
        model.prior_loc.fill_(env.init_mean)
        model.prior_log_var.fill_(2 * math.log(env.init_std))
        model.transition.A.fill_(1.0)
        model.transition.offset.copy_(torch.tensor([[-env.step_size], [env.step_size], [0.0]]))
        model.transition.log_var.fill_(2 * math.log(max(env.motion_noise, 1e-2)))
    opt = torch.optim.Adam(list(model.observation.parameters()) + list(model.reward.parameters()), lr=lr)
    for _ in range(steps):
        idx = torch.randint(0, len(x), (512,), generator=gen)
        ol, os_ = model.observation_params(x[idx])
        rl, rs = model.reward_params(x[idx], a[idx])
        nll = -(torch.distributions.Normal(ol, os_).log_prob(o[idx]).sum(-1) + torch.distributions.Normal(rl, rs).log_prob(r[idx])).mean()
        opt.zero_grad()
        nll.backward()
        opt.step()
    model.requires_grad_(False)
    model.train(False)
    return float(nll.detach())


@torch.no_grad()
def evaluate_model(
    model, guide, data: TrajectoryDataset, config: DiagnosticConfig | None = None, env: DoorsConfig | None = None, seed: int = 0, use_rewards: bool | None = None
) -> dict:
    """All of the diagnostic's figures for ``model`` and ``guide`` on held-out ``data`` (a dict).
    ``use_rewards=False`` leaves the reward term out of the ELBO (a reward-free, pretrain model)."""
    from .training import data_tensors, evaluate_elbo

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


def plot_diagnostic(result: dict, path: str | Path, title: str = "") -> Path:
    """The paper's figure: predicted vs true signals (left, right, door) and rewards per action."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = result["grid"]
    x = np.array(g["x"])
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    op, ot = np.array(g["observation_predicted"]), np.array(g["observation_true"])
    for i, (name, c) in enumerate(zip(("left", "right", "door"), ("C0", "C1", "C2"))):
        axes[0].plot(x, ot[:, i], color=c, ls="--", lw=1)
        axes[0].plot(x, op[:, i], color=c, label=f"{name} (predicted)")
    axes[0].set_ylabel("signal")
    axes[0].set_title(title or f"doors found {result['doors_found']}/4, goal reward found {result['goal_reward_found']}")
    axes[0].legend(fontsize=8)
    rp, rt = np.array(g["reward_predicted"]), np.array(g["reward_true"])
    for i, (name, c) in enumerate(zip(("left", "right", "open"), ("C0", "C1", "C3"))):
        axes[1].plot(x, rt[:, i], color=c, ls="--", lw=1)
        axes[1].plot(x, rp[:, i], color=c, label=f"E[r | {name}] (predicted)")
    axes[1].set_xlabel("true position (latent aligned by a monotone map); dashed: ground truth")
    axes[1].set_ylabel("expected reward")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return path


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .checkpoint import CheckpointError
    from .cli import CommandError
    from .config import dataclass_from_arguments
    from .training import load_model_and_guide

    out = Path(args.out)
    fig = Path(args.figure) if args.figure else out.with_suffix(".png")
    for p in (out, fig):
        if p.exists() and not args.force:
            raise CommandError(f"{p}: already exists; pass --force to replace it")
    config = dataclass_from_arguments(DiagnosticConfig, args)
    torch.set_num_threads(args.num_threads)
    try:
        model, guide, ck = load_model_and_guide(args.model)
    except CheckpointError as e:
        raise CommandError(str(e)) from None
    if args.data:
        data = TrajectoryDataset.load(args.data)
    else:
        env = DoorsConfig.from_dict(ck.get("data", {}).get("env") or {})
        # far from the small seeds datasets are usually collected with, so never the training data
        data = collect_random(config.episodes, HELDOUT_SEED_OFFSET + args.seed, env)
    result = evaluate_model(model, guide, data, config, seed=args.seed, use_rewards=ck.get("mode") != "pretrain")
    result["mode"] = ck.get("mode")
    result["metadata"] = run_metadata(args.seed, config.to_dict(), model_checkpoint=str(args.model), data=str(args.data or "fresh random-policy episodes"))
    plot_diagnostic(result, fig)
    result["figure"] = str(fig)
    atomic_write_json(out, result)
    k = result["k_step_accuracy"]
    print(
        f"doors_found {result['doors_found']}/4, goal_reward_found {result['goal_reward_found']}, "
        f"R2 {result['alignment']['r2_position_on_latent']:.3f}, held-out ELBO/step {result['heldout_elbo_per_step']:.3f}, "
        f"k-step accuracy {', '.join(f'{a}: {b:.3f}' for a, b in k.items())} (no-door {result['no_door_baseline_accuracy']:.3f}); "
        f"wrote {out} and {fig}"
    )
    return 0


def register(subparsers) -> None:
    from .config import add_dataclass_arguments

    p = subparsers.add_parser("evaluate-model", help="model-quality diagnostic of a trained DELIP checkpoint (doors found, ...)")
    p.add_argument("--model", required=True, help="checkpoint written by `delip train`")
    p.add_argument("--out", required=True, help="result JSON file")
    p.add_argument("--data", default=None, help="held-out dataset (.npz); default: fresh random-policy episodes")
    p.add_argument("--seed", type=int, default=0, help="seed of the ELBO estimate and of the fresh episodes (collected with seed 1000003 + SEED)")
    p.add_argument("--figure", default=None, help="PNG of predicted vs true signals and rewards (default: OUT with .png)")
    p.add_argument("--num-threads", type=int, default=1)
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    add_dataclass_arguments(p, DiagnosticConfig, title="diagnostic")
    p.set_defaults(func=_cmd_evaluate)
