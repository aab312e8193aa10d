"""A Gymnasium environment for one robot, on top of the batched :class:`DoorsPOMDP` core."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .doors import ACTION_NAMES, OBS_DIM, DoorsConfig, DoorsPOMDP


class RobotDoorsEnv(gym.Env):
    """Robot-doors POMDP with the Gymnasium API.

    Observations are the noisy ``(left, right, door)`` signals, ``float32 [3]``. Episodes never
    terminate; they are truncated after ``config.horizon`` steps. ``info["position"]`` holds the
    true position, for diagnostics only (an agent must not use it).
    """

    metadata = {"render_modes": ["ansi"]}

    def __init__(self, config: DoorsConfig | None = None, render_mode: str | None = None, **params):
        if config is not None and params:
            raise ValueError("give either a DoorsConfig or keyword parameters, not both")
        self.config = config if config is not None else DoorsConfig(**params)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.pomdp = DoorsPOMDP(self.config)
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self._x = np.zeros(1)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._x = self.pomdp.sample_initial(1, self.np_random)
        if options and "position" in options:
            c = self.config
            self._x = np.clip(np.array([float(options["position"])]), c.x_min, c.x_max)
        self._t = 0
        obs = self.pomdp.observe(self._x, self.np_random)[0].astype(np.float32)
        return obs, {"position": float(self._x[0]), "t": 0}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be one of 0..{self.action_space.n - 1}, got {action!r}")
        x_next, obs, r = self.pomdp.step(self._x, np.array([int(action)]), self.np_random)
        self._x = x_next
        self._t += 1
        truncated = self._t >= self.config.horizon
        info = {"position": float(self._x[0]), "t": self._t}
        return obs[0].astype(np.float32), float(r[0]), False, truncated, info

    def render(self):
        if self.render_mode != "ansi":
            return None
        c = self.config
        cells = np.arange(int(c.x_min), int(c.x_max) + 1)
        line = "".join(
            "R" if round(self._x[0]) == i else ("D" if any(abs(i - d) < 0.5 for d in c.doors) else ".")
            for i in cells
        )
        return f"t={self._t:3d} |{line}| x={self._x[0]:+.2f}"
