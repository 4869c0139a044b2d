"""A second, tiny task family besides the UAV env: a chain whose goal cell is the task."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class ChainGoalEnv(gym.Env[np.ndarray, np.int64]):
    """
    A chain of ``n_cells`` cells; the agent moves left, right or stays and gets 1 when it stands on the
    task's goal cell. Observation: the one-hot cell. Truncation after ``horizon`` steps.

    Tasks are goal indices (ints); with ``dict_tasks=True`` they are unhashable dicts ``{"goal": g}``,
    the learn2learn convention, to exercise MetaDQN's handling of unhashable tasks. With
    ``terminate_at_goal=True`` an episode terminates (``terminated=True``) on reaching the goal, so that
    episodes differ in length and TD targets must be masked at terminations. With
    ``declare_length=False`` the env truncates its episodes itself but declares no length (no
    ``max_episode_steps`` attribute; built directly it has no spec either), as many users' envs do.
    Every task the env's ``sample_tasks`` returns is also appended to ``sampled``.
    """

    def __init__(
        self,
        n_cells: int = 4,
        horizon: int = 5,
        dict_tasks: bool = False,
        terminate_at_goal: bool = False,
        declare_length: bool = True,
    ) -> None:
        super().__init__()
        self.n_cells = n_cells
        self.horizon = horizon
        if declare_length:
            self.max_episode_steps = horizon
        self.dict_tasks = dict_tasks
        self.terminate_at_goal = terminate_at_goal
        self.sampled: list[Any] = []
        self.observation_space = spaces.Box(0.0, 1.0, shape=(n_cells,), dtype=np.float32)
        self.action_space = spaces.Discrete(3)
        self._task_rng = np.random.default_rng(0)
        self._task: Any = self._make_task(n_cells - 1)
        self._goal = n_cells - 1
        self._cell = 0
        self._t = 0

    def _make_task(self, goal: int) -> Any:
        return {"goal": goal} if self.dict_tasks else goal

    def sample_tasks(self, n: int) -> list[Any]:
        if n > self.n_cells:
            raise ValueError(f"n must be at most the pool size {self.n_cells}, got {n}")
        tasks = [self._make_task(int(g)) for g in self._task_rng.choice(self.n_cells, size=n, replace=False)]
        self.sampled.extend(tasks)
        return tasks

    def set_task(self, task: Any) -> None:
        self._task = task

    def get_task(self) -> Any:
        return self._task

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.n_cells, dtype=np.float32)
        obs[self._cell] = 1.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self._task_rng = np.random.default_rng([seed, 1])
        self._goal = self._task["goal"] if self.dict_tasks else int(self._task)
        self._cell = int(self.np_random.integers(self.n_cells))
        self._t = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._cell = int(np.clip(self._cell + (int(action) - 1), 0, self.n_cells - 1))
        self._t += 1
        reward = float(self._cell == self._goal)
        terminated = self.terminate_at_goal and bool(reward)
        return self._obs(), reward, terminated, self._t >= self.horizon, {"at_goal": reward, "goal": self._goal}


class ImageChainEnv(ChainGoalEnv):
    """``ChainGoalEnv`` seen as a uint8 image ``(1, 2, n_cells)`` in [0, 255], which SB3 divides by 255 before the network."""

    def __init__(self, n_cells: int = 4, horizon: int = 5) -> None:
        super().__init__(n_cells=n_cells, horizon=horizon)
        self.observation_space = spaces.Box(0, 255, shape=(1, 2, n_cells), dtype=np.uint8)

    def _obs(self) -> np.ndarray:
        obs = np.zeros((1, 2, self.n_cells), dtype=np.uint8)
        obs[0, 0, self._cell] = 255
        obs[0, 1, : self._t % (self.n_cells + 1)] = 100
        return obs
