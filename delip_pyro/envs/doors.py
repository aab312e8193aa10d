"""The robot-doors POMDP of the DELIP paper, batched over many robots at once (numpy).

Every value follows the task's definition in ``docs/task.md``; each is a field of :class:`DoorsConfig`.
The core is stateless: states are arrays of positions ``x`` with shape ``[n]``, so the same
object serves the Gymnasium wrapper, the data collector and the planner's true simulator.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

LEFT, RIGHT, OPEN = 0, 1, 2
ACTION_NAMES = ("left", "right", "open")
SIGNAL_NAMES = ("left", "right", "door")
N_ACTIONS = 3
OBS_DIM = 3


@dataclass(frozen=True)
class DoorsConfig:
    """Parameters of the robot-doors task; the defaults are the spec's values."""

    x_min: float = -15.0
    x_max: float = 15.0
    init_mean: float = 0.0
    init_std: float = 5.0
    doors: tuple[float, ...] = (-12.0, -6.0, 6.0, 12.0)
    goal_door: int = 2  # index into the sorted doors: the second from the right
    door_halfwidth: float = 1.0  # |x - d| < halfwidth is "in front of door d"
    wall_signal_width: float = 1.0  # "left" fires for x <= x_min + width, "right" for x >= x_max - width
    step_size: float = 1.0
    motion_noise: float = 0.1
    obs_noise: float = 0.1
    goal_reward: float = 1.0
    wall_penalty: float = -1.0
    horizon: int = 100
    gamma: float = 1.0

    def __post_init__(self) -> None:
        doors = tuple(sorted(float(d) for d in self.doors))
        object.__setattr__(self, "doors", doors)
        problems = []
        if not self.x_min < self.x_max:
            problems.append(f"x_min ({self.x_min}) must be below x_max ({self.x_max})")
        if len(doors) == 0:
            problems.append("doors must hold at least one door position")
        elif not all(self.x_min <= d <= self.x_max for d in doors):
            problems.append(f"every door must lie in [x_min, x_max], got {doors}")
        if not -len(doors) <= self.goal_door < len(doors) or len(doors) == 0:
            problems.append(f"goal_door index {self.goal_door} is out of range for {len(doors)} doors")
        for name in ("init_std", "motion_noise"):
            if not getattr(self, name) >= 0:
                problems.append(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("obs_noise", "door_halfwidth", "step_size"):
            if not getattr(self, name) > 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.wall_signal_width >= 0:
            problems.append(f"wall_signal_width must be >= 0, got {self.wall_signal_width}")
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            problems.append(f"horizon must be a positive integer, got {self.horizon!r}")
        if not 0 < self.gamma <= 1:
            problems.append(f"gamma must be in (0, 1], got {self.gamma}")
        values = [getattr(self, f) for f in self.__dataclass_fields__ if f != "doors"]
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            problems.append("every numeric parameter must be finite")
        if problems:
            raise ValueError("invalid DoorsConfig: " + "; ".join(problems))

    @property
    def goal_position(self) -> float:
        return self.doors[self.goal_door]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["doors"] = list(self.doors)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DoorsConfig":
        d = dict(d)
        if "doors" in d:
            d["doors"] = tuple(d["doors"])
        return cls(**d)


# Named layouts: the task's own, and a second one the defaults were never tuned on (doors at -9, -2,
# 5 and 10, the goal at 10), which benchmarks and probes check the defaults against
LAYOUTS = {"task": DoorsConfig(), "second": DoorsConfig(doors=(-9.0, -2.0, 5.0, 10.0), goal_door=3)}


def layout(name: str) -> DoorsConfig:
    """The named layout ``name`` (a key of :data:`LAYOUTS`), with one clear error for any other name."""
    if name not in LAYOUTS:
        raise ValueError(f"layout must be one of {sorted(LAYOUTS)}, got {name!r}")
    return LAYOUTS[name]


@dataclass(frozen=True)
class DoorsPOMDP:
    """Vectorised robot-doors dynamics: positions ``x`` are float arrays of shape ``[n]``."""

    config: DoorsConfig = field(default_factory=DoorsConfig)

    n_actions: int = N_ACTIONS
    obs_dim: int = OBS_DIM

    # --- the world -------------------------------------------------------------------------
    def sample_initial(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Start positions ``x0 ~ N(init_mean, init_std)`` clipped to the world, ``[n]``."""
        c = self.config
        x = c.init_mean + c.init_std * rng.standard_normal(n)
        return np.clip(x, c.x_min, c.x_max)

    def signal_means(self, x: np.ndarray) -> np.ndarray:
        """Noise-free (left, right, door) signals at positions ``x [...]`` -> ``[..., 3]``."""
        c = self.config
        x = np.asarray(x, dtype=np.float64)
        left = x <= c.x_min + c.wall_signal_width
        right = x >= c.x_max - c.wall_signal_width
        doors = np.asarray(c.doors)
        door = (np.abs(x[..., None] - doors) < c.door_halfwidth).any(axis=-1)
        return np.stack([left, right, door], axis=-1).astype(np.float64)

    def reward(self, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Reward of action ``a [n]`` taken at position ``x [n]`` (before the move) -> ``[n]``."""
        c = self.config
        x = np.asarray(x, dtype=np.float64)
        a = np.asarray(a)
        at_goal = np.abs(x - c.goal_position) < c.door_halfwidth
        r = np.where((a == OPEN) & at_goal, c.goal_reward, 0.0)
        r = np.where((a == LEFT) & (x - c.step_size < c.x_min), c.wall_penalty, r)
        r = np.where((a == RIGHT) & (x + c.step_size > c.x_max), c.wall_penalty, r)
        return r

    def reward_table(self, x: np.ndarray) -> np.ndarray:
        """The reward of every action at positions ``x [n]`` -> ``[n, 3]`` (left, right, open): with
        :meth:`signal_means`, the task's maps along a grid, which diagnostics and probes compare with."""
        x = np.asarray(x, dtype=np.float64)
        return np.stack([self.reward(x, np.full(x.shape, a)) for a in (LEFT, RIGHT, OPEN)], axis=-1)

    def transition(self, x: np.ndarray, a: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Sample next positions ``x' [n]`` for actions ``a [n]``."""
        c = self.config
        x = np.asarray(x, dtype=np.float64)
        a = np.asarray(a)
        direction = np.where(a == LEFT, -1.0, np.where(a == RIGHT, 1.0, 0.0))
        noise = c.motion_noise * rng.standard_normal(x.shape) * (a != OPEN)
        return np.clip(x + direction * c.step_size + noise, c.x_min, c.x_max)

    def observe(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Sample noisy observations at positions ``x [n]`` -> ``[n, 3]``."""
        mean = self.signal_means(x)
        return mean + self.config.obs_noise * rng.standard_normal(mean.shape)

    def step(self, x: np.ndarray, a: np.ndarray, rng: np.random.Generator):
        """One step for every robot: returns ``(x' [n], o [n, 3], r [n])``."""
        r = self.reward(x, a)
        x_next = self.transition(x, a, rng)
        return x_next, self.observe(x_next, rng), r

    # --- likelihoods -----------------------------------------------------------------------
    def obs_log_likelihood(self, o: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Exact ``log p(o | x)``; ``o [..., 3]`` broadcasts against ``x [...]`` -> ``[...]``."""
        s = self.config.obs_noise
        z = (np.asarray(o, dtype=np.float64) - self.signal_means(x)) / s
        return (-0.5 * z**2 - math.log(s) - 0.5 * math.log(2 * math.pi)).sum(axis=-1)

    def reward_log_likelihood(self, r: np.ndarray, x: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``log p(r | x, a)`` of the deterministic reward: 0 where it matches, -inf elsewhere."""
        match = np.isclose(np.asarray(r, dtype=np.float64), self.reward(x, a), atol=1e-6)
        return np.where(match, 0.0, -np.inf)

    # --- references ------------------------------------------------------------------------
    def full_information_return(self, x0: np.ndarray, horizon: int | None = None) -> np.ndarray:
        """Return of walking straight (noise-free) to the goal window, then opening, ``[n]``.

        Steps needed from distance ``d``: 0 if ``d < halfwidth`` else ``floor((d - hw) / step) + 1``.
        An upper bound on what any policy earns, so regret against it bounds the true regret.
        """
        c = self.config
        T = c.horizon if horizon is None else horizon
        d = np.abs(np.asarray(x0, dtype=np.float64) - c.goal_position)
        k = np.where(d < c.door_halfwidth, 0, np.floor((d - c.door_halfwidth) / c.step_size) + 1)
        opens = np.clip(T - k, 0, None)
        if c.gamma == 1.0:
            return opens * c.goal_reward
        # discounted sum of goal_reward over steps k .. T-1
        return c.goal_reward * c.gamma ** np.minimum(k, T) * (1 - c.gamma**opens) / (1 - c.gamma)
