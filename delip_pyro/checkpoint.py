"""Checkpoint files: one atomic ``torch.save`` of a dict, with a kind tag, and RNG state capture.

A checkpoint is a dict with at least ``kind`` (e.g. ``"delip-model"``, ``"drqn"``),
``format_version``, ``package_version`` and whatever its writer adds (state dicts, optimizer
state, config, epoch, ``rng`` from :func:`capture_rng_state`).
"""

from __future__ import annotations

import io
import os
import random
from pathlib import Path

import numpy as np
import torch

from . import __version__
from .io import atomic_path

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the problem."""


def save_checkpoint(path: str | os.PathLike, kind: str, state: dict) -> Path:
    """Write ``state`` (tagged with ``kind``) atomically: an interrupted save keeps the old file."""
    payload = dict(state, kind=kind, format_version=FORMAT_VERSION, package_version=__version__)
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return path


def load_checkpoint(path: str | os.PathLike, kind: str | None = None, map_location="cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`; raise :class:`CheckpointError` if unusable."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        # weights_only=False: checkpoints hold configs and RNG states, and are the user's own files.
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # torch.load raises many types on foreign or truncated files
        raise CheckpointError(f"{path}: not a readable delip checkpoint: {e}") from None
    if not isinstance(state, dict) or "kind" not in state:
        raise CheckpointError(f"{path}: not a delip checkpoint (no 'kind' entry)")
    if kind is not None and state["kind"] != kind:
        raise CheckpointError(f"{path}: is a {state['kind']!r} checkpoint, expected {kind!r}")
    if state.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format version {state['format_version']} is newer than this delip-pyro "
            f"({__version__}) reads (up to {FORMAT_VERSION}); upgrade the package"
        )
    return state


def capture_rng_state() -> dict:
    """The state of every random number generator a run touches (python, numpy, torch)."""
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "torch_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def restore_rng_state(state: dict) -> None:
    """Undo :func:`capture_rng_state` (pyro's global RNG is torch's, python's and numpy's)."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if state.get("torch_cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["torch_cuda"])
