"""The robot-doors POMDP: a batched numpy core and a Gymnasium wrapper (``delip_pyro/RobotDoors-v0``)."""

import gymnasium as gym

from .doors import (
    ACTION_NAMES,
    LAYOUTS,
    LEFT,
    N_ACTIONS,
    OBS_DIM,
    OPEN,
    RIGHT,
    SIGNAL_NAMES,
    DoorsConfig,
    DoorsPOMDP,
    layout,
)
from .gym_env import RobotDoorsEnv

ENV_ID = "delip_pyro/RobotDoors-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="delip_pyro.envs.gym_env:RobotDoorsEnv")

__all__ = [
    "ACTION_NAMES",
    "ENV_ID",
    "LAYOUTS",
    "LEFT",
    "N_ACTIONS",
    "OBS_DIM",
    "OPEN",
    "RIGHT",
    "SIGNAL_NAMES",
    "DoorsConfig",
    "DoorsPOMDP",
    "RobotDoorsEnv",
    "layout",
]
