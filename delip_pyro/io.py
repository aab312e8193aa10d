"""Atomic file writing and run metadata, shared by datasets, checkpoints and result files."""

from __future__ import annotations

import contextlib
import json
import functools
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Callable, Iterator

from . import __version__


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` only if the block succeeds.

    An exception (or an interrupt) inside the block leaves any existing ``path`` untouched.
    ``suffix`` keeps writers that insist on an extension (``np.savez`` adds ``.npz``) happy.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_bytes(path: str | os.PathLike, write: Callable[[Path], None], suffix: str = "") -> None:
    """Call ``write(tmp_path)`` and atomically move the result to ``path``."""
    with atomic_path(path, suffix=suffix) as tmp:
        write(tmp)


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def git_commit(directory: str | os.PathLike) -> str | None:
    """The commit checked out at ``directory`` ("<sha>-dirty" when tracked files under it changed),
    or None outside a git checkout or without git."""
    def git(*args):
        return subprocess.run(["git", *args], cwd=directory, capture_output=True, text=True, timeout=10)

    try:
        sha = git("rev-parse", "HEAD")
        if sha.returncode != 0:
            return None
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".").stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return sha.stdout.strip() + ("-dirty" if dirty else "")


@functools.lru_cache(maxsize=1)
def source_commit() -> str | None:
    """The package source's commit: the version alone cannot tell two builds of it apart."""
    return git_commit(Path(__file__).resolve().parent)


def run_metadata(seed: int | None, config: dict | None = None, **extra) -> dict:
    """What every result file records: the seed, the configuration, the package version and its commit."""
    meta = {"seed": seed, "config": config or {}, "version": __version__, "commit": source_commit()}
    meta.update(extra)
    return meta
