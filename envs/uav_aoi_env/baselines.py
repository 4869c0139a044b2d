"""Non-learning reference policies with Stable-Baselines3's ``predict`` interface.

Each policy is built from the env it acts in (a ``UavAoIEnv``, a wrapped one, or a vectorised env
of them: anything whose ``active_task`` can be read with ``get_attr`` or ``unwrapped``) so that it
knows the device layout, which is not part of the observation. SB3's ``evaluate_policy`` accepts
them like a model.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from uav_aoi_env.env import NUM_MOVES, UavAoIEnv
from uav_aoi_env.tasks import UavTask

# Move indices of ``UavAoIEnv`` (see its action table).
_NORTH, _EAST, _SOUTH, _WEST, _HOVER = range(NUM_MOVES)
_MOVE_MODES = ("toward", "hover")


class _ReferencePolicy:
    """Shared plumbing: reading the env's layout and SB3's ``predict`` signature."""

    def __init__(self, env: Any, seed: int | None = None) -> None:
        self.env = env
        base = _first_base_env(env)
        self.num_devices = base.num_devices
        self.n_cells = base.n_cells
        self.cell_size = base.cell_size
        self.observation_space = base.observation_space
        self.action_space = base.action_space
        self.rng = np.random.default_rng(seed)

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Actions for a single observation or a batch of them, like ``BaseAlgorithm.predict``.

        :param observation: one observation of shape ``(2 + D,)`` or a batch ``(n_envs, 2 + D)``
        :param state: unused (kept for SB3 compatibility)
        :param episode_start: which envs start a new episode (resets per-env counters)
        :param deterministic: unused; the policies are what they are
        :return: the actions and ``state``
        """
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        batch = obs.reshape(1, -1) if single else obs
        if batch.shape[1] != 2 + self.num_devices:
            raise ValueError(f"observation must have {2 + self.num_devices} entries per env, got shape {obs.shape}")
        starts = np.zeros(len(batch), dtype=bool) if episode_start is None else np.asarray(episode_start, dtype=bool)
        actions = self._actions(batch, starts.reshape(-1))
        return (actions[0] if single else actions), state

    def _actions(self, obs: np.ndarray, episode_start: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    # ------------------------------------------------------------------ helpers for subclasses
    def _device_cells(self, n_envs: int) -> np.ndarray:
        """Cells (i, j) of every device of every env, shape ``(n_envs, D, 2)``."""
        tasks = _active_tasks(self.env, n_envs)
        positions = np.stack([task.device_positions for task in tasks])
        return np.clip(np.floor(positions / self.cell_size), 0, self.n_cells - 1).astype(np.int64)

    def _uav_cells(self, obs: np.ndarray) -> np.ndarray:
        return np.rint(obs[:, :2] * self.n_cells - 0.5).astype(np.int64)

    def _moves_toward(self, obs: np.ndarray, devices: np.ndarray) -> np.ndarray:
        """One cell toward each scheduled device, along the axis with the larger gap (x on ties)."""
        target = self._device_cells(len(obs))[np.arange(len(obs)), devices]
        delta = target - self._uav_cells(obs)
        dx, dy = delta[:, 0], delta[:, 1]
        along_x = (np.abs(dx) >= np.abs(dy)) & (dx != 0)
        moves = np.full(len(obs), _HOVER, dtype=np.int64)
        moves[along_x & (dx > 0)] = _EAST
        moves[along_x & (dx < 0)] = _WEST
        along_y = ~along_x & (dy != 0)
        moves[along_y & (dy > 0)] = _NORTH
        moves[along_y & (dy < 0)] = _SOUTH
        return moves

    def _schedule(self, obs: np.ndarray, devices: np.ndarray, move: str) -> np.ndarray:
        moves = self._moves_toward(obs, devices) if move == "toward" else np.full(len(obs), _HOVER, dtype=np.int64)
        return NUM_MOVES * devices + moves


class MaxAgeFirstPolicy(_ReferencePolicy):
    """
    Schedule the device with the largest age (ties broken at random) and fly one cell toward it.

    Serving the oldest device every slot is AoI-optimal here: its steady-state mean age is
    ``(D + 1) / 2``. It ignores power, so it is the floor a learned policy must beat once λ > 0.

    :param env: the env the policy acts in (single, wrapped or vectorised)
    :param move: ``"toward"`` (fly one cell toward the scheduled device) or ``"hover"``
    :param seed: seed of the tie-breaking generator
    """

    def __init__(self, env: Any, move: str = "toward", seed: int | None = None) -> None:
        super().__init__(env, seed)
        if move not in _MOVE_MODES:
            raise ValueError(f"move must be one of {_MOVE_MODES}, got {move!r}")
        self.move = move

    def _actions(self, obs: np.ndarray, episode_start: np.ndarray) -> np.ndarray:
        ages = obs[:, 2:]
        # Ages in the observation differ by at least 1 / A_max, so the jitter only breaks exact ties.
        jitter = self.rng.uniform(0.0, 1e-6, size=ages.shape)
        devices = np.argmax(ages + jitter, axis=1)
        return self._schedule(obs, devices, self.move)


class RoundRobinPolicy(_ReferencePolicy):
    """
    Schedule devices 0, 1, ..., D - 1 in turn, starting over at every episode.

    :param env: the env the policy acts in (single, wrapped or vectorised)
    :param move: ``"hover"`` (a static UAV, the default) or ``"toward"`` the scheduled device
    :param seed: unused, kept for a uniform constructor
    """

    def __init__(self, env: Any, move: str = "hover", seed: int | None = None) -> None:
        super().__init__(env, seed)
        if move not in _MOVE_MODES:
            raise ValueError(f"move must be one of {_MOVE_MODES}, got {move!r}")
        self.move = move
        self._next = np.zeros(0, dtype=np.int64)

    def _actions(self, obs: np.ndarray, episode_start: np.ndarray) -> np.ndarray:
        if len(self._next) != len(obs):
            self._next = np.zeros(len(obs), dtype=np.int64)
        self._next[episode_start] = 0
        devices = self._next.copy()
        self._next = (self._next + 1) % self.num_devices
        return self._schedule(obs, devices, self.move)


class RandomPolicy(_ReferencePolicy):
    """
    Uniformly random actions.

    :param env: the env the policy acts in (single, wrapped or vectorised)
    :param seed: seed of the action generator
    """

    def _actions(self, obs: np.ndarray, episode_start: np.ndarray) -> np.ndarray:
        return self.rng.integers(NUM_MOVES * self.num_devices, size=len(obs))


BASELINES: dict[str, type[_ReferencePolicy]] = {
    "max-age-first": MaxAgeFirstPolicy,
    "round-robin": RoundRobinPolicy,
    "random": RandomPolicy,
}


def _first_base_env(env: Any) -> UavAoIEnv:
    if isinstance(env, gym.Env):
        base = env.unwrapped
    elif hasattr(env, "envs"):  # DummyVecEnv and friends
        base = env.envs[0].unwrapped
    elif hasattr(env, "get_attr"):
        num_devices, n_cells, cell_size = (env.get_attr(name, [0])[0] for name in ("num_devices", "n_cells", "cell_size"))
        return _LayoutView(num_devices, n_cells, cell_size, env.observation_space, env.action_space)  # type: ignore[return-value]
    else:
        raise ValueError(f"env must be a UavAoIEnv, a wrapper of one or a VecEnv of them, got {type(env).__name__}")
    if not isinstance(base, UavAoIEnv):
        raise ValueError(f"env must wrap a UavAoIEnv, got {type(base).__name__}")
    return base


class _LayoutView:
    """What a policy reads of an env it cannot reach in-process (a ``SubprocVecEnv``)."""

    def __init__(self, num_devices: int, n_cells: int, cell_size: float, observation_space: Any, action_space: Any) -> None:
        self.num_devices = num_devices
        self.n_cells = n_cells
        self.cell_size = cell_size
        self.observation_space = observation_space
        self.action_space = action_space


def _active_tasks(env: Any, n_envs: int) -> list[UavTask]:
    if isinstance(env, gym.Env):
        tasks = [env.unwrapped.active_task]  # type: ignore[attr-defined]
    else:
        tasks = list(env.get_attr("active_task"))
    if len(tasks) != n_envs:
        raise ValueError(f"observation batch has {n_envs} rows but the env runs {len(tasks)} envs")
    return tasks
