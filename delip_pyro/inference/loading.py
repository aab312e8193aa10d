"""The DELIP model and guide, fresh (:func:`build`) or from a ``delip train`` checkpoint: the one loader.

:func:`load_model` reads the generative model alone and never imports Pyro, so a planner can use a
fitted model without it; :func:`load_model_and_guide` also builds the guide (which needs Pyro).
"""

from __future__ import annotations

import os

from ..checkpoint import CheckpointError, load_checkpoint
from .model import DelipModel, ModelConfig

CHECKPOINT_KIND = "delip-model"


def build(model_config: ModelConfig, guide_config):
    """A fresh model and its guide ``(DelipModel, DelipGuide)``; the guide shares the model's clamp rule."""
    from .guide import DelipGuide

    model = DelipModel(model_config)
    guide = DelipGuide(model_config.latent_dim, guide_config, model_config)
    guide.bind_model(model)  # used only by a guide whose move is the model's
    return model, guide


def load_model(path: str | os.PathLike, device="cpu") -> DelipModel:
    """The generative model of a training checkpoint, in eval mode, without importing Pyro."""
    ck = load_checkpoint(path, CHECKPOINT_KIND)
    try:
        model = DelipModel(ModelConfig.from_saved(ck["model_config"]))
        model.load_state_dict(ck["model_state"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise _unusable(path, e) from None
    return model.to(device).eval()


def load_model_and_guide(path: str | os.PathLike, device="cpu") -> tuple:
    """``(model, guide, checkpoint dict)`` from a training checkpoint, both in eval mode."""
    from .guide import GuideConfig

    ck = load_checkpoint(path, CHECKPOINT_KIND)
    try:
        model, guide = build(ModelConfig.from_saved(ck["model_config"]), GuideConfig.from_saved(ck["guide_config"]))
        model.load_state_dict(ck["model_state"])
        guide.load_state_dict(ck["guide_state"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise _unusable(path, e) from None
    model.to(device).eval()
    guide.to(device).eval()
    return model, guide, ck


def _unusable(path, error: Exception) -> CheckpointError:
    """The error for a checkpoint whose networks do not load."""
    return CheckpointError(f"{path}: not a usable DELIP model checkpoint: {error}")
