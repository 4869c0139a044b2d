"""
The general path of ``inner_loop="adaptation"``: each task of a meta-batch is adapted by the very
learner ``MetaDQN.adapt`` returns, a plain SB3 ``DQN`` from θ trained by its own ``learn``, one task
after another, on the model's own env (the task set on every env of its ``VecEnv`` with
``env_method("set_task", task)``), then runs its query and takes its own training loss on it: the
task's run as ``sb3_maml.metadqn.task_run`` defines it, with SB3's own code for every step. It takes
every configuration SB3's ``DQN`` takes: any observation space and ``MultiInputPolicy``, images in
either channel order, ``DummyVecEnv`` or ``SubprocVecEnv`` with several envs and ``VecEnv`` wrappers
such as ``VecNormalize``, ``HerReplayBuffer``, ``n_steps``, ``optimize_memory_usage``, any optimizer,
dropout and batch norm, a custom ``QNetwork``, and a ``DQN`` subclass as the adaptation learner (from
an overridden ``make_adaptation_model``), whose own ``train`` loss is the query loss.

The lockstep lanes (``adaptation_loop``) are a fast implementation of the same definition, taken only
where ``sb3_maml.common.batched_dqn.lane_incompatibility`` finds nothing they would compute differently.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from sb3_maml.common.adaptation import learn_episodes
from sb3_maml.metadqn.task_run import (
    QUIET,
    EpisodeReturns,
    EpochRun,
    QueryTransitions,
    check_task_kept,
    count_step,
    learner_loss,
    phase_locals,
    query_phase,
    query_samples,
)

if TYPE_CHECKING:
    from sb3_maml.metadqn.helpers import MetaLearner, _EpochStats, _PhaseStats


@dataclass
class TaskRun:
    """One task of a meta-epoch on the general path: its adapted learner, its stream and its query transitions."""

    learner: DQN
    rng: np.random.Generator
    query: QueryTransitions


def general_meta_epoch(
    meta: MetaLearner, tasks: Sequence[Any], seeds: Sequence[int], callback: BaseCallback, stats: _EpochStats
) -> EpochRun | None:
    """
    Steps 2 to 4 of a meta-epoch on the general path: each task adapted by a lone SB3 ``DQN`` on the
    model's env, one after another, then its query.

    :return: the query losses and adapted weights for the meta-update, or None when the callback stopped training
    """
    env = meta.env
    assert env is not None
    runs = []
    for index, (task, seed) in enumerate(zip(tasks, seeds, strict=True)):
        rng = np.random.default_rng(int(seed))
        env.env_method("set_task", task)
        learner = meta.make_adaptation_model(env, initialization="meta", seed=int(seed), **QUIET)
        relay = _StepRelay(meta, callback, stats.support, "support", index)
        learn_episodes(learner, n_episodes=meta.support_episodes, callback=relay)
        meta._n_updates += learner._n_updates
        if relay.stopped:
            return None
        check_task_kept(env, task)
        # Where the support's last step left the envs (SB3 returns from that step before it records it).
        learner._last_obs = relay.last_obs
        if relay.last_original_obs is not None:
            learner._last_original_obs = relay.last_original_obs
        queries = query_phase(meta, [learner], [rng], [index], partial(_greedy, learner), callback, stats.query)
        if queries is None:
            return None
        check_task_kept(env, task)
        runs.append(TaskRun(learner=learner, rng=rng, query=queries[0]))
    return EpochRun(
        query_losses=[partial(query_loss, meta, run) for run in runs],
        adapted=[[param.detach() for param in run.learner.q_net.parameters()] for run in runs],
        buffers_from=[run.learner.q_net for run in runs],
        exploration_rate=float(np.mean([run.learner.exploration_rate for run in runs])),
    )


def _greedy(learner: DQN, learners: list[int]) -> dict[int, np.ndarray]:
    best, _ = learner.policy.predict(learner._last_obs, deterministic=True)  # type: ignore[arg-type]
    return {k: np.asarray(best) for k in learners}


class _StepRelay(BaseCallback):
    """
    The inner learner's callback: every env step of its ``learn`` is counted by ``task_run.count_step``
    (and reaches the user's callback with ``task_run.phase_locals``); it keeps the observations after the
    last step, where the query goes on.
    """

    def __init__(
        self, meta: MetaLearner, callback: BaseCallback, stats: _PhaseStats | None, phase: str, task_index: int | None
    ) -> None:
        super().__init__()
        self.meta, self.user_callback, self.stats = meta, callback, stats
        self.phase, self.task_index = phase, task_index
        self.stopped = False
        self.returns = EpisodeReturns()
        self.last_obs: Any = None
        self.last_original_obs: Any = None

    def _on_step(self) -> bool:
        actions, new_obs, rewards, dones, infos = (
            self.locals[name] for name in ("actions", "new_obs", "rewards", "dones", "infos")
        )
        self.last_obs = new_obs
        vec_normalize = self.model._vec_normalize_env
        self.last_original_obs = None if vec_normalize is None else vec_normalize.get_original_obs()
        finished = self.returns.step(self.model, rewards, dones, infos)  # type: ignore[arg-type]
        step_locals = phase_locals(actions, new_obs, rewards, dones, infos, self.phase, self.task_index, self.model)  # type: ignore[arg-type]
        if not count_step(self.meta, infos, dones, finished, self.stats, self.user_callback, step_locals):
            self.stopped = True
            return False
        return True


def query_loss(meta: MetaLearner, run: TaskRun, with_gradient: bool) -> tuple[float, list[th.Tensor] | None]:
    """
    The query loss ``L_i(θ_i')`` of one task (its adapted learner's own ``train`` loss on its query
    transitions) and, for FOMAML, its gradient at θ_i' for every Q-network parameter (frozen ones too).
    """
    return learner_loss(run.learner, query_samples(meta, run.query, run.rng), with_gradient)


def base_dummy_vec_env(env: VecEnv) -> DummyVecEnv | None:
    """The ``DummyVecEnv`` under a chain of ``VecEnv`` wrappers, or None (a ``SubprocVecEnv``, say)."""
    while isinstance(env, VecEnvWrapper):
        env = env.venv
    return env if isinstance(env, DummyVecEnv) else None
