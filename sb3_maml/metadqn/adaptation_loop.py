"""
The lockstep lanes of ``inner_loop="adaptation"``: a fast implementation of a task's run as
``sb3_maml.metadqn.task_run`` defines it, for every task of the meta-batch at once.

Each task's learner is the ``DQN`` that ``MetaDQN.adapt`` would build (``make_adaptation_model`` on
the lane's own copy of the model's env, with the task's seed). ``BatchedDQN`` trains all of them for
``support_episodes`` episodes in lockstep, computing what each lone ``DQN.learn`` computes; the query
then runs through ``task_run.query_phase`` as on the general path, with one batched forward for the
greedy actions of every learner; and the query loss is the learners' TD loss (SB3's ``DQN.train``
loss, which the allowlist of ``sb3_maml.common.batched_dqn.lane_incompatibility`` guarantees is the
learners' own) computed on the stacked networks with each learner's ``gamma``. So meta-training
optimises θ for the very procedure it is tested with, and the general path (``general_loop``) gives
the same θ up to the float rounding of batched matrix products.

The lanes also run the built-in multi-task warm start (``multitask_warm_start``); the paper's loop
runs on lanes of its own (``paper_loop``). The inner learners log nothing of their own: TensorBoard and
the console are the ``MetaDQN``'s.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from functools import partial
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_maml.common.adaptation import without_log_folder
from sb3_maml.common.batched_dqn import BatchedDQN
from sb3_maml.common.lanes import StackedBatch, td_losses
from sb3_maml.metadqn.helpers import _MonitorRelay, _monitors_of
from sb3_maml.metadqn.task_run import (
    QUIET,
    EpochRun,
    QueryTransitions,
    check_task_kept,
    count_step,
    phase_locals,
    query_phase,
    query_samples,
)

if TYPE_CHECKING:
    from sb3_maml.metadqn.helpers import MetaLearner, _EpochStats, _PhaseStats


def lane_env(meta: MetaLearner, slot: int) -> gym.Env:
    """
    The env copy of lane ``slot``, made on first use from the model's env. Each ``Monitor`` of the
    wrapper chain is copied without its open results file and relays the lane's finished episodes
    to the user's ``Monitor`` (its ``monitor.csv`` and episode lists), as plain DQN's episodes would.
    """
    assert isinstance(meta.env, DummyVecEnv)
    while len(meta._lane_envs) <= slot:
        source = meta.env.envs[0]
        monitors = _monitors_of(source)
        writers = [monitor.results_writer for monitor in monitors]
        try:
            for monitor in monitors:
                monitor.results_writer = None
            copied = copy.deepcopy(source)
        except Exception as error:
            raise ValueError(
                f"env must be copyable with copy.deepcopy so that MetaDQN can run its tasks side by side: {error}"
            ) from error
        finally:
            for monitor, writer in zip(monitors, writers, strict=True):
                monitor.results_writer = writer
        for lane_monitor, monitor in zip(_monitors_of(copied), monitors, strict=True):
            lane_monitor.results_writer = _MonitorRelay(monitor)  # type: ignore[assignment]
        meta._lane_envs.append(copied)
    return meta._lane_envs[slot]


def lane_meta_epoch(
    meta: MetaLearner, tasks: Sequence[Any], seeds: Sequence[int], callback: BaseCallback, stats: _EpochStats
) -> EpochRun | None:
    """
    Steps 2 to 4 of a meta-epoch on the lanes: every task's learner built on its lane's env, the support
    phase of all of them in lockstep (``BatchedDQN``), then their query phase in lockstep.

    :return: the query losses and adapted weights for the meta-update, or None when the callback stopped training
    """
    envs = [lane_env(meta, slot) for slot in range(len(tasks))]
    for env, task in zip(envs, tasks, strict=True):
        env.get_wrapper_attr("set_task")(task)
    learners = [
        meta.make_adaptation_model(env, initialization="meta", seed=int(seed), **QUIET)
        for env, seed in zip(envs, seeds, strict=True)
    ]
    batched = BatchedDQN(learners)
    relay = _CallbackRelay(meta, callback, stats.support, "support", learners)
    batched.learn(n_episodes=meta.support_episodes, step_callback=relay)
    meta._n_updates += sum(learner._n_updates for learner in learners)
    if relay.stopped:
        return None
    for k, (learner, task) in enumerate(zip(learners, tasks, strict=True)):
        assert learner.env is not None
        check_task_kept(learner.env, task)
        # The env was reset automatically at the end of the last support episode: the query starts there.
        learner._last_obs = relay.last_obs[k]
    rngs = [np.random.default_rng(int(seed)) for seed in seeds]

    def greedy(ks: list[int]) -> dict[int, np.ndarray]:
        observations = np.stack([learner._last_obs[0] for learner in learners])  # type: ignore[index]
        best = batched.greedy_actions(observations)
        return {k: best[k : k + 1] for k in ks}

    queries = query_phase(meta, learners, rngs, range(len(tasks)), greedy, callback, stats.query)
    if queries is None:
        return None
    for learner, task in zip(learners, tasks, strict=True):
        assert learner.env is not None
        check_task_kept(learner.env, task)
    adapted = [[param[k].detach().clone() for param in batched.online.params] for k in range(len(tasks))]
    targets = [[param[k].detach().clone() for param in batched.target.params] for k in range(len(tasks))]
    return EpochRun(
        query_losses=[
            partial(_query_loss, meta, batched, learners[k], queries[k], rngs[k], adapted[k], targets[k])
            for k in range(len(tasks))
        ],
        adapted=adapted,
        exploration_rate=float(np.mean([learner.exploration_rate for learner in learners])),
    )


def _query_loss(
    meta: MetaLearner,
    batched: BatchedDQN,
    learner: DQN,
    query: QueryTransitions,
    rng: np.random.Generator,
    adapted: list[th.Tensor],
    target: list[th.Tensor],
    with_gradient: bool,
) -> tuple[float, list[th.Tensor] | None]:
    """
    Step 4 on the lanes: the TD loss of SB3's ``DQN.train`` (Huber, 1-step targets from the adapted target
    network, the learner's ``gamma``) on the task's query samples, at the adapted weights, with its gradient.
    """
    samples = query_samples(meta, query, rng)
    batch = StackedBatch(
        observations=samples.observations.unsqueeze(0),  # type: ignore[union-attr]
        actions=samples.actions.long().unsqueeze(0),
        next_observations=samples.next_observations.unsqueeze(0),  # type: ignore[union-attr]
        rewards=samples.rewards.unsqueeze(0),
        dones=samples.dones.unsqueeze(0),
    )
    params = [param.unsqueeze(0).clone().requires_grad_(with_gradient) for param in adapted]
    target_params = [param.unsqueeze(0) for param in target]
    loss = td_losses(batched.online, None, batch, learner.gamma, params=params, target_params=target_params).sum()
    if not with_gradient:
        return loss.item(), None
    gradients = th.autograd.grad(loss, params)
    return loss.item(), [grad.squeeze(0).detach() for grad in gradients]


class _CallbackRelay:
    """
    The ``BatchedDQN`` step hook of a phase run for MetaDQN: every env step is counted by
    ``task_run.count_step`` and reaches the user's callback with ``task_run.phase_locals``, as on the
    general path; it keeps each learner's observation after its last step, where the query goes on.
    """

    def __init__(
        self,
        meta: MetaLearner,
        callback: BaseCallback,
        stats: _PhaseStats | None,
        phase: str,
        learners: Sequence[DQN],
        numbered: bool = True,
    ) -> None:
        self.meta, self.callback, self.stats, self.phase, self.learners = meta, callback, stats, phase, learners
        self.numbered = numbered  # learner k is task k of the meta-batch (not in the warm start)
        self.stopped = False
        self.last_obs: dict[int, np.ndarray] = {}  # each learner's observation after its last step

    def __call__(
        self,
        _: BatchedDQN,
        k: int,
        actions: np.ndarray,
        new_obs: np.ndarray,
        rewards: np.ndarray,
        dones: np.ndarray,
        infos: list,
    ) -> bool:
        self.last_obs[k] = new_obs
        episode = infos[0].get("episode") if dones[0] else None
        step_locals = phase_locals(
            actions, new_obs, rewards, dones, infos, self.phase, k if self.numbered else None, self.learners[k]
        )
        finished_returns = [] if episode is None else [float(episode["r"])]
        if not count_step(self.meta, infos, dones, finished_returns, self.stats, self.callback, step_locals):
            self.stopped = True
            return False
        return True


class ResampleTask(gym.Wrapper):
    """
    Draws a task from the env's pool (its own ``sample_tasks``) at every reset: multi-task training.
    A seeded reset first reseeds the env (and so its task generator), then draws, as
    ``UavAoIEnv(resample_tasks=True)`` does, so that the tasks depend on the seed alone.
    """

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        if seed is not None:
            self.env.reset(seed=seed, options=options)
        self.env.get_wrapper_attr("set_task")(self.env.get_wrapper_attr("sample_tasks")(1)[0])
        return self.env.reset(options=options)


def general_warm_start(meta: MetaLearner, total_timesteps: int, callback: BaseCallback) -> bool:
    """
    ``multitask_warm_start`` on the general path: the same ``DQN``, trained by its own ``learn`` on the
    model's env, whose envs (those of the ``DummyVecEnv`` under any ``VecEnv`` wrappers) each draw a
    new task at every reset for the time of the warm start, as ``ResampleTask`` makes them.

    :return: False when the callback stopped training
    """
    from sb3_maml.metadqn.general_loop import _StepRelay, base_dummy_vec_env

    env = meta.env
    assert env is not None
    base = base_dummy_vec_env(env)
    assert base is not None  # MetaDQN refuses a warm start on other VecEnvs at construction
    originals = list(base.envs)
    base.envs = [ResampleTask(sub_env) for sub_env in originals]
    try:
        model = meta.make_adaptation_model(env, initialization="meta", **QUIET)
        relay = _StepRelay(meta, callback, None, "warm_start", None)
        meta._warm_start_learner = model  # θ as it stands, for ``current_q_net_state``
        with without_log_folder(model):
            model.learn(total_timesteps=total_timesteps, callback=relay)
    finally:
        base.envs = originals
        meta._warm_start_learner = None
    meta.q_net.load_state_dict(model.q_net.state_dict())
    meta.q_net_target.load_state_dict(model.q_net.state_dict())
    meta._n_updates += model._n_updates
    return not relay.stopped


def multitask_warm_start(meta: MetaLearner, total_timesteps: int, callback: BaseCallback) -> bool:
    """
    Pre-train θ as a multi-task DQN for ``total_timesteps`` environment steps: the adaptation
    procedure's ``DQN`` (``make_adaptation_model``, from θ, with the model's seed) on a copy of the
    env that draws a new task at every reset, as a multi-task DQN baseline trains. θ and the policy's
    target network then take its weights; the meta optimizer's state is left alone.

    :return: False when the callback stopped training
    """
    env = ResampleTask(lane_env(meta, 0))
    model = meta.make_adaptation_model(env, initialization="meta", **QUIET)
    relay = _CallbackRelay(meta, callback, None, "warm_start", [model], numbered=False)
    learner = BatchedDQN([model])
    meta._warm_start_learner = learner  # θ as it stands, for ``current_q_net_state``
    try:
        learner.learn(total_timesteps=total_timesteps, step_callback=relay)
    finally:
        meta._warm_start_learner = None
    meta.q_net.load_state_dict(model.q_net.state_dict())
    meta.q_net_target.load_state_dict(model.q_net.state_dict())
    meta._n_updates += model._n_updates
    return not relay.stopped
