"""The sweep engine: cells, their shared dependencies, parallel execution, resume, failure capture.

A *cell* is one (variant, method, training episodes, seed). Methods are looked up by name in a
registry of ``"module:function"`` strings, so that worker processes (local or Ray) can import
them. What several cells share (a seed's reward-free pretraining) is a *dependency*: built once
into the folder ``<key>`` of the sweep's ``shared`` folder, and reused by every cell and by a resumed sweep.
"""

from __future__ import annotations

import concurrent.futures as cf
import importlib
import json
import multiprocessing as mp
import os
import signal
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from tqdm.auto import tqdm

from .. import __version__
from ..io import atomic_write_json, source_commit
from .summary import (comparison_rows, finished, moved_goal_rows, plot_summary, quality_rows, read_results, summarise,
                      write_comparison_csv, write_moved_goal_csv, write_quality_csv, write_summary_csv)


@dataclass(frozen=True)
class Cell:
    """One point of the sweep; ``train_episodes`` is None for agents that learn nothing."""

    variant: str
    method: str
    train_episodes: int | None
    seed: int

    @property
    def cell_id(self) -> str:
        n = "ref" if self.train_episodes is None else f"n{self.train_episodes}"
        return f"{self.variant}/{self.method}/{n}/s{self.seed}"

    @classmethod
    def from_id(cls, cell_id: str) -> "Cell":
        """The cell of a ``cell_id`` ("variant/method/n25/s0", or ".../ref/s0")."""
        variant, method, n, seed = cell_id.split("/")
        return cls(variant, method, None if n == "ref" else int(n[1:]), int(seed[1:]))

    def workdir(self, sweep_dir: str | os.PathLike) -> Path:
        """The folder of this cell's files (its model, its agent) under a sweep's directory."""
        return Path(sweep_dir) / "cells" / self.cell_id.replace("/", "_")


@dataclass(frozen=True)
class Dependency:
    """Something cells share, built once by ``build(config, path, **args)`` into the folder ``path``."""

    key: str
    build: str  # "module:function"
    args: tuple = ()  # (name, value) pairs, hashable


@dataclass(frozen=True)
class MethodSpec:
    """How to run a method: ``run(cell, config, deps, workdir) -> dict`` and its dependencies."""

    run: str  # "module:function"
    needs: str | None = None  # "module:function" (cell, config) -> list[Dependency]
    learns: bool = True  # False: one reference cell per (variant, seed), no training episodes


def resolve(qualname: str) -> Callable:
    module, _, name = qualname.partition(":")
    return getattr(importlib.import_module(module), name)


def plan_cells(variants, methods, train_episodes, seeds, registry: dict[str, MethodSpec]) -> list[Cell]:
    """Every cell of the grid, reference agents once per (variant, seed)."""
    unknown = [m for m in methods if m not in registry]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; known: {sorted(registry)}")
    cells = []
    for seed in seeds:
        for variant in variants:
            for method in methods:
                if registry[method].learns:
                    cells.extend(Cell(variant, method, int(n), int(seed)) for n in train_episodes)
                else:
                    cells.append(Cell(variant, method, None, int(seed)))
    return cells


def _execute_cell(cell: Cell, spec: MethodSpec, config, deps: dict[str, str], workdir: str) -> dict:
    """Run one cell in whatever process it lands in; never raises: errors become records."""
    t0 = time.time()
    base = {"cell_id": cell.cell_id, **asdict(cell)}
    try:
        result = resolve(spec.run)(cell, config, {k: Path(v) for k, v in deps.items()}, Path(workdir))
        record = {**result, **base, "status": "ok"}
    except Exception as e:  # a failing cell is recorded and the sweep goes on
        record = {**base, "status": "error", "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
    record["wall_seconds"] = time.time() - t0
    return record


DONE_MARKER = "DONE"


def _build_dependency(dep: Dependency, config, path: str) -> tuple[str, str | None]:
    """Build into ``path``; only a build that returns marks it done (a crashed one is rebuilt)."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
        resolve(dep.build)(config, Path(path), **dict(dep.args))
        (Path(path) / DONE_MARKER).write_text("ok\n")
        return dep.key, None
    except Exception as e:
        return dep.key, f"{type(e).__name__}: {e}\n{traceback.format_exc()}"


def _worker_init(threads: int) -> None:
    """A pool worker's setup: its torch threads, and a watch that ends the worker once its sweep
    is gone (a sweep killed by SIGKILL cannot stop its workers, and they would go on writing)."""
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    threading.Thread(target=_exit_when_orphaned, args=(os.getppid(),), daemon=True).start()


def _exit_when_orphaned(parent: int, every_s: float = 1.0) -> None:
    """End this process once its parent ``parent`` has died (the process is then adopted)."""
    while os.getppid() == parent:
        time.sleep(every_s)
    os._exit(1)


@dataclass(eq=False)
class _Deferred:
    """A call queued on the serial executor."""

    fn: Callable
    args: tuple


class _Executor:
    """Run callables serially, on a local process pool, or on Ray, behind one small interface."""

    def __init__(self, backend: str, workers: int, ray_address: str | None = None):
        self.backend = backend
        self.pool = None
        self._queue: list[_Deferred] = []
        if backend == "local" and workers > 1:
            ctx = mp.get_context("spawn")
            self.pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init, initargs=(1,))
        elif backend == "ray":
            try:
                import ray
            except ImportError:
                raise ValueError("--backend ray needs Ray: pip install 'delip-pyro[ray]'") from None
            if not ray.is_initialized():
                ray.init(address=ray_address) if ray_address else ray.init()
            self._ray = ray
            self._remote = ray.remote(lambda fn, *args: fn(*args))
        elif backend not in ("local", "ray"):
            raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")

    def submit(self, fn, *args):
        """Queue ``fn(*args)``; returns a handle for :meth:`next_done`. Without a pool the call runs
        when :meth:`next_done` reaches it, in the order submitted."""
        if self.backend == "ray":
            return self._remote.remote(fn, *args)
        if self.pool is None:
            handle = _Deferred(fn, args)
            self._queue.append(handle)
            return handle
        return self.pool.submit(fn, *args)

    def next_done(self, handles) -> tuple[object, object]:
        """The first of ``handles`` to finish, and its result."""
        if self.backend == "ray":
            done, _ = self._ray.wait(list(handles), num_returns=1)
            return done[0], self._ray.get(done[0])
        if self.pool is None:
            handle = self._queue.pop(0)
            return handle, handle.fn(*handle.args)
        done, _ = cf.wait(list(handles), return_when=cf.FIRST_COMPLETED)
        fut = next(iter(done))
        return fut, fut.result()

    def close(self, abort: bool = False):
        """Shut the pool down when its running calls end or, with ``abort`` (the sweep was
        interrupted), stop them at once: left running, they would go on writing into the cell
        folders that a resumed sweep reuses."""
        if self.pool is None:
            return
        if abort:  # ProcessPoolExecutor has no public way to stop its workers before Python 3.14
            for proc in list((getattr(self.pool, "_processes", None) or {}).values()):
                proc.terminate()
        self.pool.shutdown(wait=True, cancel_futures=True)


def _exit_on_sigterm() -> Callable[[], None]:
    """Make SIGTERM raise SystemExit in the main thread, so that a stopped sweep stops its workers
    too; returns the function that puts the previous handler back."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def _exit(signum, frame):
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, _exit)
    return lambda: signal.signal(signal.SIGTERM, previous)


# settings that choose which cells run, or how many at once, not what a cell computes: a sweep may
# be resumed with more seeds or sizes, or one seed at a time
RUN_ONLY_SETTINGS = ("variants", "methods", "train_episodes", "seeds", "workers")


def check_same_protocol(sweep_json: Path, config_dict: dict) -> None:
    """Refuse to resume a sweep under other settings: its finished cells would mix two protocols."""
    if not sweep_json.exists():
        return
    before = json.loads(sweep_json.read_text()).get("config", {})
    now = json.loads(json.dumps(config_dict, default=str))  # tuples as the file holds them: lists
    differ = sorted(k for k in set(before) | set(now) if k not in RUN_ONLY_SETTINGS and before.get(k) != now.get(k))
    if differ:
        shown = "; ".join(f"{k}: {before.get(k)!r} there, {now.get(k)!r} now" for k in differ[:4])
        raise ValueError(f"{sweep_json}: the sweep ran with other settings ({shown}); resume it with the same "
                         "preset and options, or start a new sweep in another folder")


def _planned_before(sweep_json: Path) -> list[str]:
    return json.loads(sweep_json.read_text()).get("planned", []) if sweep_json.exists() else []


def cell_line(record: dict, finished: int, total: int, left: int, seconds_per_cell: float) -> str:
    """One progress line for a finished cell: its return (or error), time, the cells left and the
    time to finish at ``seconds_per_cell`` (the sweep's pace so far, workers included)."""
    if record.get("status") == "ok":
        what = f"return {record.get('mean_return', float('nan')):.2f} +- {record.get('stderr_return', float('nan')):.2f}"
    else:
        what = f"FAILED ({record.get('error', '?').splitlines()[0][:120]})"
    eta = left * seconds_per_cell
    return (f"cell {finished}/{total} {record['cell_id']}: {what}, {record.get('wall_seconds', 0):.0f} s; "
            f"{left} left, about {duration(eta)} to go")


def duration(seconds: float) -> str:
    """``seconds`` as "N min" or "H h MM min"."""
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min"


@dataclass
class SweepOutcome:
    out_dir: Path
    ran: int
    skipped: int
    failed: list[str] = field(default_factory=list)
    summary_rows: list[dict] = field(default_factory=list)
    figure: Path | None = None


@dataclass
class _Pace:
    """What a cell's progress line needs: the cells finished before this run, the sweep's size, the
    workers, and the wall time of the cells run so far (their mean over the workers is the pace)."""

    skipped: int
    total: int
    workers: int
    cell_seconds: float = 0.0
    ran: int = 0

    def add(self, record: dict, left: int) -> str:
        """Count the finished cell ``record``; its progress line, with ``left`` cells still to finish."""
        self.ran += 1
        self.cell_seconds += record.get("wall_seconds", 0.0)
        return cell_line(record, self.skipped + self.ran, self.total, left, self.cell_seconds / self.ran / self.workers)


def _run_graph(executor, todo, deps_of, missing, dep_path, config, registry, out, append, pace: _Pace, progress, log) -> int:
    """Build the ``missing`` dependencies and run the ``todo`` cells on ``executor``; a cell starts as
    soon as its own dependencies are built, while others still build. Each finished cell's record goes
    to ``append``; a cell whose dependency failed gets an error record. Returns the cells run."""
    t0 = time.time()
    built = {k for deps in deps_of.values() for k in (d.key for d in deps)} - {d.key for d in missing}
    dep_errors: dict[str, str] = {}
    tasks = {executor.submit(_build_dependency, d, config, str(dep_path[d.key])): None for d in missing}
    waiting = list(todo)
    bar = tqdm(total=len(missing) + len(todo), desc="sweep", disable=not progress)

    def release():
        nonlocal waiting
        still = []
        for c in waiting:
            keys = [d.key for d in deps_of[c.cell_id]]
            bad = [k for k in keys if k in dep_errors]
            if bad:
                append({"cell_id": c.cell_id, **asdict(c), "status": "error",
                        "error": f"dependency {bad[0]} failed: {dep_errors[bad[0]].splitlines()[0]}"})
                bar.update(1)
            elif all(k in built for k in keys):
                deps = {k: str(dep_path[k]) for k in keys}
                tasks[executor.submit(_execute_cell, c, registry[c.method], config, deps, str(c.workdir(out)))] = c
            else:
                still.append(c)
        waiting = still

    release()
    while tasks:
        handle, result = executor.next_done(tasks)
        cell = tasks.pop(handle)
        if cell is None:  # a dependency
            key, err = result
            if err:
                dep_errors[key] = err
            else:
                built.add(key)
            if log:
                log(f"shared {key}: {'FAILED' if err else 'built'} after {time.time() - t0:.0f} s")
            release()
        else:
            append(result)
            line = pace.add(result, len(waiting) + sum(c is not None for c in tasks.values()))
            if log:
                log(line)
            bar.set_postfix_str(result["cell_id"])
        bar.update(1)
    bar.close()
    return pace.ran


def run_sweep(
    config,
    cells: list[Cell],
    registry: dict[str, MethodSpec],
    out_dir: str | os.PathLike,
    resume: bool = False,
    backend: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> SweepOutcome:
    """Run every cell not yet finished in ``out_dir/results.jsonl``; then summarise and plot.

    A new sweep refuses an ``out_dir`` that already holds results unless ``resume`` is set:
    finished cells are never recomputed, failed ones are tried again. ``log`` gets one line per
    built dependency and per finished cell (its return, time, the cells left and an estimate of
    the time to finish).
    """
    out = Path(out_dir)
    results_path = out / "results.jsonl"
    if results_path.exists() and not resume:
        raise FileExistsError(f"{results_path}: a sweep already wrote results here; pass --resume to continue it")
    config_dict = asdict(config) if hasattr(config, "__dataclass_fields__") else dict(config)
    if resume:
        check_same_protocol(out / "sweep.json", config_dict)
    out.mkdir(parents=True, exist_ok=True)
    # every cell any run of this folder planned: a sweep run one seed at a time is still one sweep
    planned = list(_planned_before(out / "sweep.json") if resume else [])
    seen = set(planned)
    planned += [c.cell_id for c in cells if c.cell_id not in seen]
    atomic_write_json(out / "sweep.json", {"config": config_dict, "version": __version__, "commit": source_commit(), "cells": len(planned), "planned": planned})

    done = set(finished(read_results(results_path)))
    todo = [c for c in cells if c.cell_id not in done]
    skipped = len(cells) - len(todo)

    deps_of: dict[str, list[Dependency]] = {}
    all_deps: dict[str, Dependency] = {}
    for c in todo:
        spec = registry[c.method]
        deps = list(resolve(spec.needs)(c, config)) if spec.needs else []
        deps_of[c.cell_id] = deps
        all_deps.update({d.key: d for d in deps})
    shared = out / "shared"
    dep_path = {k: shared / k for k in all_deps}
    missing = [d for k, d in all_deps.items() if not (dep_path[k] / DONE_MARKER).exists()]

    executor = _Executor(backend, workers, ray_address)
    restore_sigterm = _exit_on_sigterm()
    failed: list[str] = []
    completed = False
    if missing:
        shared.mkdir(parents=True, exist_ok=True)
    try:
        with open(results_path, "a") as f:

            def append(record):
                f.write(json.dumps(record, default=str) + "\n")
                f.flush()
                os.fsync(f.fileno())
                if record["status"] != "ok":
                    failed.append(record["cell_id"])

            ran = _run_graph(executor, todo, deps_of, missing, dep_path, config, registry, out, append,
                             _Pace(skipped, len(cells), max(1, workers)), progress, log)
        completed = True
    finally:
        executor.close(abort=not completed)
        restore_sigterm()

    rows, figure = write_summaries(out)
    return SweepOutcome(out, ran, skipped, failed, rows, figure)


def write_summaries(out_dir: str | os.PathLike) -> tuple[list[dict], Path | None]:
    """Rebuild a sweep folder's tables (``summary.csv``, ``model_quality.csv``, ``comparison.csv``,
    ``moved_goal.csv``) and its figure from its ``results.jsonl``; returns the summary rows and the figure."""
    out = Path(out_dir)
    records = read_results(out / "results.jsonl")
    rows = summarise(records)
    write_summary_csv(rows, out / "summary.csv")
    write_quality_csv(quality_rows(records), out / "model_quality.csv")
    write_comparison_csv(comparison_rows(records), out / "comparison.csv")
    write_moved_goal_csv(moved_goal_rows(records), out / "moved_goal.csv")
    figure = plot_summary(rows, out / "return_regret.png") if rows else None
    return rows, figure
