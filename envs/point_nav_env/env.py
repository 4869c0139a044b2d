"""
Point-robot navigation in the plane: the 2D navigation family of Finn et al. (2017), section 5.3.

A point starts at the origin and must reach a goal it cannot see; each task is one goal. The
continuous velocity of the original is replaced by 5 discrete moves (stay, +x, -x, +y, -y) of
``step_size``, so that a DQN can act. The reward is the negative Euclidean distance to the goal
after the move, as in the reference implementation (rllab's ``PointEnvRandGoal``), every step of an
episode of fixed length ``max_episode_steps`` (no early termination).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

MOVE_NAMES = ("stay", "+x", "-x", "+y", "-y")
MOVES = np.array([(0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)])

SPLITS = ("train", "test")
# Fixed seeds of the standard goal sets, one stream per split, so that the two splits never share a goal.
_SPLIT_SEEDS = {"train": 20_170_300, "test": 20_170_301}
_SPLIT_SIZES = {"train": 40, "test": 10}


@dataclass(frozen=True)
class NavTask:
    """
    One navigation task: reach ``goal``.

    :param goal: the goal's (x, y), finite
    """

    goal: tuple[float, float]

    def __post_init__(self) -> None:
        try:
            goal = tuple(float(value) for value in self.goal)
        except (TypeError, ValueError):
            raise ValueError(f"goal must be a pair of finite numbers (x, y), got {self.goal!r}") from None
        if len(goal) != 2 or not all(math.isfinite(value) for value in goal):
            raise ValueError(f"goal must be a pair of finite numbers (x, y), got {self.goal!r}")
        object.__setattr__(self, "goal", goal)


def goal_tasks(split: str = "train", n: int | None = None, goal_range: float = 0.5) -> list[NavTask]:
    """
    The standard goal sets: goals uniform in the square ``[-goal_range, goal_range]²`` (Finn et al.
    draw them from the unit square around the start), drawn from a fixed stream per split, so that
    ``"train"`` (40 goals) and ``"test"`` (10 goals) are disjoint and the same on every machine.

    :param split: ``"train"`` or ``"test"``
    :param n: the first ``n`` goals of the split (default: all of them)
    :param goal_range: half the side of the goal square
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}")
    size = _SPLIT_SIZES[split]
    if n is None:
        n = size
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= size:
        raise ValueError(f"n must be an integer in [1, {size}] for split {split!r}, got {n!r}")
    if not (isinstance(goal_range, (int, float)) and math.isfinite(goal_range) and goal_range > 0):
        raise ValueError(f"goal_range must be a finite number > 0, got {goal_range!r}")
    goals = np.random.default_rng(_SPLIT_SEEDS[split]).uniform(-goal_range, goal_range, size=(size, 2))
    return [NavTask((float(x), float(y))) for x, y in goals[:n]]


class PointNavEnv(gym.Env):
    """
    ## Description

    A point in the square ``[-arena, arena]²`` starts at the origin; each step it moves by
    ``step_size`` in one of 4 directions or stays (a move that would leave the arena is clipped to
    its edge), and is rewarded with minus its distance to the task's goal. The goal is not
    observed: the agent must find it from the rewards, which is what adaptation is for.

    ## Action space

    ``Discrete(5)``: ``MOVE_NAMES = ("stay", "+x", "-x", "+y", "-y")``.

    ## Observation space

    ``Box(-arena, arena, (2,), float32)``: the position. With ``observe_goal=True`` the goal is
    appended, ``(4,)``: the task-aware variant, an upper reference for adaptation methods.

    ## Rewards

    ``-||position - goal||`` after the move.

    ## Episode end

    Truncated after ``max_episode_steps`` steps; never terminated. ``info`` holds ``distance`` (after
    the move) and ``goal``; at the last step also ``final_distance``.

    ## Tasks

    ``sample_tasks(n)`` draws ``n`` distinct tasks from the pool with the env's own task generator
    (reseeded by ``reset(seed=...)``), ``set_task(task)`` selects a task for the next reset and
    ``get_task()`` returns it. With ``resample_tasks=True`` every reset draws a new task from the pool.

    ## Arguments

    :param tasks: the task pool: a list of ``NavTask`` or ``"train"`` / ``"test"`` (``goal_tasks``);
        the env starts on the first task of the pool
    :param step_size: the length of a move
    :param arena: half the side of the square the point stays in
    :param max_episode_steps: episode length
    :param resample_tasks: draw a new task from the pool at every reset
    :param observe_goal: append the goal to the observation (the task-aware variant)
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        tasks: str | Sequence[NavTask] = "train",
        step_size: float = 0.1,
        arena: float = 1.0,
        max_episode_steps: int = 100,
        resample_tasks: bool = False,
        observe_goal: bool = False,
    ) -> None:
        super().__init__()
        for name, value in (("step_size", step_size), ("arena", arena)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, int) or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be an integer >= 1, got {max_episode_steps!r}")
        self.step_size = float(step_size)
        self.arena = float(arena)
        self.max_episode_steps = int(max_episode_steps)
        self.resample_tasks = bool(resample_tasks)
        self.observe_goal = bool(observe_goal)
        pool = goal_tasks(tasks) if isinstance(tasks, str) else list(tasks)
        if not pool:
            raise ValueError("tasks must hold at least one NavTask, got none")
        for task in pool:
            self._check_task(task)
        self.tasks: list[NavTask] = pool
        self.action_space = spaces.Discrete(len(MOVES))
        size = 4 if self.observe_goal else 2
        self.observation_space = spaces.Box(-self.arena, self.arena, shape=(size,), dtype=np.float32)
        self._task_rng = np.random.default_rng()
        self._task = self.tasks[0]
        self._active_task = self._task
        self._position = np.zeros(2)
        self._elapsed = 0

    def _check_task(self, task: Any) -> None:
        if not isinstance(task, NavTask):
            raise ValueError(f"a task must be a NavTask, got {type(task).__name__}: {task!r}")
        if max(abs(task.goal[0]), abs(task.goal[1])) > self.arena:
            raise ValueError(f"a task's goal must lie in the arena [-{self.arena}, {self.arena}]², got {task.goal}")

    # ------------------------------------------------------------------ task protocol
    def sample_tasks(self, n: int) -> list[NavTask]:
        """Draw ``n`` distinct tasks from the pool with the env's task generator."""
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= len(self.tasks):
            raise ValueError(f"n must be an integer in [1, {len(self.tasks)}] (the pool size), got {n!r}")
        return [self.tasks[i] for i in self._task_rng.choice(len(self.tasks), size=n, replace=False)]

    def set_task(self, task: NavTask) -> None:
        """Select ``task``; it takes effect at the next reset."""
        self._check_task(task)
        self._task = task

    def get_task(self) -> NavTask:
        """The task selected last."""
        return self._task

    def task_features(self, task: NavTask) -> np.ndarray:
        """The task as numbers: its goal ``(x, y)`` (what ``observe_goal=True`` appends)."""
        self._check_task(task)
        return np.asarray(task.goal, dtype=np.float32)

    @property
    def active_task(self) -> NavTask:
        """The task the current episode runs on."""
        return self._active_task

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._task_rng = np.random.default_rng([int(seed), 1])
        if self.resample_tasks:
            self._task = self.tasks[int(self._task_rng.integers(len(self.tasks)))]
        self._active_task = self._task
        self._position = np.zeros(2)
        self._elapsed = 0
        return self._observation(), {"distance": self._distance(), "goal": self._active_task.goal}

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            try:
                action = int(action)
            except (TypeError, ValueError):
                action = None
            if action is None or not self.action_space.contains(action):
                raise ValueError(f"action must be an integer in [0, {len(MOVES) - 1}], got {action!r}")
        self._position = np.clip(self._position + self.step_size * MOVES[int(action)], -self.arena, self.arena)
        self._elapsed += 1
        distance = self._distance()
        truncated = self._elapsed >= self.max_episode_steps
        info: dict[str, Any] = {"distance": distance, "goal": self._active_task.goal}
        if truncated:
            info["final_distance"] = distance
        return self._observation(), -distance, False, truncated, info

    def _distance(self) -> float:
        return float(np.hypot(*(self._position - np.asarray(self._active_task.goal))))

    def _observation(self) -> np.ndarray:
        if self.observe_goal:
            return np.array([*self._position, *self._active_task.goal], dtype=np.float32)
        return self._position.astype(np.float32)
