"""Building and fine-tuning the plain SB3 ``DQN`` of meta-test adaptation."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import CallbackList, StopTrainingOnMaxEpisodes
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.vec_env import VecEnv


def make_dqn(env: GymEnv, dqn_kwargs: Mapping[str, Any], initial_weights: Mapping[str, th.Tensor] | None = None) -> DQN:
    """
    A plain SB3 ``DQN`` on ``env`` built from ``dqn_kwargs`` (which must include ``policy``), whose
    Q-network and target network start from ``initial_weights`` (a ``q_net`` state dict) when given,
    and from the DQN's own random initialisation otherwise.
    """
    kwargs = dict(dqn_kwargs)
    if "policy" not in kwargs:
        raise ValueError(f"dqn_kwargs must include 'policy', got keys {sorted(kwargs)}")
    model = DQN(env=env, **kwargs)
    if initial_weights is not None:
        try:
            model.q_net.load_state_dict(initial_weights)
            model.q_net_target.load_state_dict(initial_weights)
        except RuntimeError as error:
            raise ValueError(
                f"initial_weights do not fit the Q-network built from policy_kwargs={kwargs.get('policy_kwargs')}: {error}"
            ) from error
    return model


def learn_episodes(
    model: DQN,
    n_episodes: int | None = None,
    total_timesteps: int | None = None,
    callback: MaybeCallback = None,
    progress_bar: bool = False,
) -> DQN:
    """
    ``model.learn`` with a budget in episodes or in steps. An episode budget becomes
    ``n_episodes * T`` steps (so that the exploration schedule spans the whole budget, ``T`` read
    from the env's ``max_episode_steps`` or its spec) and training stops after ``n_episodes`` episodes.
    """
    total_timesteps, max_episodes = episode_budget(model, n_episodes, total_timesteps)
    if max_episodes is not None:
        stop = StopTrainingOnMaxEpisodes(max_episodes=max_episodes)
        callback = CallbackList([stop, *([] if callback is None else [callback])])  # type: ignore[list-item]
    return model.learn(total_timesteps=total_timesteps, callback=callback, progress_bar=progress_bar)


def episode_budget(model: DQN, n_episodes: int | None, total_timesteps: int | None) -> tuple[int, int | None]:
    """
    The step budget of ``learn`` and the episode cap of a budget given in episodes or in steps:
    ``(n_episodes * T, n_episodes)`` or ``(total_timesteps, None)``, ``T`` the episode length of the
    model's env (its ``max_episode_steps`` or its spec's).
    """
    if (n_episodes is None) == (total_timesteps is None):
        raise ValueError(
            f"give exactly one of n_episodes and total_timesteps, got n_episodes={n_episodes!r}, "
            f"total_timesteps={total_timesteps!r}"
        )
    if total_timesteps is None:
        if isinstance(n_episodes, bool) or not isinstance(n_episodes, int | np.integer) or n_episodes < 1:
            raise ValueError(f"n_episodes must be an integer >= 1, got {n_episodes!r}")
        assert model.env is not None
        return int(n_episodes) * _episode_length(model.env), int(n_episodes)
    if isinstance(total_timesteps, bool) or not isinstance(total_timesteps, int | np.integer) or total_timesteps < 1:
        raise ValueError(f"total_timesteps must be an integer >= 1, got {total_timesteps!r}")
    return int(total_timesteps), None


def _episode_length(env: VecEnv) -> int:
    spec = env.get_attr("spec", indices=[0])[0]
    if spec is not None and spec.max_episode_steps is not None:
        return int(spec.max_episode_steps)
    if env.has_attr("max_episode_steps"):
        return int(env.get_attr("max_episode_steps", indices=[0])[0])
    raise ValueError("n_episodes needs an env with a known episode length (spec.max_episode_steps); pass total_timesteps")
