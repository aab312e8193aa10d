"""Aggregate a sweep's ``results.jsonl`` into ``summary.csv`` and the paper-style figures."""

from __future__ import annotations

import csv
import json
import math
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from ..io import atomic_path

# the experiment's variants, in the paper's order (the figure's panels follow it)
VARIANTS = ("full-env", "rewards-only", "changed-reward")

SUMMARY_COLUMNS = (
    "variant",
    "method",
    "train_episodes",
    "n_seeds",
    "mean_return",
    "stderr_return",
    "mean_regret",
    "stderr_regret",
    "stderr_basis",
    "mean_train_seconds",
    "model_ok_rate",
    "mean_guide_r2",
    "mean_elbo_gap",
)
REFERENCE_METHODS = ("oracle", "random", "full-info")


def read_results(path: str | os.PathLike) -> list[dict]:
    """The records of a ``results.jsonl``; a torn last line (an interrupted write) is ignored."""
    path = Path(path)
    if not path.exists():
        return []
    records = []
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise ValueError(f"{path}: line {i + 1} is not valid JSON") from None
    return records


def _stderr(values: np.ndarray) -> float:
    return float(values.std(ddof=1) / math.sqrt(values.size)) if values.size > 1 else float("nan")


def finished(records: list[dict]) -> dict[str, dict]:
    """The latest finished (``status == "ok"``; records without a status count as finished) record of
    each cell, keyed by ``cell_id``, in the order the cells first appear."""
    latest: dict[str, dict] = {}
    for r in records:
        if r.get("status", "ok") == "ok":
            latest[r.get("cell_id", str(len(latest)))] = r
    return latest


def summarise(records: list[dict]) -> list[dict]:
    """Mean and standard error over seeds per (variant, method, train_episodes).

    With a single seed the standard error falls back to the one over evaluation episodes
    (``stderr_basis`` says which). Failed cells are left out. The latest record of a cell wins.
    """
    latest = finished(records)
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in latest.values():
        groups[(r["variant"], r["method"], r.get("train_episodes"))].append(r)
    rows = []
    for (variant, method, n_train), rs in groups.items():
        ret = np.array([r["mean_return"] for r in rs], dtype=float)
        reg = np.array([r["mean_regret"] for r in rs], dtype=float)
        if len(rs) > 1:
            se_ret, se_reg, basis = _stderr(ret), _stderr(reg), "seeds"
        else:
            r = rs[0]
            se_ret = float(r.get("stderr_return", float("nan")))
            regrets = np.asarray(r.get("regrets", []), dtype=float)
            se_reg = _stderr(regrets) if regrets.size > 1 else float("nan")
            basis = "episodes"
        secs = [r.get("train_seconds") for r in rs if r.get("train_seconds") is not None]
        rows.append(
            {
                "variant": variant,
                "method": method,
                "train_episodes": n_train,
                "n_seeds": len(rs),
                "mean_return": float(ret.mean()),
                "stderr_return": se_ret,
                "mean_regret": float(reg.mean()),
                "stderr_regret": se_reg,
                "stderr_basis": basis,
                "mean_train_seconds": float(np.mean(secs)) if secs else None,
                **_quality_columns(rs),
            }
        )
    rows.extend(_ceiling_rows(latest.values()))
    rows.sort(key=lambda r: (r["variant"], r["method"], -1 if r["train_episodes"] is None else r["train_episodes"]))
    return rows


def model_ok(quality: dict) -> bool:
    """A model that found the world: all 4 doors, no spurious door and the goal reward."""
    return quality.get("doors_found") == 4 and quality.get("spurious_door_regions") == 0 and bool(quality.get("goal_reward_found"))


def _quality_columns(records: list[dict]) -> dict:
    """Over the seeds whose cell recorded a model-quality diagnostic (DELIP): the share of models that
    found the world, the guide's mean R^2 of position and the mean ELBO gap per step (else None)."""
    qs = [r["model_quality"] for r in records if r.get("model_quality")]
    gaps = [q["elbo_gap_per_step"] for q in qs if q.get("elbo_gap_per_step") is not None]
    return {"model_ok_rate": float(np.mean([model_ok(q) for q in qs])) if qs else None,
            "mean_guide_r2": float(np.mean([q["guide_r2_position"] for q in qs])) if qs else None,
            "mean_elbo_gap": float(np.mean(gaps)) if gaps else None}


def _ceiling_rows(records) -> list[dict]:
    """The full-information return per variant (``return + regret`` of any cell on a seed's
    evaluation episodes), as a reference row ``full-info`` with zero regret."""
    per_seed: dict[str, dict[int, float]] = defaultdict(dict)
    per_episode: dict[str, dict[int, np.ndarray]] = defaultdict(dict)  # one seed: its episodes give the error
    for r in records:
        per_seed[r["variant"]][r.get("seed", 0)] = r["mean_return"] + r["mean_regret"]
        if r.get("returns") and r.get("regrets"):
            per_episode[r["variant"]][r.get("seed", 0)] = np.asarray(r["returns"], float) + np.asarray(r["regrets"], float)
    rows = []
    for variant, by_seed in per_seed.items():
        v = np.array(list(by_seed.values()))
        if v.size > 1:
            se, basis = _stderr(v), "seeds"
        else:
            episodes = next(iter(per_episode[variant].values()), np.array([]))
            se, basis = _stderr(episodes), "episodes"
        rows.append({"variant": variant, "method": "full-info", "train_episodes": None, "n_seeds": v.size,
                     "mean_return": float(v.mean()), "stderr_return": se,
                     "mean_regret": 0.0, "stderr_regret": 0.0, "stderr_basis": basis, "mean_train_seconds": None,
                     "model_ok_rate": None, "mean_guide_r2": None, "mean_elbo_gap": None})
    return rows


def write_summary_csv(rows: list[dict], path: str | os.PathLike) -> Path:
    return _write_csv(rows, SUMMARY_COLUMNS, path)


COMPARISON_COLUMNS = ("variant", "train_episodes", "n_pairs", "mean_delip", "mean_drqn", "mean_difference",
                      "stderr_difference", "delip_ahead", "delip_model_ok")


def _paired(records: list[dict], side: str, sides: tuple[str, str], group: str) -> dict[tuple, list[dict]]:
    """Finished cells paired by seed: for each ``(r[group], train_episodes)``, one ``{r[side]: record}``
    per seed that has a cell of both ``sides`` (e.g. side "method", sides ("delip", "drqn"))."""
    latest = finished(records)
    by = defaultdict(dict)
    for r in latest.values():
        if r[side] in sides and r.get("train_episodes") is not None:
            by[(r[group], r["train_episodes"], r["seed"])][r[side]] = r
    groups = defaultdict(list)
    for (g, n, _seed), pair in by.items():
        if all(k in pair for k in sides):
            groups[(g, n)].append(pair)
    return dict(sorted(groups.items()))


def comparison_rows(records: list[dict], a: str = "delip", b: str = "drqn") -> list[dict]:
    """DELIP against DRQN per (variant, size), paired by seed (both learn from the same episodes and
    are scored on the same ones): the mean difference of returns with its standard error over
    seeds, the seeds on which DELIP is ahead, and those on which DELIP's model found the world."""
    rows = []
    for (variant, n), pairs in _paired(records, "method", (a, b), "variant").items():
        ra = np.array([p[a]["mean_return"] for p in pairs], float)
        rb = np.array([p[b]["mean_return"] for p in pairs], float)
        ok = [model_ok(p[a]["model_quality"]) for p in pairs if p[a].get("model_quality")]
        rows.append({"variant": variant, "train_episodes": n, "n_pairs": len(pairs), "mean_delip": float(ra.mean()),
                     "mean_drqn": float(rb.mean()), "mean_difference": float((ra - rb).mean()),
                     "stderr_difference": _stderr(ra - rb), "delip_ahead": int((ra > rb).sum()),
                     "delip_model_ok": int(sum(ok)) if ok else None})
    return rows


MOVED_GOAL_COLUMNS = ("method", "train_episodes", "n_pairs", "mean_standard", "mean_moved", "mean_difference",
                      "stderr_difference", "within_10")


def moved_goal_rows(records: list[dict], standard: str = "rewards-only", moved: str = "changed-reward") -> list[dict]:
    """The moved goal against the standard goal per (method, size), paired by seed (both start from
    the seed's pretraining and learn from rewarded episodes of the same size): the mean of
    ``moved - standard`` with its standard error over seeds, and the seeds within 10 of the standard
    (either way: a moved goal far above its standard goal says the standard cell failed)."""
    rows = []
    for (method, n), pairs in _paired(records, "variant", (standard, moved), "method").items():
        s = np.array([p[standard]["mean_return"] for p in pairs], float)
        m = np.array([p[moved]["mean_return"] for p in pairs], float)
        d = m - s
        rows.append({"method": method, "train_episodes": n, "n_pairs": len(pairs), "mean_standard": float(s.mean()),
                     "mean_moved": float(m.mean()), "mean_difference": float(d.mean()), "stderr_difference": _stderr(d),
                     "within_10": int((np.abs(d) <= 10).sum())})
    return rows


def write_moved_goal_csv(rows: list[dict], path: str | os.PathLike) -> Path:
    """``moved_goal.csv``: the moved goal against the standard goal, paired by seed."""
    return _write_csv(rows, MOVED_GOAL_COLUMNS, path)


def write_comparison_csv(rows: list[dict], path: str | os.PathLike) -> Path:
    """``comparison.csv``: DELIP against DRQN, paired by seed."""
    return _write_csv(rows, COMPARISON_COLUMNS, path)


def _write_csv(rows: list[dict], columns, path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=columns)
            w.writeheader()
            for r in rows:
                w.writerow({k: ("" if r[k] is None else r[k]) for k in columns})
    return path


QUALITY_CELL = ("cell_id", "variant", "train_episodes", "seed", "mean_return")
QUALITY_DIAGNOSTIC = ("doors_found", "spurious_door_regions", "goal_reward_found", "goal_reward_peak", "open_reward_max_elsewhere", "r2_position", "guide_r2_position",
                      "heldout_elbo_per_step", "heldout_iwae_per_step", "heldout_log_likelihood_per_step", "elbo_gap_per_step")
QUALITY_COLUMNS = QUALITY_CELL + ("model_ok",) + QUALITY_DIAGNOSTIC


def quality_rows(records: list[dict]) -> list[dict]:
    """One row per finished cell whose model was diagnosed (DELIP): its return beside its model's quality."""
    rows = []
    for r in (r for r in finished(records).values() if r.get("model_quality")):
        q = r["model_quality"]
        rows.append({**{k: r.get(k) for k in QUALITY_CELL}, "model_ok": model_ok(q), **{k: q.get(k) for k in QUALITY_DIAGNOSTIC}})
    rows.sort(key=lambda r: (r["variant"], r["train_episodes"], r["seed"]))
    return rows


def write_quality_csv(rows: list[dict], path: str | os.PathLike) -> Path:
    """``model_quality.csv``: each DELIP cell's return and the diagnostic of its model."""
    return _write_csv(rows, QUALITY_COLUMNS, path)


def plot_summary(rows: list[dict], path: str | os.PathLike, title: str | None = None) -> Path:
    """Mean return (top) and mean regret (bottom) vs training episodes, one column per variant.

    Learned methods are lines with error bars over a log axis; the reference agents (Oracle,
    random), which need no training data, are horizontal lines with a band.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    variants = sorted({r["variant"] for r in rows}, key=lambda v: (VARIANTS.index(v) if v in VARIANTS else len(VARIANTS), v))
    if not variants:
        raise ValueError("nothing to plot: the summary has no rows")
    fig, axes = plt.subplots(2, len(variants), figsize=(5 * len(variants), 7), squeeze=False, sharex="col")
    colors = {"delip": "C0", "drqn": "C1", "oracle": "C2", "random": "C7", "full-info": "k"}
    for j, variant in enumerate(variants):
        vrows = [r for r in rows if r["variant"] == variant]
        sizes = sorted({r["train_episodes"] for r in vrows if r["train_episodes"] is not None})
        for i, (key, label) in enumerate((("return", "mean return"), ("regret", "mean regret"))):
            ax = axes[i, j]
            if sizes:  # set before the reference lines, so that a single size gives a usable axis
                ax.set_xscale("log")
                ax.set_xlim(min(sizes) / 1.5, max(sizes) * 1.5)
            for method in sorted({r["method"] for r in vrows}):
                mrows = sorted(
                    (r for r in vrows if r["method"] == method),
                    key=lambda r: -1 if r["train_episodes"] is None else r["train_episodes"],
                )
                y = np.array([r[f"mean_{key}"] for r in mrows])
                e = np.nan_to_num(np.array([r[f"stderr_{key}"] for r in mrows], dtype=float))
                color = colors.get(method)
                if mrows[0]["train_episodes"] is None:
                    if sizes:
                        ax.axhline(y[0], ls="--", color=color, label=method)
                        ax.axhspan(y[0] - e[0], y[0] + e[0], color=color, alpha=0.15, lw=0)
                    else:
                        ax.errorbar([1], y[:1], yerr=e[:1], fmt="s", color=color, label=method, capsize=3)
                else:
                    x = [r["train_episodes"] for r in mrows]
                    ax.errorbar(x, y, yerr=e, marker="o", capsize=3, color=color, label=method)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(variant)
            else:
                ax.set_xlabel("training episodes")
        axes[0, j].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path, suffix=path.suffix) as tmp:
        fig.savefig(tmp, dpi=120, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path
