"""Posterior exploration with ArviZ: guide draws of the latent path, posterior predictive
draws of observations and rewards, importance-weighted marginal likelihoods, and plots.

Everything is returned as an ``arviz.InferenceData`` with named dimensions ``chain``, ``draw``,
``episode``, ``time``, ``latent``, ``signal``, so ArviZ's own ``summary``, ``hdi`` and
``plot_ppc`` work on it directly.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from pyro import poutine
from pyro.poutine.util import site_is_subsample

from . import __version__
from .data import TrajectoryDataset, data_tensors
from .diagnostics.alignment import align
from .envs import SIGNAL_NAMES
from .io import atomic_path

if TYPE_CHECKING:  # ArviZ is imported where it is used: the likelihood estimates do not need it
    import arviz as az


def _tensors(data: TrajectoryDataset, episodes):
    """The chosen episodes' indices and their ``(observations, actions, rewards)`` tensors."""
    idx = np.arange(data.n_episodes) if episodes is None else np.asarray(episodes)
    return (idx, *data_tensors(data.subset(idx)))


def repeat_draws(x: torch.Tensor | None, k: int) -> torch.Tensor | None:
    """``[B, ...] -> [k * B, ...]``, draw-major (draw ``j`` of episode ``b`` at row ``j * B + b``)."""
    return None if x is None else x.repeat((k,) + (1,) * (x.dim() - 1))


@torch.no_grad()
def posterior_inference_data(
    model,
    guide,
    data: TrajectoryDataset,
    episodes=None,
    n_draws: int = 100,
    n_chains: int = 1,
    seed: int = 0,
) -> az.InferenceData:
    """Guide draws ``s [chain, draw, episode, time, latent]`` and posterior predictive draws.

    Groups: ``posterior`` (``latent_path``), ``posterior_predictive`` (``observations`` with a
    ``signal`` dim, ``rewards``), ``observed_data`` (the same two), ``constant_data`` (true
    ``positions`` and ``actions``). Chains are independent batches of guide draws.
    """
    if n_draws < 1 or n_chains < 1:
        raise ValueError(f"n_draws and n_chains must be >= 1, got {n_draws} and {n_chains}")
    idx, obs, act, rew = _tensors(data, episodes)
    B, T = act.shape
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    k = n_draws * n_chains
    states = guide.sample_states(repeat_draws(obs, k), repeat_draws(act, k), repeat_draws(rew, k))  # [k B, T, D]
    D = states.shape[-1]
    flat = states.reshape(-1, D)
    o_loc, o_scale = model.observation_params(flat)
    o_draw = o_loc + o_scale * torch.randn(o_loc.shape, generator=gen)
    r_loc, r_scale = model.reward_params(flat, repeat_draws(act, k).reshape(-1))
    r_draw = r_loc + r_scale * torch.randn(r_loc.shape, generator=gen)
    shape = (n_chains, n_draws, B, T)
    K = o_loc.shape[-1]
    signals = list(SIGNAL_NAMES) if K == len(SIGNAL_NAMES) else [f"signal_{k}" for k in range(K)]
    coords = {"episode": idx, "time": np.arange(T), "latent": np.arange(D), "signal": signals}
    dims = {
        "latent_path": ["episode", "time", "latent"],
        "observations": ["episode", "time", "signal"],
        "rewards": ["episode", "time"],
        "positions": ["episode", "time"],
        "actions": ["episode", "time"],
    }
    observed = {"observations": data.observations[idx]}
    predictive = {"observations": o_draw.reshape(shape + (K,)).numpy()}
    if rew is not None:
        observed["rewards"] = data.rewards[idx]
        predictive["rewards"] = r_draw.reshape(shape).numpy()
    import arviz as az

    idata = az.from_dict(
        posterior={"latent_path": states.reshape(shape + (D,)).numpy()},
        posterior_predictive=predictive,
        observed_data=observed,
        constant_data={"positions": data.positions[idx], "actions": data.actions[idx]},
        coords=coords,
        dims=dims,
        attrs={"seed": seed, "delip_pyro_version": __version__, "n_draws": n_draws},
    )
    return idata


@torch.no_grad()
def exact_inference_data(model, data: TrajectoryDataset, episodes=None, n_draws: int = 100, points: int = 961, seed: int = 0) -> az.InferenceData:
    """Paths from a 1-D ``model``'s exact grid posterior (forward filtering, backward sampling on
    ``points`` cells, each draw spread uniformly within its cell) in the layout of
    :func:`posterior_inference_data`'s ``posterior`` and ``constant_data``: what a perfect guide would
    draw, so :func:`band_coverage` and :func:`plot_latent_path` tell the guide's limits from the model's."""
    from .inference.init.exact_guide import latent_grid
    from .inference.init.grid_hmm import posterior_cells

    if model.latent_dim != 1:
        raise ValueError(f"the exact posterior needs a 1-D latent, got latent_dim {model.latent_dim}")
    if n_draws < 1:
        raise ValueError(f"n_draws must be >= 1, got {n_draws}")
    idx, obs, act, rew = _tensors(data, episodes)
    gen = torch.Generator().manual_seed(seed)
    grid = latent_grid(model, points)
    cells = posterior_cells(model, grid, obs, act, rew, n_draws, gen)  # [B, n_draws, T]
    h = float(grid[1] - grid[0])
    paths = grid[cells] + h * (torch.rand(cells.shape, generator=gen, dtype=grid.dtype) - 0.5)
    import arviz as az

    return az.from_dict(
        posterior={"latent_path": paths.transpose(0, 1).numpy()[None, ..., None]},  # [chain, draw, episode, time, latent]
        constant_data={"positions": data.positions[idx], "actions": data.actions[idx]},
        coords={"episode": idx, "time": np.arange(act.shape[1]), "latent": [0]},
        dims={"latent_path": ["episode", "time", "latent"], "positions": ["episode", "time"], "actions": ["episode", "time"]},
        attrs={"seed": seed, "delip_pyro_version": __version__, "n_draws": n_draws, "source": f"exact grid posterior, {points} points"},
    )


def save_inference_data(idata: az.InferenceData, path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write ``idata`` as netCDF atomically; refuse to replace an existing file unless asked."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (pass overwrite=True to replace it)")
    with atomic_path(path, suffix=".nc") as tmp:
        idata.to_netcdf(str(tmp))
    return path


def load_inference_data(path: str | os.PathLike) -> az.InferenceData:
    """Read a netCDF file written by :func:`save_inference_data`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such netCDF file")
    import arviz as az

    try:
        return az.from_netcdf(str(path))
    except Exception as e:  # xarray/h5netcdf raise many types on foreign files
        raise ValueError(f"{path}: not a readable InferenceData netCDF file: {e}") from None


def position_map(idata: az.InferenceData, fit: str = "median") -> tuple[np.ndarray, float]:
    """Affine map from the latent to the true position, fitted on the posterior mean path.

    The latent is identified only up to a transformation; this is the diagnostic's monotone
    (affine) alignment, used for plots. ``fit``: least absolute deviations (``"median"``, the
    diagnostic's default), which the episodes a posterior places at a look-alike door cannot tilt,
    or least squares (``"mean"``; docs/findings.md#the-alignments-fit). Returns ``(coef [D + 1], r2)``,
    ``position ~ [s, 1] @ coef``; ``r2`` is the least-squares fit's either way.
    """
    s = idata.posterior["latent_path"].mean(("chain", "draw")).values  # [episode, time, latent]
    al = align(s, idata.constant_data["positions"].values, "affine", fit=fit)
    return np.asarray(al.position_coef), al.r2


def aligned_positions(idata: az.InferenceData, fit: str = "median") -> np.ndarray:
    """Every posterior draw of the latent path mapped to positions by :func:`position_map`,
    ``[chain, draw, episode, time]``."""
    coef, _ = position_map(idata, fit)
    s = idata.posterior["latent_path"].values
    return s @ coef[:-1] + coef[-1]


def band_coverage(idata: az.InferenceData, hdi_prob: float = 0.9, fit: str = "median") -> dict:
    """How often the HDI band of the aligned latent path (the one :func:`plot_latent_path` draws)
    holds the true position: over all steps and per episode, with the band's median width and the
    posterior mean's median distance from the truth. A calibrated posterior covers about
    ``hdi_prob`` of the steps. ``fit``: :func:`position_map`'s."""
    import arviz as az

    if not 0 < hdi_prob < 1:
        raise ValueError(f"hdi_prob must be in (0, 1), got {hdi_prob}")
    pos = aligned_positions(idata, fit)  # [chain, draw, episode, time]
    band = az.hdi(pos, hdi_prob=hdi_prob)  # [episode, time, 2]
    truth = idata.constant_data["positions"].values
    inside = (truth >= band[..., 0]) & (truth <= band[..., 1])
    return {
        "hdi_prob": hdi_prob,
        "alignment_fit": fit,
        "coverage": float(inside.mean()),
        "coverage_per_episode": inside.mean(axis=1).round(3).tolist(),
        "median_width": float(np.median(band[..., 1] - band[..., 0])),
        "median_error_of_mean": float(np.median(np.abs(pos.mean(axis=(0, 1)) - truth))),
    }


def predictive_spread(idata: az.InferenceData) -> dict:
    """Per signal (and the reward): the posterior predictive draws' sd about their mean, and the
    observed values' sd about that same mean, ``{name: (predicted, observed)}``. A predictive that
    is neither too wide nor too narrow has the two alike."""
    pp, od = idata.posterior_predictive, idata.observed_data
    pairs = [(name, pp["observations"].sel(signal=name).values, od["observations"].sel(signal=name).values)
             for name in pp["observations"]["signal"].values]
    if "rewards" in pp:
        pairs.append(("reward", pp["rewards"].values, od["rewards"].values))
    out = {}
    for name, draws, seen in pairs:  # draws [chain, draw, episode, time], seen [episode, time]
        mean = draws.mean(axis=(0, 1))
        out[str(name)] = (float(np.sqrt(((draws - mean) ** 2).mean())), float(np.sqrt(((seen - mean) ** 2).mean())))
    return out


@torch.no_grad()
def log_marginal_likelihood(
    model, guide, data: TrajectoryDataset, episodes=None, n_particles: int = 64, seed: int = 0,
    use_rewards: bool | None = None, max_rows: int = 2048,
) -> dict:
    """Importance-weighted estimate of ``log p(o, r | a)`` per episode, with the guide as proposal.

    Returns per-episode ``elbo`` (the mean log weight), ``first_draw`` (the first draw's log weight,
    a one-draw ELBO) and ``iwae`` (log mean weight, a tighter
    bound that approaches the marginal likelihood as ``n_particles`` grows), and their gap: how
    loose the ELBO is for this guide. ``use_rewards`` (default: when the data hold rewards) switches
    the model's reward site, as in :func:`~delip_pyro.inference.objectives.evaluate_elbo`. Episodes
    are scored a batch at a time, at most ``max_rows`` (episode, particle) pairs per batch (about
    0.5 GB for 100 steps); the global random state is left as it was.
    """
    if n_particles < 1:
        raise ValueError(f"n_particles must be >= 1, got {n_particles}")
    idx = np.arange(data.n_episodes) if episodes is None else np.asarray(episodes)
    if use_rewards is None:
        use_rewards = data.has_rewards
    device = next(model.parameters()).device
    obs, act, rew = data_tensors(data.subset(idx), device)
    if use_rewards and rew is None:
        raise ValueError("log_marginal_likelihood: use_rewards=True but the data hold no rewards")
    B = max(1, max_rows // n_particles)
    state = torch.get_rng_state()
    torch.manual_seed(seed)
    try:
        log_w = torch.cat([
            _log_weights(model, guide, obs[b : b + B], act[b : b + B], None if rew is None else rew[b : b + B], n_particles, use_rewards)
            for b in range(0, len(idx), B)
        ], 1)  # [n_particles, episodes]
    finally:
        torch.set_rng_state(state)
    elbo = log_w.mean(0)
    iwae = torch.logsumexp(log_w, 0) - math.log(n_particles)
    return {
        "episodes": idx.tolist(),
        "elbo": elbo.cpu().numpy(),
        "first_draw": log_w[0].cpu().numpy(),  # one draw's log weight: a one-draw ELBO per episode
        "iwae": iwae.cpu().numpy(),
        "gap": (iwae - elbo).cpu().numpy(),
        "n_particles": n_particles,
        "steps": int(act.shape[1]),
    }


def log_weights_by_site(model, guide, obs, act, rew, k: int, use_rewards: bool) -> dict[str, torch.Tensor]:
    """Each sample site's part of ``log p(o, r, s | a) - log q(s | o, r, a)`` for ``k`` guide draws
    per episode, ``{name: [k, B]}`` float64: the model's sites by name (``obs``, ``reward``, ``s_t``),
    the guide's ``-log q`` as ``q:s_t``. They sum to the log weight; the draws use torch's global RNG."""
    return draws_by_site(model, guide, obs, act, rew, k, use_rewards)[0]


def draws_by_site(model, guide, obs, act, rew, k: int, use_rewards: bool) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """:func:`log_weights_by_site`'s parts and the draws themselves, states ``[k, B, T, D]``."""
    B = act.shape[0]
    args = (repeat_draws(obs, k), repeat_draws(act, k), repeat_draws(rew, k))
    guide_tr = poutine.trace(guide.guide).get_trace(*args, register=False)
    model_args = args if use_rewards else args[:2] + (None,)
    model_tr = poutine.trace(poutine.replay(model.model, trace=guide_tr)).get_trace(*model_args, register=False)
    parts = {}
    for tr, sign, prefix in ((model_tr, 1.0, ""), (guide_tr, -1.0, "q:")):
        tr.compute_log_prob()
        for name, site in tr.nodes.items():
            if site["type"] == "sample" and not site_is_subsample(site):
                parts[prefix + name] = sign * site["log_prob"].reshape(k, B, -1).sum(-1).double()
    states = guide_tr.nodes["_RETURN"]["value"]
    return parts, states.reshape((k, B) + states.shape[1:])


def _log_weights(model, guide, obs, act, rew, k: int, use_rewards: bool) -> torch.Tensor:
    """``log p(o, r, s | a) - log q(s | o, r, a)`` of ``k`` guide draws per episode, ``[k, B]`` float64."""
    return sum(log_weights_by_site(model, guide, obs, act, rew, k, use_rewards).values())


# --- plots -----------------------------------------------------------------------------------
def plot_latent_path(idata: az.InferenceData, episode_index: int = 0, hdi_prob: float = 0.9, ax=None, fit: str = "median"):
    """The posterior over one episode's path (aligned to positions by :func:`position_map`'s ``fit``)
    with an HDI band, vs the truth."""
    import arviz as az
    import matplotlib.pyplot as plt

    ax = ax or plt.subplots(figsize=(9, 3.5))[1]
    pos = aligned_positions(idata, fit)[:, :, episode_index]  # [chain, draw, time]
    band = az.hdi(pos, hdi_prob=hdi_prob)  # [time, 2]
    t = idata.posterior["time"].values
    ax.fill_between(t, band[:, 0], band[:, 1], alpha=0.3, label=f"{int(hdi_prob * 100)}% HDI (aligned latent)")
    ax.plot(t, pos.mean(axis=(0, 1)), label="posterior mean")
    ax.plot(t, idata.constant_data["positions"].values[episode_index], "k--", lw=1, label="true position")
    _, r2 = position_map(idata, fit)
    ax.set_xlabel("t")
    ax.set_ylabel("position")
    ax.set_title(f"episode {int(idata.posterior['episode'].values[episode_index])}: latent path (affine R² {r2:.2f})")
    ax.legend(fontsize=8)
    return ax


def plot_predicted_signals(idata: az.InferenceData, episode_index: int = 0, hdi_prob: float = 0.9, axes=None):
    """Posterior predictive bands of the three signals (and the reward) vs what was observed."""
    import arviz as az
    import matplotlib.pyplot as plt

    pp, od = idata.posterior_predictive, idata.observed_data
    names = list(SIGNAL_NAMES) + (["reward"] if "rewards" in od else [])
    if axes is None:
        _, axes = plt.subplots(len(names), 1, figsize=(9, 1.6 * len(names)), sharex=True)
    t = idata.posterior["time"].values
    for ax, name in zip(axes, names):
        if name == "reward":
            draws = pp["rewards"].values[:, :, episode_index]
            seen = od["rewards"].values[episode_index]
        else:
            draws = pp["observations"].sel(signal=name).values[:, :, episode_index]
            seen = od["observations"].sel(signal=name).values[episode_index]
        band = az.hdi(draws, hdi_prob=hdi_prob)
        ax.fill_between(t, band[:, 0], band[:, 1], alpha=0.3, color="C1")
        ax.plot(t, draws.mean(axis=(0, 1)), color="C1", lw=1, label="predicted")
        ax.plot(t, seen, "k.", ms=2, label="observed")
        ax.set_ylabel(name)
    axes[0].legend(fontsize=8, ncol=2)
    axes[-1].set_xlabel("t")
    return axes


def plot_belief(positions: np.ndarray, weights: np.ndarray, true_positions=None, bins: int = 60, ax=None, extent=(-15, 15)):
    """A particle belief through an episode: ``positions [time, particles]``, ``weights`` alike.

    Drawn as a weighted histogram per step (position on the vertical axis, time on the other).
    """
    import matplotlib.pyplot as plt

    positions, weights = np.asarray(positions), np.asarray(weights)
    if positions.shape != weights.shape or positions.ndim != 2:
        raise ValueError(f"positions and weights must both be [time, particles], got {positions.shape} and {weights.shape}")
    ax = ax or plt.subplots(figsize=(9, 3.5))[1]
    edges = np.linspace(extent[0], extent[1], bins + 1)
    img = np.stack([np.histogram(p, bins=edges, weights=w)[0] for p, w in zip(positions, weights)], axis=1)
    img = img / np.maximum(img.sum(axis=0, keepdims=True), 1e-12)
    ax.imshow(img, origin="lower", aspect="auto", cmap="Greys", extent=(0, len(positions), extent[0], extent[1]))
    if true_positions is not None:
        ax.plot(np.arange(len(true_positions)) + 0.5, true_positions, "r-", lw=1, label="true position")
        ax.legend(fontsize=8)
    ax.set_xlabel("t")
    ax.set_ylabel("position")
    return ax
