"""Building and fine-tuning the plain SB3 ``DQN`` of meta-test adaptation."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.vec_env import VecEnv


def make_dqn(env: GymEnv, dqn_kwargs: Mapping[str, Any], initial_weights: Mapping[str, th.Tensor] | None = None) -> DQN:
    """
    A plain SB3 ``DQN`` on ``env`` built from ``dqn_kwargs`` (which must include ``policy``), whose
    Q-network and target network start from ``initial_weights`` (a ``q_net`` state dict) when given,
    and from the DQN's own random initialisation otherwise.

    :param env: the env to train on (a ``gym.Env``, a ``VecEnv`` or a registered id)
    :param dqn_kwargs: the ``DQN`` constructor's keyword arguments, ``policy`` among them
    :param initial_weights: a ``q_net`` state dict for the Q-network and its target network, or None
    :return: the untrained ``DQN``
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


ADAPT_LAYERS = ("all", "head")


def head_parameter_names(q_net: th.nn.Module) -> set[str]:
    """
    The names of the parameters of a Q-network's head: its last ``nn.Linear`` layer.

    :param q_net: the Q-network (SB3's ``QNetwork`` or any ``nn.Module``)
    :return: the head's parameter names, as ``named_parameters`` gives them
    """
    linear = [name for name, module in q_net.named_modules() if isinstance(module, th.nn.Linear)]
    if not linear:
        raise ValueError(f"adapt_layers='head' needs a Q-network with a linear output layer, got {type(q_net).__name__}")
    return {f"{linear[-1]}.{name}" for name, _ in q_net.get_submodule(linear[-1]).named_parameters()}


def freeze_body(model: DQN, adapt_layers: str = "head") -> DQN:
    """
    Make SB3's ``DQN.train`` train only the layers ``adapt_layers`` names: with ``"head"`` every
    parameter of the Q-network but its last linear layer's gets ``requires_grad=False`` (the body
    stays where it started: ANIL's adaptation); with ``"all"`` nothing changes. A saved and reloaded
    model trains every layer again.

    :param model: the DQN, before it trains
    :param adapt_layers: ``"head"`` or ``"all"``
    :return: ``model``
    """
    if adapt_layers not in ADAPT_LAYERS:
        raise ValueError(f"adapt_layers must be one of {ADAPT_LAYERS}, got {adapt_layers!r}")
    if adapt_layers == "head":
        head = head_parameter_names(model.q_net)
        for name, param in model.q_net.named_parameters():
            param.requires_grad_(name in head)
    return model


@contextlib.contextmanager
def without_log_folder(*models: BaseAlgorithm) -> Iterator[None]:
    """
    While SB3 sets up the learning of ``models``, give each one that would log nowhere (``verbose=0``,
    no ``tensorboard_log``, no logger set with ``set_logger``) the logger without outputs that SB3
    would configure for it, without the empty ``SB3-<date>`` folder in the temporary directory that
    SB3's ``configure`` makes for every such ``learn``: the inner learners of meta-training and the
    lanes of batched adaptation would otherwise leave one per task and meta-epoch. The model logs
    and behaves as it would without this; a later ``learn`` configures its logger as SB3 does.
    """
    quiet = [model for model in models if model.verbose == 0 and model.tensorboard_log is None and not model._custom_logger]
    for model in quiet:
        model._logger = Logger(folder=None, output_formats=[])
        model._custom_logger = True
    try:
        yield
    finally:
        for model in quiet:
            model._custom_logger = False


def learn_episodes(
    model: DQN,
    n_episodes: int | None = None,
    total_timesteps: int | None = None,
    callback: MaybeCallback = None,
    progress_bar: bool = False,
) -> DQN:
    """
    ``model.learn`` with a budget in episodes or in steps (give exactly one). With a budget of ``n_episodes`` episodes,
    training stops at the first step by which that many episodes have finished, counted over every
    env of the model's ``VecEnv`` and however they end (truncation or the env's own ``terminated``),
    and the exploration schedule (and a learning-rate schedule) follows the episodes, as
    ``EpisodeBudget`` says: on an env whose episodes all last their declared length ``T``, that is
    SB3's own schedule over ``n_episodes * T`` steps. When the budget is spent, the model's
    ``exploration_rate`` is the schedule's value at the end of the budget (``finish_episode_budget``).
    """
    total_timesteps, budget = episode_budget(model, n_episodes, total_timesteps)
    if budget is None:
        with without_log_folder(model):
            return model.learn(total_timesteps=total_timesteps, callback=callback, progress_bar=progress_bar)
    callbacks: list[BaseCallback] = [_EpisodeSchedule(budget)]
    if isinstance(callback, list):
        callbacks.append(CallbackList(callback))
    elif isinstance(callback, BaseCallback):
        callbacks.append(callback)
    elif callback is not None:
        callbacks.append(ConvertCallback(callback))
    callbacks.append(_EpisodeStop(budget))
    with without_log_folder(model):
        model.learn(total_timesteps=total_timesteps, callback=CallbackList(callbacks), progress_bar=progress_bar)
    if budget.done:
        finish_episode_budget(model, budget)
    return model


def finish_episode_budget(model: DQN, budget: EpisodeBudget) -> None:
    """
    Leave ``model`` at the end of its episode budget: SB3 returns from a rollout that a callback stops
    before it updates the progress and ε of that step, so they are set here, to the budget's progress
    after its last step, as a run that went on would have them.
    """
    model._current_progress_remaining = budget.progress_remaining()
    model.exploration_rate = model.exploration_schedule(model._current_progress_remaining)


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
        budget = EpisodeBudget(int(n_episodes), declared_episode_length(model.env), model.env.num_envs)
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
    long they were, and the current one by its steps. With several envs (a ``VecEnv``), ``e`` counts the
    finished episodes of all of them and each env's current episode adds its own ``min(s, T)``. ``T`` is
    the env's declared episode length (``declared_episode_length``); where the env declares none, ``T``
    is the mean length of the episodes finished so far, and the current episodes count as 0 until the
    first one ends (ε stays at ``exploration_initial_eps`` until then). On an env whose episodes all last
    ``T`` steps this is SB3's own schedule over ``n_episodes * T`` steps, exactly.

    :param n_episodes: the budget in episodes, >= 1
    :param episode_length: the env's declared episode length, or None
    :param n_envs: the number of envs whose episodes count
    """

    # The step budget of ``learn`` where no length is declared: training stops after ``n_episodes``.
    UNBOUNDED_STEPS = 2**62

    def __init__(self, n_episodes: int, episode_length: int | None, n_envs: int = 1) -> None:
        self.n_episodes = int(n_episodes)
        self.episode_length = episode_length
        self.n_envs = int(n_envs)
        self.episodes = 0  # finished episodes, of every env
        self.steps = self.UNBOUNDED_STEPS if episode_length is None else self.n_episodes * episode_length
        self._episode_steps = np.zeros(self.n_envs, dtype=np.int64)  # steps of each env's current episode
        self._finished_steps = 0  # steps of the finished episodes

    def step(self, done: bool | np.ndarray | Sequence[bool]) -> None:
        """Count one environment step of every env, ``done`` (one flag per env) where it ended an episode."""
        dones = np.atleast_1d(np.asarray(done, dtype=bool))
        if dones.shape != (self.n_envs,):
            raise ValueError(f"done must hold one flag per env ({self.n_envs}), got {dones.shape}")
        self._episode_steps += 1
        self.episodes += int(dones.sum())
        self._finished_steps += int(self._episode_steps[dones].sum())
        self._episode_steps[dones] = 0

    @property
    def done(self) -> bool:
        """Whether ``n_episodes`` episodes have finished."""
        return self.episodes >= self.n_episodes

    def elapsed(self) -> tuple[float, float]:
        """``(elapsed, total)``, in steps of the length ``T``: the elapsed fraction is their ratio."""
        length: float
        if self.episode_length is not None:
            length = self.episode_length
        elif self.episodes:
            length = self._finished_steps / self.episodes
        else:
            return 0.0, float(self.n_episodes)
        current = float(np.minimum(self._episode_steps, length).sum())
        if self.n_envs == 1:
            current = min(float(self._episode_steps[0]), length)  # one env: the scalar arithmetic, bit for bit
        return self.episodes * length + current, self.n_episodes * length

    def progress_remaining(self) -> float:
        """SB3's ``_current_progress_remaining``: 1 at the start of the budget, 0 at its end (never below)."""
        elapsed, total = self.elapsed()
        return max(0.0, 1.0 - float(elapsed) / float(total))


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
        self.budget.step(self.locals["dones"])
        elapsed, total = self.budget.elapsed()
        steps = self.model.num_timesteps
        if elapsed == steps and float(total).is_integer():  # every episode so far lasted T: SB3's own arithmetic
            self.model._total_timesteps = int(total)
        elif elapsed >= total:
            self.model._total_timesteps = steps  # the budget is spent: progress 0, not below
        else:
            self.model._total_timesteps = steps * total / elapsed if elapsed > 0 else math.inf  # type: ignore[assignment]
        return True


class _EpisodeStop(BaseCallback):
    """Stops ``learn`` at the step by which the budget's episodes have finished, over every env (last in the list)."""

    def __init__(self, budget: EpisodeBudget) -> None:
        super().__init__()
        self.budget = budget

    def _on_step(self) -> bool:
        return not self.budget.done
