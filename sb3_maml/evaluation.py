"""
The evaluation protocol of meta-test adaptation, for any env and any initialisation.

An *adaptation curve* fine-tunes a plain SB3 ``DQN`` from given initial weights on one task and,
every ``eval_every`` training episodes (and before the first), measures the greedy return, and the
per-step means of chosen ``info`` keys, on a separate evaluation env with fixed reset seeds.
Evaluation episodes are not counted as shots. Every arm of a comparison is built by ``make_dqn``
with the same arguments, so that only the initial weights differ.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.dqn.policies import QNetwork

from sb3_maml.common.adaptation import learn_episodes, make_dqn
from sb3_maml.common.batched_dqn import BatchedDQN, _check_own_envs, lanes_can_train, q_network_incompatibility
from sb3_maml.common.lanes import StackedQNetworks
from sb3_maml.context import copy_context


class _GreedyTally:
    """The episode returns and per-step ``info`` sums of one model's greedy evaluation episodes."""

    def __init__(self, info_keywords: Sequence[str]) -> None:
        self.returns: list[float] = []
        self.episode_return = 0.0
        self.sums = dict.fromkeys(info_keywords, 0.0)
        self.counts = dict.fromkeys(info_keywords, 0)

    def add_step(self, reward: Any, info: dict[str, Any]) -> None:
        self.episode_return += float(reward)
        for key in self.sums:
            if key in info:
                self.sums[key] += float(info[key])
                self.counts[key] += 1

    def end_episode(self) -> None:
        self.returns.append(self.episode_return)
        self.episode_return = 0.0

    def result(self) -> dict[str, float]:
        """``{"return": mean episode return, key: per-step mean of info[key], ...}`` for the keys seen."""
        result = {"return": float(np.mean(self.returns))}
        result.update({key: self.sums[key] / count for key, count in self.counts.items() if count})
        return result


def evaluate_greedy(
    model: Any,
    env: gym.Env,
    n_episodes: int,
    seed: int,
    info_keywords: Sequence[str] = ("aoi", "power"),
    deterministic: bool = True,
    context_from: Any = None,
) -> dict[str, float]:
    """
    Play ``n_episodes`` episodes of ``model`` (anything with SB3's ``predict``) on ``env`` with reset
    seeds ``seed, seed + 1, ...``.

    :param context_from: an env (or ``VecEnv``) whose ``sb3_maml.context.ContextWrapper`` context every
        episode starts from, where ``env`` has a ``ContextWrapper`` too (``copy_context`` before each
        reset): an adapted learner is evaluated on what its own adaptation has seen, each episode alike
    :return: ``{"return": mean episode return, key: per-step mean of info[key], ...}`` for the
        ``info_keywords`` the env reports
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    tally = _GreedyTally(info_keywords)
    for episode in range(n_episodes):
        if context_from is not None:
            copy_context(context_from, env)
        obs, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, info = env.step(action)
            tally.add_step(reward, info)
            done = terminated or truncated
        tally.end_episode()
    return tally.result()


class EvaluationSchedule:
    """
    After which numbers of training episodes an adaptation curve is evaluated: every ``eval_every``
    episodes (and before training), or exactly at the episode counts ``eval_at`` (0: before
    training). Either way the curve ends with an evaluation after the last training episode.
    """

    def __init__(self, eval_every: int | None = None, eval_at: Sequence[int] | None = None) -> None:
        if (eval_every is None) == (eval_at is None):
            raise ValueError(f"give exactly one of eval_every and eval_at, got eval_every={eval_every!r}, eval_at={eval_at!r}")
        if eval_every is not None and (isinstance(eval_every, bool) or not isinstance(eval_every, int) or eval_every < 1):
            raise ValueError(f"eval_every must be an integer >= 1, got {eval_every!r}")
        if eval_at is not None:
            at = list(eval_at)
            if not at or any(isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 0 for k in at):
                raise ValueError(f"eval_at must be a non-empty list of episode counts >= 0, got {eval_at!r}")
            if sorted(set(at)) != at:
                raise ValueError(f"eval_at must be increasing without repeats, got {eval_at!r}")
        self.eval_every = eval_every
        self.eval_at = None if eval_at is None else {int(k) for k in eval_at}

    def at_start(self) -> bool:
        return self.eval_at is None or 0 in self.eval_at

    def due(self, episodes: int) -> bool:
        if self.eval_at is not None:
            return episodes in self.eval_at
        assert self.eval_every is not None
        return episodes % self.eval_every == 0


class AdaptationCurveCallback(BaseCallback):
    """
    Greedy evaluation on a separate env before training and every ``eval_every`` training episodes
    (or at the episode counts ``eval_at``), and after the last one.

    :param eval_env: the evaluation env (same task as the training env; its episodes are not shots)
    :param eval_every: evaluate after every ``eval_every`` training episodes
    :param eval_episodes: episodes per evaluation
    :param eval_seed: reset seed of the first evaluation episode (the same seeds every evaluation)
    :param info_keywords: ``info`` keys whose per-step means are recorded
    :param eval_at: instead of ``eval_every``: the training-episode counts to evaluate after (0: before training)
    """

    def __init__(
        self,
        eval_env: gym.Env,
        eval_every: int | None = None,
        eval_episodes: int = 10,
        eval_seed: int = 10_000,
        info_keywords: Sequence[str] = ("aoi", "power"),
        eval_at: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        self.schedule = EvaluationSchedule(eval_every, eval_at)
        self.eval_env = eval_env
        self.eval_every = eval_every
        self.eval_episodes = eval_episodes
        self.eval_seed = eval_seed
        self.info_keywords = tuple(info_keywords)
        self.episodes = 0
        self.rows: list[dict[str, float]] = []

    def _evaluate(self) -> None:
        # A context env is evaluated from what the learner's own env has gathered (sb3_maml.context).
        own_env = self.model.get_env()
        result = evaluate_greedy(
            self.model, self.eval_env, self.eval_episodes, self.eval_seed, self.info_keywords, context_from=own_env
        )
        self.rows.append({"episode": self.episodes, "timesteps": self.num_timesteps, **result})

    def _on_training_start(self) -> None:
        if not self.rows and self.schedule.at_start():
            self._evaluate()

    def _on_training_end(self) -> None:
        if not self.rows or self.rows[-1]["episode"] != self.episodes:
            self._evaluate()

    def _on_step(self) -> bool:
        for done in self.locals["dones"]:
            if done:
                self.episodes += 1
                if self.schedule.due(self.episodes):
                    self._evaluate()
        return True


def adaptation_curve(
    model: DQN,
    eval_env: gym.Env,
    n_episodes: int,
    eval_every: int | None = None,
    eval_episodes: int = 10,
    eval_seed: int = 10_000,
    info_keywords: Sequence[str] = ("aoi", "power"),
    eval_at: Sequence[int] | None = None,
) -> pd.DataFrame:
    """
    Fine-tune ``model`` for ``n_episodes`` episodes and return its adaptation curve: one row per
    evaluation (every ``eval_every`` episodes, or at the episode counts ``eval_at``) with ``episode``
    (training episodes so far), ``timesteps``, ``return`` and the ``info_keywords`` means.
    """
    callback = AdaptationCurveCallback(eval_env, eval_every, eval_episodes, eval_seed, info_keywords, eval_at)
    learn_episodes(model, n_episodes=n_episodes, callback=callback)
    return pd.DataFrame(callback.rows)


class GreedyLanes:
    """
    The greedy policies of several weight sets of one Q-network, acting in one batched forward: the
    counterpart of ``BatchedDQN`` for evaluation only (``evaluate_greedy_batched`` takes either).

    :param template: a Q-network of the architecture (``model.q_net`` of an SB3 ``DQN``)
    :param states: one ``q_net`` state dict per lane
    """

    def __init__(self, template: QNetwork, states: Sequence[Mapping[str, th.Tensor]]) -> None:
        if not states:
            raise ValueError("states must hold at least one state dict, got none")
        reason = q_network_incompatibility(template)
        if reason is not None:
            raise ValueError(f"template cannot act in lanes: {reason}; evaluate each model with evaluate_greedy")
        self.online = StackedQNetworks(template, len(states), requires_grad=False)
        self.n_learners = len(states)
        self.observation_space = template.observation_space
        self.device = self.online.params[0].device
        with th.no_grad():
            for k, state in enumerate(states):
                if set(state) != set(self.online.names):
                    raise ValueError(
                        f"states[{k}] has keys {sorted(state)}, but the template's parameters are {self.online.names}"
                    )
                for name, stacked in zip(self.online.names, self.online.params, strict=True):
                    if tuple(state[name].shape) != tuple(stacked.shape[1:]):
                        raise ValueError(
                            f"states[{k}][{name!r}] has shape {tuple(state[name].shape)}, but the template's is "
                            f"{tuple(stacked.shape[1:])}"
                        )
                    stacked[k].copy_(state[name])

    def greedy_actions(self, observations: np.ndarray) -> np.ndarray:
        """The greedy action of each lane for its observation (``observations[k]`` for lane k)."""
        with th.no_grad():
            obs = th.as_tensor(observations, device=self.device).unsqueeze(1)
            return self.online.forward(obs).argmax(dim=2).squeeze(1).cpu().numpy()


def evaluate_greedy_batched(
    batched: BatchedDQN | GreedyLanes,
    learners: Sequence[int],
    eval_envs: Sequence[gym.Env],
    n_episodes: int,
    seed: int,
    info_keywords: Sequence[str] = ("aoi", "power"),
) -> list[dict[str, float]]:
    """
    ``evaluate_greedy`` of several learners of a ``BatchedDQN`` (or lanes of ``GreedyLanes``) at once, in lockstep: learner
    ``learners[i]`` plays ``n_episodes`` greedy episodes on ``eval_envs[learners[i]]`` with reset seeds
    ``seed, seed + 1, ...``, and one batched forward picks the actions of all of them.

    :return: one ``evaluate_greedy`` result per learner of ``learners``, in that order
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if len(eval_envs) != batched.n_learners:
        raise ValueError(f"eval_envs must hold one env per learner ({batched.n_learners}), got {len(eval_envs)}")
    _check_own_envs(eval_envs, "eval_envs")
    lanes = list(learners)
    tallies = [_GreedyTally(info_keywords) for _ in lanes]
    obs_shape = batched.observation_space.shape
    assert obs_shape is not None
    for episode in range(n_episodes):
        observations = np.zeros((batched.n_learners, *obs_shape), dtype=np.float32)
        for k in lanes:
            observations[k], _ = eval_envs[k].reset(seed=seed + episode)
        running = np.ones(len(lanes), dtype=bool)
        while running.any():
            actions = batched.greedy_actions(observations)
            for i in np.flatnonzero(running):
                k = lanes[i]
                observations[k], reward, terminated, truncated, info = eval_envs[k].step(int(actions[k]))
                tallies[i].add_step(reward, info)
                running[i] = not (terminated or truncated)
        for tally in tallies:
            tally.end_episode()
    return [tally.result() for tally in tallies]


def batched_adaptation_curves(
    models: Sequence[DQN],
    eval_envs: Sequence[gym.Env],
    n_episodes: int,
    eval_every: int | None = None,
    eval_episodes: int = 10,
    eval_seed: int = 10_000,
    info_keywords: Sequence[str] = ("aoi", "power"),
    eval_at: Sequence[int] | None = None,
    on_evaluation: Callable[[list[list[dict[str, float]]]], bool | None] | None = None,
) -> list[pd.DataFrame]:
    """
    ``adaptation_curve`` of N learners at once: fine-tune the ``models`` (plain SB3 ``DQN``, see
    ``BatchedDQN``) in lockstep for ``n_episodes`` episodes each, evaluating learner k on
    ``eval_envs[k]`` before training, every ``eval_every`` training episodes and at the end, exactly
    where ``AdaptationCurveCallback`` evaluates a lone ``DQN``.

    Learners that ``BatchedDQN`` cannot train exactly (``sb3_maml.common.batched_dqn.lane_incompatibility``, or
    two on one env object) are fine-tuned one after the other by their own ``learn``, each with the global
    random streams seeded by its ``seed`` first (as its construction left them), so with the curves of lone
    runs; ``on_evaluation`` is then called after each learner's whole curve.

    :param eval_at: instead of ``eval_every``: the training-episode counts to evaluate after
    :param on_evaluation: called with every learner's rows so far after each round of evaluations;
        returning False stops every learner there (a pruned hyperparameter trial, say), and the curves
        end at their last evaluation
    :return: one adaptation curve per model, with the columns of ``adaptation_curve``
    """
    schedule = EvaluationSchedule(eval_every, eval_at)
    if len(eval_envs) != len(models):
        raise ValueError(f"eval_envs must hold one env per model ({len(models)}), got {len(eval_envs)}")
    if not lanes_can_train(models):
        # SB3's own code for each learner, one after the other: the same curves as in lanes, by construction.
        curves = []
        for model, eval_env in zip(models, eval_envs, strict=True):
            if model.seed is not None:  # the global streams as the learner's construction seeded them
                set_random_seed(model.seed, using_cuda=model.device.type == "cuda")
            callback = AdaptationCurveCallback(eval_env, eval_every, eval_episodes, eval_seed, info_keywords, eval_at)
            learn_episodes(model, n_episodes=n_episodes, callback=callback)
            curves.append(callback.rows)
            if on_evaluation is not None and on_evaluation(curves) is False:
                break
        return [pd.DataFrame(rows) for rows in curves]
    batched = BatchedDQN(models)
    rows: list[list[dict[str, float]]] = [[] for _ in models]

    def evaluate(learners: Sequence[int]) -> None:
        results = evaluate_greedy_batched(batched, learners, eval_envs, eval_episodes, eval_seed, info_keywords)
        for k, result in zip(learners, results, strict=True):
            episodes = int(batched.episodes[k])
            rows[k].append({"episode": episodes, "timesteps": batched.models[k].num_timesteps, **result})

    pruned = False

    def on_episodes(_: BatchedDQN, finished: np.ndarray) -> bool:
        nonlocal pruned
        due = [int(k) for k in finished if schedule.due(int(batched.episodes[k]))]
        if due:
            evaluate(due)
            if on_evaluation is not None and on_evaluation(rows) is False:
                pruned = True
                return False
        return not pruned

    if schedule.at_start():
        evaluate(range(batched.n_learners))
    batched.learn(n_episodes=n_episodes, episode_callback=on_episodes)
    if not pruned:
        evaluate([k for k in range(batched.n_learners) if not rows[k] or rows[k][-1]["episode"] != batched.episodes[k]])
    return [pd.DataFrame(learner_rows) for learner_rows in rows]


__all__ = [
    "AdaptationCurveCallback",
    "EvaluationSchedule",
    "GreedyLanes",
    "adaptation_curve",
    "batched_adaptation_curves",
    "evaluate_greedy",
    "evaluate_greedy_batched",
    "make_dqn",
]
