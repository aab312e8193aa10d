"""Where a signal is on along a grid: its runs, their centres, the doors they match, the goal reward's peak."""

from __future__ import annotations

import numpy as np

from ..envs import DoorsConfig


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
