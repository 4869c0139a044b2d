"""
MetaDQN's helpers: the state of a lane during a meta-epoch, the phase statistics it logs, the
checks of its arguments and tasks, the relay of lane episodes to the user's ``Monitor``, and the
reading of a zip's saved keys. ``metadqn.py`` keeps the algorithm.
"""

from __future__ import annotations

import io
import json
import math
import pathlib
import pickle
import zipfile
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.save_util import open_path

from sb3_maml.common.adaptation import ADAPT_LAYERS

if TYPE_CHECKING:
    from gymnasium import spaces
    from stable_baselines3 import DQN
    from stable_baselines3.common.type_aliases import TrainFreq
    from stable_baselines3.common.vec_env import VecEnv
    from stable_baselines3.dqn.policies import QNetwork

    from sb3_maml.common.batched_dqn import BatchedDQN
    from sb3_maml.common.lanes import StackedInnerOptimizer, StackedQNetworks

META_ALGORITHMS = ("fomaml", "reptile")
INNER_OPTIMIZERS = ("sgd", "adam")
INNER_LOOPS = ("adaptation", "paper")


def _task_key(task: Any) -> Hashable:
    try:
        hash(task)
    except TypeError:
        # Unhashable tasks (learn2learn uses dicts) are keyed by their pickled bytes.
        return pickle.dumps(task)
    return task


def _saved_data_keys(path: str | pathlib.Path | io.BufferedIOBase) -> set[str] | None:
    """The keys of the ``data`` entry of an SB3 zip file, or None where the file cannot be read that way."""
    try:
        if isinstance(path, io.BufferedIOBase):
            start = path.tell()
            try:
                with zipfile.ZipFile(path) as archive:
                    data = json.loads(archive.read("data"))
            finally:
                path.seek(start)
        else:
            with open_path(path, "r", verbose=0, suffix="zip") as file, zipfile.ZipFile(file) as archive:
                data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None  # SB3's own load reports what is wrong with the file
    return set(data) if isinstance(data, dict) else None


def _check_tasks_kept(current: Sequence[Any], task: Any) -> None:
    """
    The envs must keep the task that ``set_task`` chose across resets (``current``: each env's ``get_task()``
    after a reset), or the task's data would be another's.
    """
    for index, got in enumerate(current):
        if _task_key(got) != _task_key(task):
            raise ValueError(
                f"env must keep the task set with set_task across resets, but after a reset env {index}'s get_task() "
                f"returned {got!r} instead of {task!r}: an env that draws a new task at every reset (such as one "
                f"built with resample_tasks=True) cannot be meta-trained; build it without resampling"
            )


def _check_lane_task(lane: _Lane) -> None:
    """``_check_tasks_kept`` for a lane's env."""
    _check_tasks_kept([lane.env.get_wrapper_attr("get_task")()], lane.task)


def _monitors_of(env: gym.Env) -> list[Monitor]:
    """The ``Monitor`` wrappers of a wrapper chain, outermost first."""
    monitors = []
    while isinstance(env, gym.Wrapper):
        if isinstance(env, Monitor):
            monitors.append(env)
        env = env.env
    return monitors


class _MonitorRelay:
    """
    Stands in for the results writer of a lane's copy of a ``Monitor``: each episode the lane finishes
    is added to the user's ``Monitor`` (episode returns, lengths, times, step count) and written to its
    results file, if it has one, with the ``info_keywords`` columns the user asked for.
    """

    def __init__(self, monitor: Monitor) -> None:
        self.monitor = monitor

    def write_row(self, epinfo: dict[str, float]) -> None:
        monitor = self.monitor
        monitor.episode_returns.append(float(epinfo["r"]))
        monitor.episode_lengths.append(int(epinfo["l"]))
        monitor.episode_times.append(float(epinfo["t"]))
        monitor.total_steps += int(epinfo["l"])
        if monitor.results_writer is not None:
            monitor.results_writer.write_row(epinfo)

    def close(self) -> None:
        """The user's ``Monitor`` closes its own file."""


def _check_meta_arguments(
    *,
    meta_batch_size: Any,
    support_episodes: Any,
    query_episodes: Any,
    inner_learning_rate: Any,
    inner_optimizer: Any,
    meta_algorithm: Any,
    query_batch_size: Any,
    learning_rate: Any,
    buffer_size: Any = 1_000_000,
    inner_loop: Any = "adaptation",
    meta_gradient_steps: Any = 1,
    warm_start_timesteps: Any = 0,
    adapt_layers: Any = "all",
) -> None:
    def integer(name: str, value: Any, minimum: int) -> None:
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
            raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")

    def rate(name: str, value: Any) -> None:
        """A learning rate: a finite number >= 0 (SB3 takes 0), or a schedule of the progress remaining."""
        if callable(value):
            return
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float | np.floating)
            or not math.isfinite(value)
            or value < 0
        ):
            raise ValueError(
                f"{name} must be a finite number >= 0 or a schedule (a function of the progress remaining), got {value!r}"
            )

    if meta_algorithm not in META_ALGORITHMS:
        raise ValueError(f"meta_algorithm must be one of {META_ALGORITHMS}, got {meta_algorithm!r}")
    if inner_optimizer not in INNER_OPTIMIZERS:
        raise ValueError(f"inner_optimizer must be one of {INNER_OPTIMIZERS}, got {inner_optimizer!r}")
    if inner_loop not in INNER_LOOPS:
        raise ValueError(f"inner_loop must be one of {INNER_LOOPS}, got {inner_loop!r}")
    integer("meta_gradient_steps", meta_gradient_steps, 1)
    integer("warm_start_timesteps", warm_start_timesteps, 0)
    if adapt_layers not in ADAPT_LAYERS:
        raise ValueError(f"adapt_layers must be one of {ADAPT_LAYERS}, got {adapt_layers!r}")
    integer("meta_batch_size", meta_batch_size, 1)
    integer("support_episodes", support_episodes, 1)
    integer("query_episodes", query_episodes, 1 if meta_algorithm == "fomaml" else 0)
    if query_batch_size is not None:
        integer("query_batch_size", query_batch_size, 1)
    integer("buffer_size", buffer_size, 1)
    rate("inner_learning_rate", inner_learning_rate)
    rate("learning_rate", learning_rate)
    if inner_loop == "paper" and callable(inner_learning_rate):
        raise ValueError(
            f"inner_loop='paper' takes a constant inner_learning_rate (its inner steps follow no learner's progress), "
            f"got the schedule {inner_learning_rate!r}; inner_loop='adaptation' passes a schedule to each adaptation learner"
        )


@dataclass
class _Lane:
    """One task of a meta-epoch while it runs: its env copy, buffer, random stream and episode state."""

    env: gym.Env
    buffer: ReplayBuffer
    rng: np.random.Generator
    obs: np.ndarray
    task: Any = None
    task_key: Hashable = None
    positions: list[int] = field(default_factory=list)  # buffer positions written in the current phase
    steps: int = 0
    steps_since_train: int = 0
    episodes: int = 0
    episode_return: float = 0.0
    task_index: int | None = None  # the task's index in the meta-batch

    def start_phase(self) -> None:
        self.positions = []
        self.steps = 0
        self.steps_since_train = 0
        self.episodes = 0
        self.episode_return = 0.0


class MetaLearner(Protocol):
    """
    What the inner loops (``task_run``, ``general_loop``, ``adaptation_loop``, ``paper_loop``) use of
    ``MetaDQN``, typed by its shape so that they need not import the class that imports them.
    """

    task_q_nets: StackedQNetworks
    task_q_nets_target: StackedQNetworks
    lane_optimizer: StackedInnerOptimizer
    task_buffers: dict[Hashable, ReplayBuffer]
    _lane_envs: list[gym.Env]
    _n_updates: int
    _episode_num: int
    num_timesteps: int
    _warm_start_learner: BatchedDQN | DQN | None

    env: VecEnv | None

    @property
    def q_net(self) -> QNetwork: ...
    @property
    def query_episodes(self) -> int: ...
    @property
    def query_batch_size(self) -> int | None: ...
    @property
    def q_net_target(self) -> QNetwork: ...
    @property
    def support_episodes(self) -> int: ...
    @property
    def exploration_rate(self) -> float: ...
    @property
    def learning_starts(self) -> int: ...
    @property
    def batch_size(self) -> int: ...
    @property
    def buffer_size(self) -> int: ...
    @property
    def gamma(self) -> float: ...
    @property
    def tau(self) -> float: ...
    @property
    def gradient_steps(self) -> int: ...
    @property
    def target_update_interval(self) -> int: ...
    @property
    def train_freq(self) -> TrainFreq | int | tuple[int, str]: ...  # SB3 converts it to a TrainFreq at set-up
    @property
    def adapt_layers(self) -> str: ...
    @property
    def device(self) -> th.device: ...
    @property
    def observation_space(self) -> spaces.Space: ...
    @property
    def action_space(self) -> spaces.Space: ...
    @property
    def replay_buffer_kwargs(self) -> dict[str, Any]: ...
    @property
    def optimize_memory_usage(self) -> bool: ...
    @property
    def batch_tasks(self) -> bool: ...

    def make_adaptation_model(self, env: Any, initialization: str = "meta", **dqn_overrides: Any) -> DQN: ...
    def _update_info_buffer(self, infos: list[dict[str, Any]], dones: np.ndarray | None = None) -> None: ...


class _PhaseStats:
    """What one phase (support or query) of a meta-epoch did, for the logger."""

    def __init__(self, info_keywords: tuple[str, ...]) -> None:
        self.returns: list[float] = []
        self.losses: list[float] = []
        self.info_sums = dict.fromkeys(info_keywords, 0.0)
        self.info_counts = dict.fromkeys(info_keywords, 0)

    def add_step(self, info: dict[str, Any]) -> None:
        for key in self.info_sums:
            value = info.get(key)
            if value is not None:
                self.info_sums[key] += float(value)
                self.info_counts[key] += 1

    def add_episode(self, episode_return: float) -> None:
        self.returns.append(episode_return)

    def record(self, logger: Any, prefix: str) -> None:
        if self.returns:
            logger.record(f"rollout/{prefix}_ep_rew_mean", float(np.mean(self.returns)))
        for key, count in self.info_counts.items():
            if count:
                logger.record(f"rollout/{prefix}_{key}", self.info_sums[key] / count)


class _EpochStats:
    def __init__(self, info_keywords: tuple[str, ...]) -> None:
        self.support = _PhaseStats(info_keywords)
        self.query = _PhaseStats(info_keywords)
        self.meta_losses: list[float] = []

    def record(self, logger: Any) -> None:
        self.support.record(logger, "support")
        self.query.record(logger, "query")
        if self.support.losses:
            logger.record("train/support_loss", float(np.mean(self.support.losses)))
        if self.meta_losses:
            logger.record("train/meta_loss", float(np.mean(self.meta_losses)))
