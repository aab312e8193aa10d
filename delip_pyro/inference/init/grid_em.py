"""Baum-Welch on a 1-D latent grid with free per-cell maps, and the wall-anchored start it needs.

The latent is a position on a grid, each action shifts it by a learned amount, and the observation
and reward means are free per grid cell: exact inference, no network. From a flat start EM lands in
a compressed world with doors missing (docs/findings.md#why-the-grid-em-start); rebuilding the maps by dead reckoning
from the two landmark signals (the walls), once EM has found the moves, finds the task's world.
Which signals are landmarks is found in the data (:func:`find_landmarks`) unless named.
:mod:`.start` uses the fit as the DELIP model's start; the probe
``research/probe_grid_em.py`` explores it.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass, replace
from typing import Callable, Literal

import torch

from ...envs import N_ACTIONS
from .grid_hmm import gaussian_emissions, move_matrices, resolvable_scale, smooth


class GridEMError(ValueError):
    """The grid EM cannot run on these data or settings; the message says why."""


class AnchorError(GridEMError):
    """The two landmarks' dead-reckoned frames share too few steps to set their distance."""


class LandmarkWarning(UserWarning):
    """No signal in the data qualifies as a landmark, or the landmarks cannot be placed: the grid EM
    runs without the anchored rebuild."""


@dataclass(frozen=True)
class GridEMConfig:
    """Settings of the grid EM. Defaults: the configuration that found all 4 doors and the goal
    reward on 5 of 5 seeds (docs/findings.md#why-the-grid-em-start), with moves learned from data."""

    points: int = 81
    half_width: float = 20.0  # the grid spans [-half_width, half_width]; its edges bound the latent
    log_var: float = -3.0  # every emission's log-variance (the paper's clamp value)
    move_log_var: float | None = None  # the moves' log-variance (None: log_var); the grid adds half a cell
    clip: float | None = None  # clip the moves' mean at +-clip (walls); None: linear moves, as the model's
    learn_moves: bool = True  # learn each action's shift (False: the moves passed in)
    init_moves_std: float = 1.0  # std of the random initial shifts
    freeze_moves: int = 10  # iterations before the shifts learn (the maps form first)
    iters: int = 50
    start: Literal["flat", "walls"] = "flat"  # flat: global means plus noise; walls: anchored at once
    walls_at: int = 41  # rebuild the maps from the landmarks with iteration N's moves (1-based; 0: never)
    init_noise: float = 0.05
    smooth_start: float = 4.0  # blur width after the first M-step, falling to 0 (coarse to fine)
    smooth_iters: int = 30
    # the anchored start's landmarks: two observation channels that each fire in one contiguous
    # region at one end of the world (here the left and right wall); None: found in the data
    # (find_landmarks). Their order does not matter: the rebuild reads the orientation from the data
    landmarks: tuple[int, ...] | None = None
    landmark_threshold: float = 0.5  # a signal above it is "on"
    landmark_persistence: float = 0.9  # find_landmarks: an action keeps a signal on if P(on next | on, action) >= this
    # find_landmarks: steps a signal must be on to be considered; 10 finds both walls in 2-3 more of
    # 20 datasets of 20-25 episodes than 20 did, and no wrong pair (docs/findings.md#the-landmarks-distance-by-likelihood)
    landmark_min_steps: int = 10
    anchor_bin: float = 0.5  # resolution of the dead-reckoned frames
    min_anchor_overlap: int = 50  # steps the two landmark frames must share to be placed
    # the rebuild scales the moves so that the landmarks sit this fraction of the grid's width
    # apart: the latent's scale is free, and EM's own can put the world past the grid's edges
    # (docs/findings.md#the-second-layout); 0 keeps EM's scale
    landmark_span: float = 0.75
    # how the walls_at rebuild sets the landmarks' distance: "agreement", the shift under which the
    # two frames' signals agree best; "likelihood", each of a ladder of distances (8-60 of the
    # longest move, and the agreement's) rebuilt and run for distance_iters EM iterations on the
    # first distance_episodes episodes, keeping the highest log-likelihood. With few episodes the
    # frames barely overlap and the agreement picks too short a world
    # (docs/findings.md#the-landmarks-distance-by-likelihood)
    distance_search: Literal["agreement", "likelihood"] = "likelihood"
    distance_episodes: int = 200
    distance_iters: int = 10
    # the likelihood search keeps the agreement's distance unless another beats it by more than this
    # (nats per step): where the agreement was wrong the best beat it by 0.029-0.15, and a compressed
    # world scored up to 0.0053 above a right one (docs/findings.md#the-searchs-tolerance)
    distance_tolerance: float = 0.02

    def __post_init__(self) -> None:
        problems = []
        if self.points < 2:
            problems.append(f"points must be >= 2, got {self.points}")
        for name in ("half_width", "anchor_bin"):
            if not getattr(self, name) > 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        if self.iters < 1:
            problems.append(f"iters must be >= 1, got {self.iters}")
        for name in ("walls_at", "freeze_moves", "smooth_iters", "min_anchor_overlap"):
            if getattr(self, name) < 0:
                problems.append(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.landmark_span < 1:
            problems.append(f"landmark_span must be in [0, 1) (a fraction of the grid's width; 0: EM's own scale), got {self.landmark_span}")
        if self.smooth_start < 0:
            problems.append(f"smooth_start must be >= 0, got {self.smooth_start}")
        if self.walls_at > self.iters:
            problems.append(f"walls_at ({self.walls_at}) is past the last iteration (iters {self.iters}): the maps would never be anchored; lower it, or 0 for never")
        if self.distance_search not in ("agreement", "likelihood"):
            problems.append(f"distance_search must be 'agreement' or 'likelihood', got {self.distance_search!r}")
        if not self.distance_tolerance >= 0:
            problems.append(f"distance_tolerance must be >= 0, got {self.distance_tolerance}")
        for name in ("distance_episodes", "distance_iters"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.start not in ("flat", "walls"):
            problems.append(f"start must be 'flat' or 'walls', got {self.start!r}")
        if self.landmarks is not None and (len(self.landmarks) != 2 or len(set(self.landmarks)) != 2 or min(self.landmarks) < 0):
            problems.append(f"landmarks must name two different observation channels (or none, to find them), got {self.landmarks}")
        if not 0 < self.landmark_persistence <= 1:
            problems.append(f"landmark_persistence must be in (0, 1], got {self.landmark_persistence}")
        if self.landmark_min_steps < 1:
            problems.append(f"landmark_min_steps must be >= 1, got {self.landmark_min_steps}")
        if problems:
            raise GridEMError("; ".join(problems))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["landmarks"] = None if self.landmarks is None else list(self.landmarks)
        return d

    def anchored(self) -> bool:
        """Whether the fit uses the landmarks (an anchored start or a rebuild)."""
        return self.start == "walls" or self.walls_at > 0

    def grid(self, dtype=torch.float64) -> torch.Tensor:
        """The latent grid ``[G]``."""
        return torch.linspace(-self.half_width, self.half_width, self.points, dtype=dtype)

    def move_scale(self) -> float:
        """The moves' standard deviation before the grid's widening."""
        return math.exp(0.5 * (self.log_var if self.move_log_var is None else self.move_log_var))


def emission_log_density(obs, act, rew, o_map, r_map, sd: float) -> torch.Tensor:
    """``log p(o_t, r_t | s_t = cell)`` ``[B, T, G]`` for ``obs [B, T, K]``, per-cell signal means
    ``o_map [G, K]`` and reward means ``r_map [G, A]`` (``rew=None``: observations only), every
    standard deviation ``sd``: :func:`~.grid_hmm.gaussian_emissions` with one scale."""
    r_loc = None if rew is None else r_map.T
    r_scale = None if rew is None else torch.full_like(r_loc, sd)
    return gaussian_emissions(obs, act, rew, o_map, torch.full_like(o_map, sd), r_loc, r_scale)


def m_step(gamma, obs, act, rew, prior_o, prior_r, n_actions: int, pseudo: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Posterior-weighted means per cell from ``gamma [B, T, G]``: ``(o_map [G, K], r_map [G, A]
    or None)``; ``pseudo`` counts of the global means keep unvisited cells defined."""
    w = gamma.sum((0, 1))
    o_map = (torch.einsum("btg,btk->gk", gamma, obs) + pseudo * prior_o) / (w[:, None] + pseudo)
    if rew is None:
        return o_map, None
    onehot = torch.nn.functional.one_hot(act, n_actions).to(gamma.dtype)
    wa = torch.einsum("btg,bta->ga", gamma, onehot)
    r_map = (torch.einsum("btg,bta,bt->ga", gamma, onehot, rew) + pseudo * prior_r) / (wa + pseudo)
    return o_map, r_map


def cell_variances(gamma, obs, act, rew, o_map, r_map, n_actions: int, prior_var: float,
                   pseudo: float = 1.0) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Posterior-weighted variances per cell about the maps ``o_map [G, K]``, ``r_map [G, A]``, from
    ``gamma [B, T, G]``: ``(o_var [G, K], r_var [G, A] or None)``, the variances' M-step from the
    first two moments; ``pseudo`` counts of ``prior_var`` keep rarely visited cells defined."""
    w = gamma.sum((0, 1))[:, None]
    o_sq = torch.einsum("btg,btk->gk", gamma, obs.square()) - 2 * o_map * torch.einsum("btg,btk->gk", gamma, obs) + o_map.square() * w
    o_var = (o_sq.clamp_min(0) + pseudo * prior_var) / (w + pseudo)
    if rew is None:
        return o_var, None
    onehot = torch.nn.functional.one_hot(act, n_actions).to(gamma.dtype)
    wa = torch.einsum("btg,bta->ga", gamma, onehot)
    r1, r2 = (torch.einsum("btg,bta,bt->ga", gamma, onehot, x) for x in (rew, rew.square()))
    r_var = ((r2 - 2 * r_map * r1 + r_map.square() * wa).clamp_min(0) + pseudo * prior_var) / (wa + pseudo)
    return o_var, r_var


def blur(grid: torch.Tensor, values: torch.Tensor | None, width: float) -> torch.Tensor | None:
    """``values [G, K]`` smoothed along the grid by a normalised Gaussian kernel of ``width``."""
    if values is None or width <= 0:
        return values
    k = torch.exp(-0.5 * ((grid[:, None] - grid[None, :]) / width) ** 2)
    return (k / k.sum(1, keepdim=True)) @ values


def find_landmarks(obs, act, config: GridEMConfig | None = None, n_actions: int | None = None) -> tuple[tuple[int, int] | None, dict]:
    """The two landmark channels of ``obs [B, T, K]`` under ``act [B, T]``, or None, and a report.

    A data-only test per channel: with "on" = above ``landmark_threshold``, the persistence
    ``P(on at t+1 | on at t, a_t = a)`` per action. A signal at one end of the world stays on under
    the actions that do not move the robot, and under the one that pushes it against that end; the
    others turn it off. A signal inside the world (a door) stays on only under the actions that do
    not move. So the actions that keep every persistent signal on are the no-move ones; a landmark
    is a channel, on for at least ``landmark_min_steps`` steps, that exactly one further action
    keeps on (its pushing action), and two landmarks are at opposite ends when their pushing
    actions differ. On the doors task (2,000 random-policy episodes, seeds 0-4; docs/findings.md,
    "Can the start find its own landmarks?") the persistence under left / right / open was
    1.00 / 0.26-0.29 / 1.00 for the left wall, 0.26-0.28 / 1.00 / 1.00 for the right wall and
    0.49-0.51 / 0.49-0.50 / 1.00 for the doors, against the 0.9 of ``landmark_persistence``.
    Trying every pair of signals and keeping the fit with the best held-out likelihood would cost
    a grid-EM run (minutes) per pair; this test takes 0.1 s on 2,000 episodes.

    The pair is ordered by pushing action (on the doors task: left wall, right wall). The report
    (JSON-ready) holds, per channel, the steps on and the persistence per action (None where no
    step took it), the no-move actions, each candidate's pushing action, the pair and, where none
    qualifies, the reason."""
    config = config or GridEMConfig()
    K = obs.shape[-1]
    A = int(act.max()) + 1 if n_actions is None else n_actions
    on = (obs > config.landmark_threshold).double()
    onehot = torch.nn.functional.one_hot(act[:, :-1], A).double()
    n_on = torch.einsum("btk,bta->ka", on[:, :-1], onehot)  # [K, A]: steps on, then action a
    n_stay = torch.einsum("btk,bta->ka", on[:, :-1] * on[:, 1:], onehot)  # ... and on at the next step
    on_steps, persistence, keeps = n_on.sum(1).long().tolist(), [], []
    for k in range(K):
        row = [round(float(n_stay[k, x] / n_on[k, x]), 3) if n_on[k, x] > 0 else None for x in range(A)]
        persistence.append(row)
        defined = on_steps[k] >= config.landmark_min_steps and None not in row
        keeps.append({x for x in range(A) if row[x] >= config.landmark_persistence} if defined else None)
    persistent = [s for s in keeps if s]
    stay = set.intersection(*persistent) if persistent else set()
    candidates = {}  # channel -> its pushing action
    for k, s in enumerate(keeps):
        if s is not None and len(s) < A and stay < s and len(s - stay) == 1:
            candidates[k] = next(iter(s - stay))

    def margin(k):  # the gap between the actions that keep channel k on and those that turn it off
        row = persistence[k]
        return min(row[x] for x in keeps[k]) - max(row[x] for x in range(A) if x not in keeps[k])

    best = {}  # pushing action -> the clearest candidate that it pushes
    for k in sorted(candidates, key=lambda k: (-margin(k), -on_steps[k], k)):
        best.setdefault(candidates[k], k)
    chosen = sorted(best.values(), key=lambda k: (-margin(k), k))[:2]  # more than two ends: the clearest two
    found = tuple(sorted(chosen, key=lambda k: candidates[k])) if len(chosen) == 2 else None
    reason = None
    if found is None:
        rare = [k for k in range(K) if keeps[k] is None]
        if len(rare) == K:
            reason = f"no signal is above {config.landmark_threshold} on at least {config.landmark_min_steps} steps (landmark_min_steps)"
        else:
            if not candidates:
                reason = (f"no signal stays on under exactly one action besides those that keep every persistent signal on "
                          f"(actions {sorted(stay)}; persistence >= {config.landmark_persistence})")
            else:
                reason = (f"only one end of the world has a landmark: channels {sorted(candidates)} stay on under action "
                          f"{sorted(set(candidates.values()))} besides {sorted(stay)}; two are needed, at opposite ends")
            if rare:
                reason += f"; channels {rare} are on too rarely to judge (fewer than {config.landmark_min_steps} steps, landmark_min_steps)"
    report = {
        "threshold": config.landmark_threshold,
        "on_steps": on_steps,
        "persistence": persistence,  # [channel][action]
        "no_move_actions": sorted(stay),
        "pushing_action": {str(k): v for k, v in candidates.items()},
        "landmarks": None if found is None else list(found),
        "reason": reason,
    }
    return found, report


def _landmark_frames(obs, act, moves, config: GridEMConfig) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per landmark: each step's dead-reckoned offset from the episode's last sighting of it (or,
    before the first sighting, back from that one) ``[B, T]``, and a mask of the steps so placed."""
    B, T = act.shape
    dtype = obs.dtype
    disp = torch.cat([torch.zeros(B, 1, dtype=dtype), torch.as_tensor(moves, dtype=dtype)[act[:, :-1]].cumsum(1)], 1)
    wall = obs[..., list(config.landmarks)] > config.landmark_threshold  # [B, T, 2]
    any_wall = wall.any(-1)
    t_idx = torch.arange(T).expand(B, T)
    frames = []
    for k in range(2):
        seen = wall[..., k]
        has = seen.any(1)
        first = torch.where(has, seen.int().argmax(1), torch.full((B,), T))
        last = torch.where(has, T - 1 - seen.flip(1).int().argmax(1), torch.full((B,), -1))
        # after the last sighting until the next contact with either landmark; before the first, back to t = 1
        nxt = torch.where(any_wall & (t_idx > last[:, None]), t_idx, torch.full_like(t_idx, T)).min(1).values
        after = has[:, None] & (t_idx > last[:, None]) & (t_idx < nxt[:, None])
        prev = torch.where(any_wall & (t_idx < first[:, None]), t_idx, torch.full_like(t_idx, -1)).max(1).values
        before = has[:, None] & (t_idx < first[:, None]) & (t_idx > prev[:, None])
        ref = torch.where(after, disp.gather(1, last.clamp(0, T - 1)[:, None]).expand(B, T), disp.gather(1, first.clamp(0, T - 1)[:, None]).expand(B, T))
        frames.append((disp - ref, after | before | seen))
    return frames


def wall_anchored_maps(obs, act, rew, moves, grid, prior_o, prior_r, config: GridEMConfig | None = None,
                       distance: float | None = None) -> tuple[torch.Tensor, torch.Tensor | None, float]:
    """An informed start ``(o_map [G, K], r_map [G, A] or None, landmark distance)`` from the two
    landmark signals: each step is placed by dead reckoning (``moves``) from its episode's nearest
    sighting of one landmark, one frame per landmark; the frames' distance is the one under which
    all signals agree best, and the two are centred on 0 (the prior's gauge). Signals and rewards
    are then averaged per grid cell. A given ``distance`` replaces the search."""
    config = config or GridEMConfig()
    B, T = act.shape
    n_actions = len(moves)
    if config.landmarks is None:
        found, search = find_landmarks(obs, act, config, n_actions)
        if found is None:
            raise GridEMError(f"no landmarks found in the data: {search['reason']}; name them with --grid-landmarks")
        config = replace(config, landmarks=found)
    frames = _landmark_frames(obs, act, moves, config)
    # moves learned mirrored (left = +) put the left landmark on the latent's right: search in the mirror
    placed_left = frames[0][0][frames[0][1]]
    orient = 1.0 if placed_left.numel() == 0 or float(placed_left.mean()) >= 0 else -1.0
    frames = [(orient * off, mask) for off, mask in frames]
    best_w = distance if distance is not None else _landmark_distance(obs, frames, config)
    if best_w is None:
        # EM can settle on a shrunken world (moves of 0.05-0.2 at 90 episodes), whose frames are too
        # short for the search's 8-60 units: search again in units of the longest step
        unit = max(abs(m) for m in moves)
        if 0 < unit < 0.5:
            found = _landmark_distance(obs, [(off / unit, mask) for off, mask in frames], config)
            best_w = None if found is None else found * unit
    if best_w is None:
        n_both = int((frames[0][1].any(1) & frames[1][1].any(1)).sum())
        raise AnchorError(
            f"too few steps are placed from both landmarks (channels {list(config.landmarks)}; {n_both} of {B} "
            f"episodes see both) to set their distance; use more episodes or a lower min_anchor_overlap"
        )
    pos = torch.full((B, T), float("nan"), dtype=grid.dtype)
    pos = torch.where(frames[0][1], -best_w / 2 + frames[0][0], pos)
    pos = torch.where(frames[1][1] & torch.isnan(pos), best_w / 2 + frames[1][0], pos)
    placed = ~torch.isnan(pos)
    cell = ((orient * pos[placed] - grid[0]) / (grid[1] - grid[0])).round().long().clamp(0, len(grid) - 1)
    G, bw = len(grid), config.anchor_bin
    # sums and counts per cell, spread over a bin's width: positions dead-reckoned from one
    # landmark share one fraction of a cell, and would leave every other cell empty
    n = blur(grid, torch.bincount(cell, minlength=G).to(grid.dtype)[:, None], bw)
    o_map = (blur(grid, torch.zeros(G, obs.shape[-1], dtype=grid.dtype).index_add_(0, cell, obs[placed]), bw) + prior_o) / (n + 1)
    r_map = None
    if rew is not None:
        onehot = torch.nn.functional.one_hot(act[placed], n_actions).to(grid.dtype)
        r_sums = blur(grid, torch.zeros(G, n_actions, dtype=grid.dtype).index_add_(0, cell, onehot * rew[placed][:, None]), bw)
        na = blur(grid, torch.zeros(G, n_actions, dtype=grid.dtype).index_add_(0, cell, onehot), bw)
        r_map = (r_sums + prior_r) / (na + 1)
    return o_map, r_map, best_w


def _landmark_distance(obs, frames, config: GridEMConfig) -> float | None:
    """The shift between the two landmark frames (``(offset [B, T], mask [B, T])`` each) under which
    every signal agrees best, searched over 8-60 units in bins of ``anchor_bin``; None where no shift
    has ``min_anchor_overlap`` steps placed from both."""
    bw = config.anchor_bin
    edges = torch.arange(-45.0, 45.0 + 1e-9, bw, dtype=obs.dtype)

    def binned(offset, mask):  # per-bin sums of every signal and counts
        i = torch.bucketize(offset[mask], edges).clamp(1, len(edges) - 1) - 1
        sums = torch.zeros(len(edges) - 1, obs.shape[-1], dtype=obs.dtype).index_add_(0, i, obs[mask])
        return sums, torch.bincount(i, minlength=len(edges) - 1).to(obs.dtype)

    # every signal: under a wrong distance one landmark's region falls inside the other's frame
    sig_l, n_l = binned(*frames[0])
    sig_r, n_r = binned(*frames[1])
    best, best_w = -float("inf"), None
    for shift in range(int(8 / bw), int(60 / bw)):  # right frame = left frame + shift bins
        a, b = slice(shift, None), slice(None, len(edges) - 1 - shift)
        w = torch.minimum(n_l[a], n_r[b])
        if w.sum() < config.min_anchor_overlap:
            continue
        diff = ((sig_l[a] / n_l[a, None].clamp_min(1) - sig_r[b] / n_r[b, None].clamp_min(1)) ** 2).sum(-1)
        score = -float((w * diff).sum() / w.sum())
        if score > best:
            best, best_w = score, shift * bw
    return best_w


def _rebuild(obs, act, rew, moves, grid, prior_o, prior_r, config: GridEMConfig, distance: float | None = None):
    """The wall-anchored maps with the moves scaled so that the landmarks sit
    ``config.landmark_span`` of the grid's width apart: ``(o_map, r_map, distance, moves)``. A given
    ``distance`` (in units of ``moves``) replaces the search."""
    o_map, r_map, distance = wall_anchored_maps(obs, act, rew, moves, grid, prior_o, prior_r, config, distance)
    if config.landmark_span > 0:
        factor = config.landmark_span * float(grid[-1] - grid[0]) / distance
        moves = tuple(m * factor for m in moves)
        o_map, r_map, distance = wall_anchored_maps(obs, act, rew, moves, grid, prior_o, prior_r, config, distance * factor)
    return o_map, r_map, distance, moves


def _em_step(o, a, r, o_map, r_map, moves, P, log_p0, grid, priors: tuple, config: GridEMConfig, it: int, n_actions: int):
    """One Baum-Welch iteration ``it`` (0-based) with the maps' ``priors`` ``(prior_o, prior_r)``:
    ``(log p per episode [B], o_map, r_map, moves, P)``."""
    prior_o, prior_r = priors
    ll, gamma = smooth(log_p0, P, emission_log_density(o, a, r, o_map, r_map, math.exp(0.5 * config.log_var)), a)
    o_map, r_map = m_step(gamma, o, a, r, prior_o, prior_r, n_actions)
    if config.learn_moves and it >= config.freeze_moves:
        # a Gaussian shift's M-step: the mean expected displacement E[s_t+1] - E[s_t] per action
        step = (gamma @ grid).diff(dim=1)
        moves = tuple(float(step[a[:, :-1] == k].mean()) if bool((a[:, :-1] == k).any()) else moves[k] for k in range(n_actions))
        P = move_matrices(grid, moves, resolvable_scale(grid, config.move_scale()), config.clip)
    width = config.smooth_start * (1 - it / config.smooth_iters) if config.smooth_iters > 0 else 0.0
    return ll, blur(grid, o_map, width), blur(grid, r_map, width), moves, P


def _distance_ladder(moves, config: GridEMConfig, found: float | None) -> list[float]:
    """The landmark distances the likelihood search tries, in units of ``moves``: 8 to 60 of the
    longest move, 20 % apart (EM refines the scale after the rebuild), and the agreement search's ``found``."""
    unit = max(abs(m) for m in moves)
    ladder = [unit * 8.0 * 1.2**k for k in range(int(math.log(60 / 8) / math.log(1.2)) + 1)]
    return sorted(set(ladder + ([found] if found is not None else [])))


def _likelihood_distance(obs, act, rew, moves, grid, log_p0, config: GridEMConfig, it: int, n_actions: int) -> tuple[float, dict]:
    """The landmark distance (units of ``moves``) whose rebuild, run on for ``config.distance_iters``
    EM iterations from iteration ``it`` (at most to the fit's last) on the first
    ``config.distance_episodes`` episodes, has the highest log-likelihood per step (the agreement
    search's, if within ``config.distance_tolerance`` of it); and a report: the agreement's distance
    (None: it found none), each tried ``[distance, log p per step]``, the chosen."""
    seen = [int(wall.any(1).sum()) for wall in (obs[..., list(config.landmarks)] > config.landmark_threshold).unbind(-1)]
    if min(seen) == 0:
        raise AnchorError(f"too few steps are placed from both landmarks (channels {list(config.landmarks)} are seen in "
                          f"{seen[0]} and {seen[1]} episodes) to set their distance; use more episodes")
    try:
        found = wall_anchored_maps(obs, act, None, moves, grid, obs.reshape(-1, obs.shape[-1]).mean(0), None, config)[2]
    except AnchorError:
        found = None
    sub = slice(0, config.distance_episodes)
    o, a, r = obs[sub], act[sub], None if rew is None else rew[sub]
    prior_o, prior_r = o.reshape(-1, o.shape[-1]).mean(0), None if r is None else r.mean()
    tried = []
    for d in _distance_ladder(moves, config, found):
        o_map, r_map, _, mv = _rebuild(o, a, r, moves, grid, prior_o, prior_r, config, distance=d)
        P = move_matrices(grid, mv, resolvable_scale(grid, config.move_scale()), config.clip)
        for k in range(min(config.distance_iters, config.iters - it)):
            _, o_map, r_map, mv, P = _em_step(o, a, r, o_map, r_map, mv, P, log_p0, grid, (prior_o, prior_r), config, it + k, n_actions)
        ll, _ = smooth(log_p0, P, emission_log_density(o, a, r, o_map, r_map, math.exp(0.5 * config.log_var)), a)
        tried.append([d, float(ll.mean() / a.shape[1])])
    best = max(tried, key=lambda t: t[1])
    at_found = next((ll for d, ll in tried if d == found), None)
    chosen = found if at_found is not None and at_found >= best[1] - config.distance_tolerance else best[0]
    return chosen, {"agreement": found, "tried": tried, "chosen": chosen}


@dataclass
class GridFit:
    """A grid-EM result: maps along ``grid [G]``, the moves per action, the visits per cell."""

    grid: torch.Tensor
    o_map: torch.Tensor  # [G, K]
    r_map: torch.Tensor | None  # [G, A]
    moves: tuple[float, ...]
    occupancy: torch.Tensor  # [G]: expected visits per cell over the training data
    history: list  # training log-likelihood per step, per iteration
    final_ll: float  # per step, with the final maps and moves
    landmark_distance: float | None  # of the last wall-anchored rebuild
    seconds: float = 0.0
    landmarks: tuple[int, ...] | None = None  # the channels the maps were anchored on (None: not anchored)
    # how they were chosen: "given" (GridEMConfig.landmarks), "found" or "none found" (find_landmarks),
    # with find_landmarks' report (the persistence per channel and action); None when the fit is not anchored
    landmark_search: dict | None = None
    # the variances per cell about the final maps under the final posterior (:func:`cell_variances`):
    # what an M-step of the variances would set; the fit itself holds every one at config.log_var
    o_var: torch.Tensor | None = None  # [G, K]
    r_var: torch.Tensor | None = None  # [G, A]
    # the likelihood search (units of the moves before the rebuild): the agreement search's distance,
    # each candidate's ``[distance, log p per step]`` ("tried") and the chosen; None where the
    # distance came from the agreement search alone or no rebuild ran
    distance_search: dict | None = None


def fit_grid_em(
    obs: torch.Tensor,
    act: torch.Tensor,
    rew: torch.Tensor | None,
    log_p0: torch.Tensor,
    config: GridEMConfig | None = None,
    moves: tuple[float, ...] | None = None,
    start_maps: tuple[torch.Tensor, torch.Tensor] | None = None,
    seed: int = 0,
    episodes_at: Callable[[int], torch.Tensor] | None = None,
    log: Callable[[str], None] | None = None,
    on_iteration: Callable[[int, float, tuple], None] | None = None,
    n_actions: int = N_ACTIONS,
    with_variances: bool = False,
) -> GridFit:
    """Baum-Welch for ``obs [B, T, K]`` (float64), ``act [B, T]``, ``rew [B, T]`` or None, with the
    latent's initial distribution ``log_p0 [G]`` on ``config.grid()``. ``moves`` are the shifts per
    action (with ``learn_moves``, where they start; None: random); ``start_maps`` replace the configured start;
    ``episodes_at(it)`` may choose a mask ``[B]`` of the episodes each iteration fits; ``log`` gets
    a line per iteration, ``on_iteration(it, log-likelihood per step, moves)`` a call. ``n_actions``
    sizes the random moves when ``moves`` is None. ``with_variances`` also reports the variances per
    cell (:func:`cell_variances`, ``GridFit.o_var`` and ``r_var``).

    With ``config.landmarks`` None the landmarks are found in ``obs`` (:func:`find_landmarks`);
    where no pair qualifies, the fit falls back to the unanchored flat start (no rebuild, as
    ``walls_at`` 0 and ``start`` "flat"), says why in a :class:`LandmarkWarning` and the log, and
    records it in ``GridFit.landmark_search``. Landmarks whose frames share too few steps to be
    placed (few episodes) fall back the same way, from the point of the rebuild, with
    ``landmark_search["anchored"]`` False. Such a fit often misses doors
    (docs/findings.md#why-the-grid-em-start); naming the landmarks anchors it."""
    config = config or GridEMConfig()
    t0 = time.perf_counter()
    config, landmark_search = _choose_landmarks(obs, act, config, n_actions if moves is None else len(moves), log)
    gen = torch.Generator().manual_seed(seed)
    dtype = obs.dtype
    grid = config.grid(dtype)
    G, A = len(grid), n_actions if moves is None else len(moves)
    sd = math.exp(0.5 * config.log_var)
    prior_o = obs.reshape(-1, obs.shape[-1]).mean(0)
    prior_r = rew.mean() if rew is not None else None
    if moves is None:
        moves = tuple((config.init_moves_std * torch.randn(A, generator=gen, dtype=dtype)).tolist())
    distance = None
    if start_maps is not None:
        o_map, r_map = (m.clone() if m is not None else None for m in start_maps)
    elif config.start == "walls":
        try:
            o_map, r_map, distance, moves = _rebuild(obs, act, rew, moves, grid, prior_o, prior_r, config)
        except AnchorError as e:
            config, landmark_search = _unanchored(config, landmark_search, e, log)
    if start_maps is None and config.start == "flat":
        o_map = prior_o + config.init_noise * torch.randn(G, obs.shape[-1], generator=gen, dtype=dtype)
        r_map = None if rew is None else prior_r + config.init_noise * torch.randn(G, A, generator=gen, dtype=dtype)
    scale = resolvable_scale(grid, config.move_scale())
    P = move_matrices(grid, moves, scale, config.clip)
    history, distance_report = [], None
    for it in range(config.iters):
        if config.walls_at and it + 1 == config.walls_at:
            try:
                given = None
                if config.distance_search == "likelihood":
                    given, distance_report = _likelihood_distance(obs, act, rew, moves, grid, log_p0, config, it, A)
                o_map, r_map, distance, moves = _rebuild(obs, act, rew, moves, grid, prior_o, prior_r, config, given)
                P = move_matrices(grid, moves, scale, config.clip)
                if log:
                    log(f"grid EM: maps rebuilt from the landmarks at iteration {it + 1}, {distance:.1f} apart "
                        f"(by {config.distance_search}), moves {[round(m, 2) for m in moves]}")
            except AnchorError as e:  # EM goes on with its own maps
                config, landmark_search = _unanchored(config, landmark_search, e, log)
        sub = episodes_at(it) if episodes_at is not None else slice(None)
        o, a = obs[sub], act[sub]
        r = rew[sub] if rew is not None else None
        ll, o_map, r_map, moves, P = _em_step(o, a, r, o_map, r_map, moves, P, log_p0, grid, (prior_o, prior_r), config, it, A)
        history.append(float(ll.mean() / act.shape[1]))
        if on_iteration:
            on_iteration(it, history[-1], moves)
        if log:
            log(f"grid EM iteration {it + 1}/{config.iters}: log p per step {history[-1]:.4f}, moves {[round(m, 2) for m in moves]}")
    ll, gamma = smooth(log_p0, P, emission_log_density(obs, act, rew, o_map, r_map, sd), act)
    o_var, r_var = cell_variances(gamma, obs, act, rew, o_map, r_map, A, sd**2) if with_variances else (None, None)
    return GridFit(grid, o_map, r_map, moves, gamma.sum((0, 1)), history, float(ll.mean() / act.shape[1]), distance,
                   time.perf_counter() - t0, config.landmarks if config.anchored() else None, landmark_search, o_var, r_var,
                   distance_report)


def _unanchored(config: GridEMConfig, search: dict | None, error: AnchorError, log) -> tuple[GridEMConfig, dict]:
    """The fit's settings and landmark report once its landmarks could not be placed: not anchored
    (flat, no rebuild), with a :class:`LandmarkWarning` and a log line that say why."""
    message = (f"grid EM: the landmarks {list(config.landmarks)} could not be placed ({error}); the maps are not "
               f"anchored (no rebuild), and such a fit often misses doors")
    return _flat(config, message, log), {**(search or {}), "anchored": False, "reason": str(error)}


def _flat(config: GridEMConfig, message: str, log) -> GridEMConfig:
    """The unanchored settings (flat start, no rebuild) of a fit that cannot use its landmarks,
    with ``message`` said as a :class:`LandmarkWarning` and in the log."""
    warnings.warn(message, LandmarkWarning, stacklevel=4)
    if log:
        log(message)
    return replace(config, start="flat", walls_at=0)


def _choose_landmarks(obs, act, config: GridEMConfig, n_actions: int, log) -> tuple[GridEMConfig, dict | None]:
    """The configuration the fit runs with (its landmarks named, or not anchored where none are
    found) and the search's report (None when the fit does not use landmarks)."""
    if not config.anchored():
        return config, None
    K = obs.shape[-1]
    if config.landmarks is not None and max(config.landmarks) >= K:
        raise GridEMError(f"landmarks {list(config.landmarks)} name a signal the data do not have (they have {K}: 0-{K - 1})")
    found, search = find_landmarks(obs, act, config, n_actions)
    if config.landmarks is not None:
        return config, {"source": "given", **search, "landmarks": list(config.landmarks), "found_in_data": search["landmarks"]}
    if found is None:
        message = (f"grid EM: no landmarks found in the data ({search['reason']}); the maps are not anchored "
                   f"(flat start, no rebuild), and such a fit often misses doors; name two landmark signals "
                   f"with --grid-landmarks to anchor it")
        return _flat(config, message, log), {"source": "none found", **search}
    if log:
        log(f"grid EM: landmarks {list(found)} found in the data (persistence per action "
            f"{[search['persistence'][k] for k in found]}, no-move actions {search['no_move_actions']})")
    return replace(config, landmarks=found), {"source": "found", **search}
