"""Model-free baselines for the DELIP comparison: the DRQN (Hausknecht & Stone, 2015)."""

from .drqn import AUX_HEADS, CHECKPOINT_KIND, DRQNConfig, DRQNNetwork, build_inputs, td_loss
from .drqn_agent import DRQNAgent, evaluate_batched

__all__ = ["AUX_HEADS", "CHECKPOINT_KIND", "DRQNAgent", "DRQNConfig", "DRQNNetwork", "build_inputs",
           "evaluate_batched", "td_loss"]
