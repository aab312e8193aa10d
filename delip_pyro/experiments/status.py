"""What a sweep's folder holds, read without running anything: ``delip experiment --status OUT``."""

from __future__ import annotations

import json
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from .methods import REGISTRY, ExperimentConfig
from .summary import finished, read_results
from .sweep import DONE_MARKER, Cell, duration, plan_cells, resolve


class SweepStatusError(ValueError):
    """The folder is not a sweep's; the message says why."""


def _sweep(out: Path) -> tuple[ExperimentConfig, list[Cell] | None]:
    """The sweep's settings and the cells its runs planned (None: a sweep.json that lists none)."""
    path = out / "sweep.json"
    if not path.exists():
        raise SweepStatusError(f"{out}: no sweep.json, so no sweep has started in this folder")
    sweep = json.loads(path.read_text())
    config = ExperimentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in sweep["config"].items()})
    return config, [Cell.from_id(c) for c in sweep["planned"]] if sweep.get("planned") else None


def sweep_status(out_dir: str | os.PathLike) -> dict:
    """Cells planned, finished, failed and left; shared builds done, and those missing that a cell
    left needs; the mean wall seconds per (variant, method) of the finished cells, and from them
    the time left at the sweep's ``workers`` (a cell counts at its size's mean where one is timed,
    else its kind's, else the mean of every finished cell)."""
    out = Path(out_dir)
    config, cells = _sweep(out)
    cells = cells or plan_cells(config.variants, config.methods, config.train_episodes, config.seeds, REGISTRY)
    records = read_results(out / "results.jsonl")
    done = finished(records)  # the rule by which --resume skips a cell
    planned, ok = {c.cell_id for c in cells}, set(done)
    failed = sorted({r["cell_id"] for r in records if r.get("status", "ok") != "ok"} & planned - ok)
    left = [c for c in cells if c.cell_id not in ok]
    seconds, sized = defaultdict(list), defaultdict(list)
    for r in done.values():
        if "wall_seconds" in r:
            seconds[(r["variant"], r["method"])].append(float(r["wall_seconds"]))
            sized[(r["variant"], r["method"], r.get("train_episodes"))].append(float(r["wall_seconds"]))
    every = [s for v in seconds.values() for s in v]
    mean = {k: float(np.mean(v)) for k, v in seconds.items()}
    mean_sized = {k: float(np.mean(v)) for k, v in sized.items()}
    fallback = float(np.mean(every)) if every else None
    # a cell's cost grows with its data: its own size's pace where another seed has timed it
    todo_seconds = [mean_sized.get((c.variant, c.method, c.train_episodes), mean.get((c.variant, c.method), fallback)) for c in left]
    deps, needed = {}, set()  # every planned cell's builds; those the cells left still need
    for c in cells:
        spec = REGISTRY[c.method]
        for d in resolve(spec.needs)(c, config) if spec.needs else []:
            deps[d.key] = (out / "shared" / d.key / DONE_MARKER).exists()
            if c.cell_id not in ok:
                needed.add(d.key)
    return {
        "out": str(out),
        "cells": len(cells),
        "finished": len(planned & ok),
        "failed": failed,
        "left": [c.cell_id for c in left],
        "shared_built": sorted(k for k, v in deps.items() if v),
        "shared_missing": sorted(k for k in needed if not deps[k]),  # a build no cell left needs is not missing
        "mean_wall_seconds": {f"{v}/{m}": round(s, 1) for (v, m), s in sorted(mean.items())},
        "seconds_left": None if None in todo_seconds else round(sum(todo_seconds) / max(1, min(config.workers, os.cpu_count() or 1)), 1),
    }


def format_status(status: dict) -> str:
    """The status as a few lines for a terminal."""
    lines = [f"{status['out']}: {status['finished']} of {status['cells']} cells finished, "
             f"{len(status['left'])} left ({len(status['failed'])} of them failed before)"]
    if status["shared_missing"]:
        lines.append(f"shared builds missing: {', '.join(status['shared_missing'])} (not in the time estimate)")
    if status["left"]:
        eta = status["seconds_left"]
        lines.append("time left: " + ("unknown (no cell has finished yet)" if eta is None else f"about {duration(eta)} at the finished cells' pace"))
        lines.append("left: " + ", ".join(status["left"]))
    for cell_id in status["failed"]:
        lines.append(f"failed: {cell_id}")
    for kind, s in status["mean_wall_seconds"].items():
        lines.append(f"  {kind}: {s:.0f} s a cell")
    return "\n".join(lines)
