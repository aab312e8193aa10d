"""An informed start for the DELIP model and guide: a grid-EM fit, regressed into the networks.

SVI from a random start lands in the "missing door" optimum on most seeds, and so does exact EM on a
grid from a flat start: the optimum is the likelihood's, not the guide's (docs/findings.md#why-the-grid-em-start). EM
on a grid whose maps are rebuilt once from the landmark signals (:mod:`.grid_em`) finds
the world. This module carries such a fit into the model: the latent's first coordinate is the
grid's position, the (bounded) linear transition moves it by the learned shifts and stops at the
grid's edges, the observation and reward nets are regressed on the per-cell maps, and the guide
is fitted to that model's exact posterior on the training episodes (:mod:`.exact_guide`). SVI then
trains model and guide together (docs/findings.md#does-joint-svi-keep-the-model).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Callable, Literal

import torch
from torch.nn import functional as F

from ...diagnostics.regions import on_centres
from ..model import DelipModel
from ..objectives import fit_guide
from .exact_guide import GridPosterior, exact_log_likelihood, fit_guide_to_posterior
from .grid_em import GridEMConfig, GridFit, fit_grid_em


class InitializationError(ValueError):
    """The model cannot be initialised as asked; the message says why."""


@dataclass(frozen=True)
class InitConfig:
    """How the model and guide start before SVI. ``grid-em``: from a grid-EM fit of the first
    ``episodes`` training episodes (its settings: :class:`~delip_pyro.inference.init.grid_em.GridEMConfig`)."""

    # grid-em: measured (docs/findings.md#why-the-grid-em-start) to find all 4 doors and the goal reward where
    # SVI from a random start found them on 1 seed of 5
    method: Literal["random", "grid-em"] = "grid-em"
    episodes: int = 2000  # training episodes the grid EM fits (more: slower, a few minutes per 2,000)
    regress_steps: int = 3000  # Adam steps fitting the observation and reward nets to the maps
    regress_lr: float = 3e-3
    regress_margin: float = 5.0  # the nets also learn the maps' edge values this far beyond the grid
    # how the guide starts: "exact" fits it to the initialised model's exact grid posterior on the
    # training episodes (docs/findings.md#does-the-guide-localise); "sleep" by the sleep phase
    guide_start: Literal["exact", "sleep"] = "exact"
    guide_steps: int = 1500  # steps of the guide's start (either kind)
    guide_lr: float = 3e-3
    batch_size: int = 100
    exact_points: int = 241  # grid points of the exact posterior
    exact_draws: int = 16  # draws from each step's exact backward message per guide step
    # what the exact start fits: the log q of exact paths and the smoother's messages, or the messages
    # alone; "auto": the messages alone for a guide whose move is the model's (it cannot widen its
    # steps to the grid's jittered paths; docs/findings.md#the-models-move-in-the-guide), else both
    exact_targets: Literal["auto", "paths+messages", "messages"] = "auto"
    # the (linear or bounded) transition's log-variance after a grid-em start. None: the clamp the
    # start ran under (ModelConfig.clamp_transition_log_var, sd 0.08), so joint SVI continues the
    # model whose exact posterior the guide was fitted to; a number sets it (-3.0: the transition's
    # initial value, sd 0.22, which SVI otherwise takes up when the clamp lifts: the gap was larger
    # on 5 seeds of 5, docs/findings.md#the-transitions-variance-after-the-start)
    transition_log_var: float | None = None
    # what the observation and reward nets' log-variances learn from the fit: "clamp", the clamp value
    # every cell's variance was held at (ModelConfig.clamp_log_var); "fit", the fit's variance per
    # cell (GridFit.o_var, r_var, within the model's bounds), and the guide's start then fits that
    # model's posterior. Measured (docs/findings.md#the-starts-own-variances): "fit" gave seed 8 a start
    # with every door and 5.7 nats per step, but a guide 47-68 nats per step below such starts, and
    # joint SVI fell to 2.3-2.9; on small data it overfits unless the reward's sd is bounded
    # (ModelConfig.reward_min_log_var; docs/findings.md#the-rewards-bound-on-the-starts-own-variances)
    variances: Literal["clamp", "fit"] = "clamp"
    # the bounded transition's box: "fit", each wall moved in from the grid's edges, in steps of
    # box_step up to box_span, to where the model's exact likelihood of box_episodes training episodes
    # is highest; "grid", the grid's edges (+-GridEMConfig.half_width), beyond which the grid's moves
    # stop. The grid's box lets a robot pushed against a wall walk on into a wide wall zone, which the
    # task's robot does not; fitted, the default's guide R^2 rose on 5 seeds of 5 and every door
    # stayed (docs/findings.md#the-transitions-walls)
    box: Literal["grid", "fit"] = "fit"
    box_step: float = 0.5
    box_span: float = 8.0
    box_episodes: int = 500

    def __post_init__(self) -> None:
        if self.method not in ("random", "grid-em"):
            raise InitializationError(f"init method must be 'random' or 'grid-em', got {self.method!r}")
        if self.guide_start not in ("exact", "sleep"):
            raise InitializationError(f"init guide_start must be 'exact' or 'sleep', got {self.guide_start!r}")
        if self.variances not in ("clamp", "fit"):
            raise InitializationError(f"init variances must be 'clamp' or 'fit', got {self.variances!r}")
        if self.exact_targets not in ("auto", "paths+messages", "messages"):
            raise InitializationError(f"init exact_targets must be 'auto', 'paths+messages' or 'messages', got {self.exact_targets!r}")
        if self.exact_points < 8 or self.exact_draws < 1:
            raise InitializationError(f"init exact_points must be >= 8 and exact_draws >= 1, got {self.exact_points} and {self.exact_draws}")
        for name in ("episodes", "regress_steps", "batch_size"):
            if getattr(self, name) < 1:
                raise InitializationError(f"init {name} must be >= 1, got {getattr(self, name)}")
        if self.guide_steps < 0 or self.regress_margin < 0:
            raise InitializationError("init guide_steps and regress_margin must be >= 0")
        for name in ("regress_lr", "guide_lr"):
            if not getattr(self, name) > 0:
                raise InitializationError(f"init {name} must be > 0, got {getattr(self, name)}")
        if self.box not in ("grid", "fit"):
            raise InitializationError(f"init box must be 'grid' or 'fit', got {self.box!r}")
        if not (self.box_step > 0 and self.box_span >= self.box_step and self.box_episodes >= 1):
            raise InitializationError(f"init box_step must be > 0, box_span >= box_step and box_episodes >= 1, "
                                      f"got {self.box_step}, {self.box_span} and {self.box_episodes}")
        if self.transition_log_var is not None and not math.isfinite(self.transition_log_var):
            raise InitializationError(f"init transition_log_var must be a finite number or None, got {self.transition_log_var!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_saved(cls, d: dict) -> "InitConfig":
        """The start a checkpoint was made with; older ones named the guide's steps after the sleep phase, their only kind."""
        d = dict(d)
        if "sleep_steps" in d:
            d.setdefault("guide_start", "sleep")
            d["guide_steps"], d["guide_lr"] = d.pop("sleep_steps"), d.pop("sleep_lr", 3e-3)
        return cls(**d)


def _interp(grid: torch.Tensor, values: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``values [G, K]`` read at ``x [n]`` by linear interpolation, held constant beyond the grid: ``[n, K]``."""
    x = x.clamp(float(grid[0]), float(grid[-1]))
    i = torch.bucketize(x, grid).clamp(1, len(grid) - 1)
    w = ((x - grid[i - 1]) / (grid[i] - grid[i - 1]))[:, None]
    return (1 - w) * values[i - 1] + w * values[i]


def regress_maps(model: DelipModel, fit: GridFit, config: InitConfig, seed: int = 0) -> dict:
    """Fit the observation (and, if the fit has rewards, the reward) net's means to the grid maps,
    their log-variances to the clamp value or the fit's own (``config.variances``), at positions drawn
    uniformly over the grid and a margin; latent coordinates beyond the first are drawn from the
    prior, so the nets learn to ignore them. Returns the final root-mean-square errors."""
    gen = torch.Generator().manual_seed(seed)
    grid = fit.grid.float()
    o_map = fit.o_map.float()
    r_map = fit.r_map.float() if fit.r_map is not None else None
    D, K, A = model.latent_dim, model.obs_dim, model.n_actions
    params = list(model.observation.parameters()) + (list(model.reward.parameters()) if r_map is not None else [])
    opt = torch.optim.Adam(params, lr=config.regress_lr)
    lo, hi = float(grid[0]) - config.regress_margin, float(grid[-1]) + config.regress_margin
    prior_loc, prior_scale = (p.detach() for p in model.prior_params())
    o_lv, r_lv = _log_var_maps(model, fit, config)
    n = 512
    for _ in range(config.regress_steps):
        x = lo + (hi - lo) * torch.rand(n, generator=gen)
        s = prior_loc + prior_scale * torch.randn(n, D, generator=gen)
        s[:, 0] = x
        out = model.observation(s / model.config.net_input_scale)
        loss = F.mse_loss(out[:, :K], _interp(grid, o_map, x)) + 0.01 * F.mse_loss(out[:, K:], _interp(grid, o_lv, x))
        if r_map is not None:
            a = torch.randint(0, A, (n,), generator=gen)
            rout = model.reward(torch.cat([s / model.config.net_input_scale, F.one_hot(a, A).float()], -1))
            target = _interp(grid, r_map, x).gather(1, a[:, None])[:, 0]
            loss = loss + F.mse_loss(rout[:, 0], target) + 0.01 * F.mse_loss(rout[:, 1], _interp(grid, r_lv, x).gather(1, a[:, None])[:, 0])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        s = torch.zeros(len(grid), D)
        s[:, 0] = grid
        o_err = float(((model.observation_params(s)[0] - o_map) ** 2).mean().sqrt())
        r_err = None
        if r_map is not None:
            a = torch.arange(A).repeat(len(grid))
            r_pred = model.reward_params(s.repeat_interleave(A, 0), a)[0].reshape(len(grid), A)
            r_err = float(((r_pred - r_map) ** 2).mean().sqrt())
    return {"observation_rmse": o_err, "reward_rmse": r_err}


def _log_var_maps(model: DelipModel, fit: GridFit, config: InitConfig) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The log-variances the nets learn per grid cell, ``([G, K], [G, A] or None)``: the clamp value,
    or (``config.variances="fit"``) the fit's variances within the model's bounds."""
    shape_o, shape_r = fit.o_map.shape, None if fit.r_map is None else fit.r_map.shape
    if config.variances == "clamp":
        v = model.config.clamp_log_var
        return torch.full(shape_o, v), None if shape_r is None else torch.full(shape_r, v)
    if fit.o_var is None or (shape_r is not None and fit.r_var is None):
        raise InitializationError("init variances 'fit' needs a grid fit with its variances per cell (GridFit.o_var, r_var)")
    lo, hi = model.config.min_log_var, model.config.max_log_var
    o_lv = fit.o_var.log().clamp(lo, hi).float()
    return o_lv, None if shape_r is None else fit.r_var.log().clamp(lo, hi).float()


def transition_log_var(model: DelipModel, config: InitConfig) -> float | None:
    """The transition's log-variance the start leaves: ``config.transition_log_var``, or for None the
    clamp value the start ran under (None: the model does not clamp its transition, which keeps its own)."""
    if config.transition_log_var is not None:
        return config.transition_log_var
    if not model.config.clamp_transition:
        return None
    c = model.config.clamp_transition_log_var
    return model.config.clamp_log_var if c is None else c


def _check_log_var(model: DelipModel, log_var: float | None) -> None:
    """Refuse a transition log-variance outside the model's always-on bounds."""
    if log_var is not None and not model.config.min_log_var <= log_var <= model.config.max_log_var:
        raise InitializationError(f"init transition_log_var {log_var} is outside the model's bounds "
                                  f"[{model.config.min_log_var}, {model.config.max_log_var}]")


def set_transition(model: DelipModel, moves: tuple[float, ...], bound: float | None = None, log_var: float | None = None) -> None:
    """The linear transition as the grid's moves: identity in the state, action ``a`` shifting the
    first coordinate by ``moves[a]``, the other coordinates not at all; a bounded one also takes the
    grid's edges ``+-bound`` as its walls (the grid EM's moves stop there). ``log_var``, if given,
    becomes every action's log-variance."""
    if model.config.transition not in ("linear", "bounded"):
        raise InitializationError(f"the grid-em start needs the linear or bounded transition, not {model.config.transition!r}")
    _check_log_var(model, log_var)
    with torch.no_grad():
        tr = model.transition
        tr.A.copy_(torch.eye(model.latent_dim))
        tr.offset.zero_()
        tr.offset[:, 0] = torch.as_tensor(moves, dtype=tr.offset.dtype)
        if tr.bounded and bound is not None:
            tr.low[0], tr.high[0] = -bound, bound
        if log_var is not None:
            tr.log_var.fill_(log_var)


def _box_episodes(observations, actions, rewards, n: int, config: InitConfig) -> tuple:
    """The training episodes the box is scored on: those after the grid EM's first ``n`` if there are
    ``config.box_episodes`` of them, else the first ones."""
    m = config.box_episodes
    sl = slice(n, n + m) if len(actions) >= n + m else slice(0, min(m, len(actions)))
    return observations[sl].double(), actions[sl], None if rewards is None else rewards[sl].double()


def fit_box(model: DelipModel, obs, act, rew, config: InitConfig) -> dict | None:
    """Move the bounded transition's walls in from the grid's edges, first the upper then the lower,
    each to the candidate (``config.box_step`` apart over ``config.box_span``) with the highest exact
    log-likelihood per step of the episodes; returns the walls and each candidate's likelihood
    (None for an unbounded transition, which has no box)."""
    tr = model.transition
    if not getattr(tr, "bounded", False):
        return None
    tried = {}
    for side, sign in (("high", 1.0), ("low", -1.0)):
        wall = getattr(tr, side)
        edge = float(wall.detach()[0])
        scores = []
        for k in range(int(config.box_span / config.box_step + 1e-9) + 1):
            with torch.no_grad():
                wall[0] = edge - sign * k * config.box_step
            scores.append((exact_log_likelihood(model, obs, act, rew), float(wall.detach()[0])))
        best = max(scores)
        with torch.no_grad():
            wall[0] = best[1]
        tried[side] = [[round(w, 3), round(ll, 4)] for ll, w in scores]
    return {"low": float(tr.low.detach()[0]), "high": float(tr.high.detach()[0]), "tried": tried}


def initialize_from_grid_em(
    model: DelipModel,
    guide,
    observations: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor | None,
    config: InitConfig,
    grid_config: GridEMConfig,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
    progress: bool = False,
) -> dict:
    """Start ``model`` and ``guide`` from a grid-EM fit of ``observations [N, T, 3]``, ``actions [N, T]``,
    ``rewards [N, T]`` or None (the first ``config.episodes``). The model's variance clamp should be
    set as training will begin, since the guide's sleep phase simulates from it; with
    ``config.variances="fit"`` the start lifts it for the observation and reward nets, whose
    variances are then the fit's. Returns a report
    (moves, landmark distance, regression errors, the sleep loss, seconds per stage)."""
    tr_log_var = transition_log_var(model, config)
    _check_log_var(model, tr_log_var)  # before the minutes of grid EM
    n = min(config.episodes, len(actions))
    obs = observations[:n].double()
    act = actions[:n]
    rew = rewards[:n].double() if rewards is not None else None
    grid = grid_config.grid()
    loc, scale = (float(v[0]) for v in model.prior_params())
    log_p0 = torch.log_softmax(torch.distributions.Normal(loc, scale).log_prob(grid), 0)
    t0 = time.perf_counter()
    with _bar(progress, grid_config.iters, "grid EM") as bar:
        def on_iteration(it, ll, moves):
            bar.update(1)
            bar.set_postfix(log_p=f"{ll:.3f}", moves=" ".join(f"{m:+.2f}" for m in moves))

        try:
            fit = fit_grid_em(obs, act, rew, log_p0, grid_config, seed=seed, log=log, on_iteration=on_iteration,
                              n_actions=model.n_actions, with_variances=config.variances == "fit")
        except ValueError as e:
            raise InitializationError(f"grid-em start: {e}") from None
    t1 = time.perf_counter()
    set_transition(model, fit.moves, grid_config.half_width, tr_log_var)
    errors = regress_maps(model, fit, config, seed=seed)
    if config.variances == "fit":  # the guide's start fits the posterior of the model with those variances
        model.set_variance_clamp(False, parts=("observation", "reward"))
    t_box = time.perf_counter()
    box = fit_box(model, *_box_episodes(observations, actions, rewards, n, config), config) if config.box == "fit" else None
    t2 = time.perf_counter()
    torch.manual_seed(seed)
    guide_losses = _start_guide(model, guide, observations, actions, rewards, config, seed, progress)
    t3 = time.perf_counter()
    doors = on_centres(fit.grid.numpy(), fit.o_map[:, 2].numpy()) if fit.o_map.shape[1] > 2 else []
    report = {
        "method": "grid-em",
        "episodes": n,
        "moves": [round(m, 4) for m in fit.moves],
        "transition_log_var": tr_log_var,  # None: the transition keeps its own
        "landmarks": None if fit.landmarks is None else list(fit.landmarks),  # the signals the maps were anchored on
        "landmark_search": fit.landmark_search,  # given or found (find_landmarks: persistence per signal and action)
        "landmark_distance": fit.landmark_distance,
        "distance_search": _distance_report(grid_config, fit),
        "grid_log_likelihood_per_step": fit.final_ll,
        "box": box,  # the transition's walls and the likelihood of each tried (init box "fit"); None: the grid's edges
        "doors_along_latent": doors,
        **errors,
        "guide_start": config.guide_start,
        "exact_targets": exact_targets(config, guide.config) if config.guide_start == "exact" else None,
        "guide_loss_first_last": [guide_losses[0], float(sum(guide_losses[-50:]) / len(guide_losses[-50:]))] if guide_losses else None,
        "seconds": {"grid_em": round(t1 - t0, 1), "regression": round(t_box - t1, 1), "box": round(t2 - t_box, 1), "guide": round(t3 - t2, 1)},
    }
    if log:
        source = (fit.landmark_search or {}).get("source", "not used")
        walls = "" if box is None else f", the transition's walls at {box['low']:+.1f} and {box['high']:+.1f}"
        log(f"grid-em start: landmarks {report['landmarks']} ({source}), moves {report['moves']}{walls}, doors along the latent {doors}, regression rmse "
            f"{errors['observation_rmse']:.3f}, {report['seconds']}")
    return report


def _distance_report(grid_config: GridEMConfig, fit) -> dict:
    """How the rebuild set the landmarks' distance, for the start's report (units of EM's moves then)."""
    d = fit.distance_search
    if d is None:
        return {"method": grid_config.distance_search}
    return {"method": "likelihood", "agreement": None if d["agreement"] is None else round(d["agreement"], 3),
            "chosen": round(d["chosen"], 3), "tried": [[round(w, 3), round(ll, 4)] for w, ll in d["tried"]]}


def _start_guide(model, guide, observations, actions, rewards, config: InitConfig, seed: int, progress: bool) -> list[float]:
    """The guide's start against the initialised model (``config.guide_start``), on the first
    ``config.episodes`` training episodes; returns its loss per step."""
    if not config.guide_steps:
        return []
    n = min(config.episodes, len(actions))
    with _bar(progress, config.guide_steps, f"guide ({config.guide_start} posterior)") as bar:
        def on_step(loss):
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.3f}")

        if config.guide_start == "sleep":
            return fit_guide(model, guide, actions[:n], config.guide_steps, config.batch_size, config.guide_lr,
                             with_rewards=rewards is not None, on_step=on_step)
        rew = rewards[:n] if rewards is not None else None
        posterior = GridPosterior.for_guide(model, guide.config, observations[:n], actions[:n], rew, points=config.exact_points)
        return fit_guide_to_posterior(guide, posterior, observations[:n], actions[:n], rew, config.guide_steps, config.batch_size,
                                      config.guide_lr, n_points=config.exact_draws, seed=seed, on_step=on_step,
                                      fit_paths=exact_targets(config, guide.config) == "paths+messages")


def exact_targets(config: InitConfig, guide_config) -> str:
    """What the exact start fits for this guide: ``config.exact_targets``, with "auto" resolved."""
    if config.exact_targets != "auto":
        return config.exact_targets
    return "messages" if guide_config.uses_model_move else "paths+messages"


def _bar(progress: bool, total: int, desc: str):
    """A tqdm bar (a context manager) that shows nothing unless ``progress``."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, dynamic_ncols=True, disable=not progress)
