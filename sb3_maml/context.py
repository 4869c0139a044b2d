"""
Context for any task family: what the agent has seen of the current task, as part of its observation.

A DQN that sees the last transitions of its task can infer the task from them, as Meta-Q-Learning
(Fakoor et al., 2020, https://arxiv.org/abs/1910.00125) and PEARL (Rakelly et al., 2019,
https://arxiv.org/abs/1903.08254) do: ``ContextWrapper`` appends the last ``horizon`` transitions
(observation, action, reward, next observation, done) of the current task to every observation, kept
across the episodes of a task, and ``ContextExtractor`` encodes them for SB3's ``MultiInputPolicy``,
permutation-invariantly (a small set encoder, mean-pooled) or in order (a GRU over the window). A plain
SB3 ``DQN`` trains on it unchanged::

    from stable_baselines3 import DQN
    from sb3_maml.context import ContextExtractor, ContextWrapper

    env = ContextWrapper(PointNavEnv(tasks="train", resample_tasks=True), horizon=16)
    extractor = dict(features_extractor_class=ContextExtractor)
    model = DQN("MultiInputPolicy", env, policy_kwargs=extractor)
    model.learn(36_000)

The wrapper clears the context when the task changes: at ``set_task`` (a new adaptation starts with
nothing seen), and at a reset whose task (``get_task()`` of the task protocol) differs from the last
one, as with an env that draws a new task at every reset. ``copy_context`` hands the context one env
has gathered to another (the evaluation env of an adaptation, say).
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

ENCODERS = ("mean", "gru")


class ContextWrapper(gym.Wrapper):
    """
    Observations of ``env`` with its task's context: a ``Dict`` space of ``"observation"`` (the env's
    own observation), ``"context"`` (the last ``horizon`` transitions of the current task, oldest first,
    each ``(observation, action, reward, next observation, done)`` flattened, with a one-hot action for a
    ``Discrete`` action space) and ``"mask"`` (1 for a transition, 0 for the zero padding in front of
    them, while fewer than ``horizon`` have been seen).

    The context is kept across the episodes of a task and cleared by ``set_task`` and by a reset that
    finds another task (``get_task()``, where the env has the task protocol); ``clear_context`` clears it
    by hand. ``done`` is the transition's ``terminated`` (a truncation is not the task's end).

    :param env: the env; its observation space must be a ``Box``, its action space ``Discrete`` or ``Box``
    :param horizon: the number of transitions in the context, at least 1
    :param across_episodes: keep the context across the episodes of a task (the default); ``False``
        clears it at every reset, so that it holds the current episode's transitions only (a window
        over the episode, as a frame stack over transitions)
    """

    def __init__(self, env: gym.Env, horizon: int = 16, across_episodes: bool = True) -> None:
        super().__init__(env)
        if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        if not isinstance(across_episodes, bool):
            raise ValueError(f"across_episodes must be a bool, got {across_episodes!r}")
        self.across_episodes = across_episodes
        if not isinstance(env.observation_space, spaces.Box):
            raise ValueError(f"env's observation_space must be a Box, got {env.observation_space}")
        if not isinstance(env.action_space, spaces.Discrete | spaces.Box):
            raise ValueError(f"env's action_space must be Discrete or Box, got {env.action_space}")
        self.horizon = int(horizon)
        self._obs_dim = int(np.prod(env.observation_space.shape))
        action_space = env.action_space
        self._action_dim = (
            int(action_space.n) if isinstance(action_space, spaces.Discrete) else int(np.prod(action_space.shape))
        )
        self.transition_dim = 2 * self._obs_dim + self._action_dim + 2
        self.observation_space = spaces.Dict(
            {
                "observation": env.observation_space,
                "context": spaces.Box(-np.inf, np.inf, (self.horizon, self.transition_dim), np.float32),
                "mask": spaces.Box(0.0, 1.0, (self.horizon,), np.float32),
            }
        )
        self._context: deque[np.ndarray] = deque(maxlen=self.horizon)
        self._last_obs: np.ndarray | None = None
        self._seen_task: Any = None

    # The task protocol, passed on to the env; a new task starts with an empty context.
    def set_task(self, task: Any) -> None:
        """Select ``task`` from the next reset on (the env's ``set_task``) and clear the context."""
        self.env.get_wrapper_attr("set_task")(task)
        self.clear_context()

    def get_task(self) -> Any:
        """The env's ``get_task()``."""
        return self.env.get_wrapper_attr("get_task")()

    def sample_tasks(self, n: int) -> list[Any]:
        """The env's ``sample_tasks(n)``."""
        return self.env.get_wrapper_attr("sample_tasks")(n)

    def clear_context(self) -> None:
        """Forget every transition seen."""
        self._context.clear()

    def get_context(self) -> list[np.ndarray]:
        """A copy of the transitions in the context, oldest first (each a flat ``float32`` array)."""
        return [transition.copy() for transition in self._context]

    def set_context(self, transitions: list[np.ndarray]) -> None:
        """Replace the context with ``transitions`` (``get_context``'s form; the last ``horizon`` are kept)."""
        for transition in transitions:
            if np.shape(transition) != (self.transition_dim,):
                raise ValueError(f"transitions must have shape ({self.transition_dim},), got {np.shape(transition)}")
        self._context = deque((np.asarray(t, dtype=np.float32).copy() for t in transitions), maxlen=self.horizon)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        task = self._current_task()
        if not self.across_episodes or (task is not None and not _same_task(task, self._seen_task)):
            self.clear_context()
        self._seen_task = task
        self._last_obs = np.asarray(obs, dtype=np.float32).reshape(-1)
        return self._observation(obs), info

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], SupportsFloat, bool, bool, dict]:
        if self._last_obs is None:
            raise RuntimeError("reset the env before step")
        obs, reward, terminated, truncated, info = self.env.step(action)
        next_obs = np.asarray(obs, dtype=np.float32).reshape(-1)
        self._context.append(
            np.concatenate(
                [self._last_obs, self._encode_action(action), [float(reward)], next_obs, [float(terminated)]]
            ).astype(np.float32)
        )
        self._last_obs = next_obs
        return self._observation(obs), reward, terminated, truncated, info

    def _current_task(self) -> Any:
        try:
            return self.env.get_wrapper_attr("get_task")()
        except AttributeError:
            return None

    def _encode_action(self, action: Any) -> np.ndarray:
        if isinstance(self.action_space, spaces.Discrete):
            encoded = np.zeros(self._action_dim, dtype=np.float32)
            encoded[int(np.asarray(action).reshape(-1)[0]) - int(self.action_space.start)] = 1.0
            return encoded
        return np.asarray(action, dtype=np.float32).reshape(-1)

    def _observation(self, obs: Any) -> dict[str, np.ndarray]:
        context = np.zeros((self.horizon, self.transition_dim), dtype=np.float32)
        mask = np.zeros(self.horizon, dtype=np.float32)
        n = len(self._context)
        if n:
            context[self.horizon - n :] = np.stack(self._context)
            mask[self.horizon - n :] = 1.0
        return {"observation": np.asarray(obs, dtype=self.env.observation_space.dtype), "context": context, "mask": mask}


class TaskFeatures(gym.Wrapper):
    """
    The task-aware variant of any family whose env describes a task as numbers: the observation of
    ``env`` with ``task_features(task)`` of the episode's task appended (an optional method of the
    task protocol, returning a flat array of a fixed size). A DQN on it knows its task: trained over a
    family it measures what knowing the task is worth. The task is read at each reset (``get_task()``),
    so that a ``set_task`` takes effect with the episode it selects.

    :param env: an env with a ``Box`` observation space, ``get_task()`` and ``task_features(task)``
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        for name in ("get_task", "task_features"):
            try:
                method = env.get_wrapper_attr(name)
            except AttributeError:
                method = None
            if not callable(method):
                raise ValueError(f"env must have {name}() to describe its task as numbers, got {env}")
        if not isinstance(env.observation_space, spaces.Box) or len(env.observation_space.shape) != 1:
            raise ValueError(f"env's observation_space must be a flat Box, got {env.observation_space}")
        features = self._features(self.env.get_wrapper_attr("get_task")())
        self._size = features.shape[0]
        base = env.observation_space
        low = np.concatenate([base.low, np.full(self._size, -np.inf)]).astype(np.float32)
        high = np.concatenate([base.high, np.full(self._size, np.inf)]).astype(np.float32)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self._current = features

    def _features(self, task: Any) -> np.ndarray:
        features = np.asarray(self.env.get_wrapper_attr("task_features")(task), dtype=np.float32)
        size = getattr(self, "_size", None)
        if features.ndim != 1 or not np.all(np.isfinite(features)) or (size is not None and features.shape[0] != size):
            want = "a flat array of finite numbers" + (f" of size {size}" if size is not None else "")
            raise ValueError(f"task_features(task) must return {want}, got shape {features.shape} for task {task!r}")
        return features

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._current = self._features(self.env.get_wrapper_attr("get_task")())
        return self._observation(obs), info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._observation(obs), reward, terminated, truncated, info

    def _observation(self, obs: Any) -> np.ndarray:
        return np.concatenate([np.asarray(obs, dtype=np.float32).reshape(-1), self._current]).astype(np.float32)


def _same_task(a: Any, b: Any) -> bool:
    """Whether two tasks are equal: by ``==``, and for dataclasses whose fields hold arrays field by field."""
    if a is b:
        return True
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
    if dataclasses.is_dataclass(a) and type(a) is type(b):
        return all(_same_task(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    try:
        return bool(a == b)
    except Exception:  # an == that is no bool and no dataclass to look into: not known to be the same
        return False


def context_wrappers(env: Any) -> list[ContextWrapper]:
    """The ``ContextWrapper`` of every env of ``env`` (a gymnasium env or an SB3 ``VecEnv``), in order."""
    envs = getattr(env, "envs", [env])
    found = []
    for inner in envs:
        while isinstance(inner, gym.Wrapper) and not isinstance(inner, ContextWrapper):
            inner = inner.env
        if isinstance(inner, ContextWrapper):
            found.append(inner)
    return found


def copy_context(source: Any, target: Any) -> bool:
    """
    Give ``target`` the context ``source`` has gathered (each a gymnasium env or an SB3 ``VecEnv`` with
    ``ContextWrapper``\\ s, env ``i`` of ``target`` taking env ``i`` of ``source``'s). Returns False where
    either has no ``ContextWrapper``.
    """
    sources, targets = context_wrappers(source), context_wrappers(target)
    if not sources or not targets:
        return False
    if len(sources) != len(targets):
        raise ValueError(f"source and target must hold as many envs, got {len(sources)} and {len(targets)}")
    for giver, taker in zip(sources, targets, strict=True):
        taker.set_context(giver.get_context())
        taker._seen_task = giver._seen_task
    return True


class ContextExtractor(BaseFeaturesExtractor):
    """
    Features of a ``ContextWrapper`` observation for SB3's ``MultiInputPolicy``: the observation,
    flattened, beside an encoding of the context. ``encoder="mean"`` embeds each transition with a small
    MLP and averages the embeddings of the transitions the mask keeps (a set encoder, as PEARL's:
    invariant to their order); ``"gru"`` runs a GRU over the window in order, oldest first, the mask as
    an extra input, and takes its last state. An empty context encodes as zeros. With ``squash`` (the
    default) the encoding goes through ``tanh``: bounded in [-1, 1] however large the rewards in the
    context are, so that it cannot swamp the observation beside it.

    :param observation_space: the wrapper's ``Dict`` space
    :param encoder: ``"mean"`` or ``"gru"``
    :param latent_dim: size of the context's encoding
    :param hidden_dim: width of the transition MLP (``"mean"``) or of the GRU's input layer (``"gru"``)
    :param squash: pass the encoding through ``tanh``
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        encoder: str = "mean",
        latent_dim: int = 32,
        hidden_dim: int = 64,
        squash: bool = True,
    ) -> None:
        if encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {encoder!r}")
        for name, value in (("latent_dim", latent_dim), ("hidden_dim", hidden_dim)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if not isinstance(observation_space, spaces.Dict) or set(observation_space.spaces) != {
            "observation",
            "context",
            "mask",
        }:
            raise ValueError(f"observation_space must be a ContextWrapper's Dict space, got {observation_space}")
        obs_dim = get_flattened_obs_dim(observation_space["observation"])
        super().__init__(observation_space, features_dim=obs_dim + latent_dim)
        shape = observation_space["context"].shape
        assert shape is not None
        width = int(shape[-1])
        self.encoder = encoder
        self.squash = bool(squash)
        self.flatten = nn.Flatten()
        if encoder == "mean":
            self.embed = nn.Sequential(nn.Linear(width, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, latent_dim), nn.ReLU())
        else:
            self.embed = nn.Sequential(nn.Linear(width + 1, hidden_dim), nn.ReLU())
            self.gru = nn.GRU(hidden_dim, latent_dim, batch_first=True)

    def encode(self, context: th.Tensor, mask: th.Tensor) -> th.Tensor:
        """The encoding ``(batch, latent_dim)`` of ``context`` ``(batch, H, width)`` under ``mask`` ``(batch, H)``."""
        if self.encoder == "mean":
            embedded = self.embed(context) * mask.unsqueeze(-1)
            encoding = embedded.sum(dim=1) / mask.sum(dim=1, keepdim=True).clamp(min=1.0)
        else:
            steps = self.embed(th.cat([context * mask.unsqueeze(-1), mask.unsqueeze(-1)], dim=-1))
            _, last = self.gru(steps)
            encoding = last[-1] * (mask.sum(dim=1, keepdim=True) > 0)
        return th.tanh(encoding) if self.squash else encoding

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        encoding = self.encode(observations["context"].float(), observations["mask"].float())
        return th.cat([self.flatten(observations["observation"].float()), encoding], dim=1)
