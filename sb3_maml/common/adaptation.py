"""Building and fine-tuning the plain SB3 ``DQN`` of meta-test adaptation."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, StopTrainingOnMaxEpisodes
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
    ``model.learn`` with a budget in episodes or in steps. With a budget of ``n_episodes`` episodes,
    training stops after that many episodes, however they end (truncation or the env's own
    ``terminated``), and the exploration schedule (and a learning-rate schedule) follows the
    episodes, as ``EpisodeBudget`` says: on an env whose episodes all last their declared length
    ``T``, that is SB3's own schedule over ``n_episodes * T`` steps.
    """
    total_timesteps, budget = episode_budget(model, n_episodes, total_timesteps)
    if budget is not None:
        callbacks = [StopTrainingOnMaxEpisodes(max_episodes=budget.n_episodes), _EpisodeSchedule(budget)]
        callback = CallbackList([*callbacks, *([] if callback is None else [callback])])  # type: ignore[list-item]
    return model.learn(total_timesteps=total_timesteps, callback=callback, progress_bar=progress_bar)


def episode_budget(model: DQN, n_episodes: int | None, total_timesteps: int | None) -> tuple[int, EpisodeBudget | None]:
    """
    The step budget of ``learn`` and the ``EpisodeBudget`` of a budget given in episodes or in steps:
    ``(budget.steps, budget)`` for ``n_episodes``, ``(total_timesteps, None)`` for ``total_timesteps``.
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
        budget = EpisodeBudget(int(n_episodes), declared_episode_length(model.env))
        return budget.steps, budget
    if isinstance(total_timesteps, bool) or not isinstance(total_timesteps, int | np.integer) or total_timesteps < 1:
        raise ValueError(f"total_timesteps must be an integer >= 1, got {total_timesteps!r}")
    return int(total_timesteps), None


def declared_episode_length(env: VecEnv) -> int | None:
    """
    The longest an episode of ``env`` can last, where the env declares it: its spec's
    ``max_episode_steps``, else a ``max_episode_steps`` attribute of the env or a wrapper, else the
    limit of a ``TimeLimit`` wrapper; None where it declares none.
    """
    spec = env.get_attr("spec", indices=[0])[0]
    if spec is not None and spec.max_episode_steps is not None:
        return int(spec.max_episode_steps)
    for name in ("max_episode_steps", "_max_episode_steps"):
        if env.has_attr(name):
            value = env.get_attr(name, indices=[0])[0]
            if isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= 1:
                return int(value)
    return None


class EpisodeBudget:
    """
    Progress through a training budget of ``n_episodes`` episodes, for the exploration schedule
    (and any learning-rate schedule) of a budget in episodes.

    After step ``s`` of episode ``e`` (both counted from 0), the elapsed fraction of the budget is
    ``(e * T + min(s, T)) / (n_episodes * T)``: whole episodes count as ``1 / n_episodes`` each, however
    long they were, and the current one by its steps. ``T`` is the env's declared episode length
    (``declared_episode_length``); where the env declares none, ``T`` is the mean length of the
    episodes finished so far, and the first episode counts as 0 until it ends (ε stays at
    ``exploration_initial_eps`` through it). On an env whose episodes all last ``T`` steps this is
    SB3's own schedule over ``n_episodes * T`` steps, exactly.

    :param n_episodes: the budget in episodes, >= 1
    :param episode_length: the env's declared episode length, or None
    """

    # The step budget of ``learn`` where no length is declared: training stops after ``n_episodes``.
    UNBOUNDED_STEPS = 2**62

    def __init__(self, n_episodes: int, episode_length: int | None) -> None:
        self.n_episodes = int(n_episodes)
        self.episode_length = episode_length
        self.episodes = 0  # finished episodes
        self.steps = self.UNBOUNDED_STEPS if episode_length is None else self.n_episodes * episode_length
        self._episode_steps = 0  # steps of the current episode
        self._finished_steps = 0  # steps of the finished episodes

    def step(self, done: bool) -> None:
        """Count one environment step, ``done`` where it ended its episode."""
        self._episode_steps += 1
        if done:
            self.episodes += 1
            self._finished_steps += self._episode_steps
            self._episode_steps = 0

    def elapsed(self) -> tuple[float, float]:
        """``(elapsed, total)``, in steps of the length ``T``: the elapsed fraction is their ratio."""
        length: float
        if self.episode_length is not None:
            length = self.episode_length
        elif self.episodes:
            length = self._finished_steps / self.episodes
        else:
            return 0.0, float(self.n_episodes)
        return self.episodes * length + min(self._episode_steps, length), self.n_episodes * length

    def progress_remaining(self) -> float:
        """SB3's ``_current_progress_remaining``: 1 at the start of the budget, 0 at its end."""
        elapsed, total = self.elapsed()
        return 1.0 - float(elapsed) / float(total)


class _EpisodeSchedule(BaseCallback):
    """
    Makes a lone ``DQN.learn`` follow an ``EpisodeBudget``: SB3 sets the progress remaining to
    ``1 - num_timesteps / _total_timesteps`` right after each step's callbacks, so this callback
    sets ``_total_timesteps`` to the value that gives the budget's progress.
    """

    def __init__(self, budget: EpisodeBudget) -> None:
        super().__init__()
        self.budget = budget

    def _on_step(self) -> bool:
        self.budget.step(bool(self.locals["dones"][0]))
        elapsed, total = self.budget.elapsed()
        steps = self.model.num_timesteps
        if elapsed == steps:  # every episode so far lasted T: SB3's own arithmetic, bit for bit
            self.model._total_timesteps = int(total)
        else:
            self.model._total_timesteps = steps * total / elapsed if elapsed > 0 else math.inf  # type: ignore[assignment]
        return True
