"""The latent of a fitted model aligned with the true position by a monotone map.

The latent is identified only up to a transformation, so it is aligned with the true position of
held-out trajectories (used for diagnostics only) by a *monotone* map, affine by default or isotonic
(1-D latent), never by free binning (which can "find" doors in a latent that ignores position).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def _median_fit(X: np.ndarray, x: np.ndarray, coef: np.ndarray, iters: int = 100) -> np.ndarray:
    """Least absolute deviations of ``x [M]`` on ``X [M, P]`` by iteratively reweighted least
    squares from ``coef [P]``: the conditional median, which a minority of gross errors cannot move."""
    floor = 1e-4 * max(float(x.std()), 1e-12)
    for _ in range(iters):
        w = np.sqrt(1.0 / np.maximum(np.abs(x - X @ coef), floor))
        new, *_ = np.linalg.lstsq(X * w[:, None], x * w, rcond=None)
        done = np.abs(new - coef).max() < 1e-9 * (1.0 + np.abs(coef).max())
        coef = new
        if done:
            break
    return coef


def align(states: np.ndarray, positions: np.ndarray, method: str = "affine", fit: str = "mean") -> Alignment:
    """Fit the monotone latent-position map from ``states [N, T, D]`` and ``positions [N, T]``.
    ``fit``: the affine map's position estimate is the conditional ``"mean"`` of position given the
    latent (least squares) or its ``"median"`` (least absolute deviations). ``r2`` is the least
    squares fit's either way."""
    if fit not in ("mean", "median"):
        raise ValueError(f"alignment fit must be 'mean' or 'median', got {fit!r}")
    s = states.reshape(-1, states.shape[-1]).astype(np.float64)
    x = positions.reshape(-1).astype(np.float64)
    X = np.concatenate([s, np.ones((len(s), 1))], axis=1)
    coef, *_ = np.linalg.lstsq(X, x, rcond=None)
    resid = x - X @ coef
    r2 = float(1 - resid.var() / x.var()) if x.var() > 0 else 0.0
    if fit == "median":
        # a posterior that places some episodes at the wrong one of alike doors errs by a door's
        # spacing; least squares dilutes the slope by those errors and reads the doors nearer the middle
        # (docs/findings.md#the-alignments-fit)
        coef = _median_fit(X, x, coef)
    # the latent of each position: regress the latent on its own position estimate u = coef . [s, 1],
    # not on the true x. A posterior mean is calibrated (E[x | s] = s for the exact one) but shrunk
    # towards the prior where it is unsure, so regressing s on x would underestimate the slope and
    # misplace every door; on u the map is consistent: coef . [to_latent(x), 1] = x
    # (docs/findings.md#how-the-diagnostic-aligns-states).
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
