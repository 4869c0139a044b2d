"""
The ``inner_loop="adaptation"`` support phase of a meta-epoch: each task of the meta-batch is
adapted from θ exactly as ``MetaDQN.adapt`` adapts a new task.

``MetaDQN.adapt(env, n_episodes=K)`` fine-tunes a fresh SB3 ``DQN`` (``make_adaptation_model``):
θ and its target copy, an empty replay buffer, the policy optimizer (Adam by default) at
``inner_learning_rate`` with a fresh state, exploration from ``exploration_initial_eps`` down to
``exploration_final_eps`` over the first ``exploration_fraction`` of its K episodes, uniform actions
for the first ``learning_starts`` steps, target updates every ``target_update_interval`` steps,
``train_freq``, ``gradient_steps``, ``batch_size`` and ``max_grad_norm`` as given. The support
phase builds that same ``DQN`` for each task of the meta-batch (with the task's seed) and trains
them all for ``support_episodes`` episodes in lockstep with ``BatchedDQN``, which computes what each
lone ``DQN.learn`` computes. So meta-training optimises θ for the very procedure it is tested with.

The paper's algorithm 3 (``inner_loop="paper"``) instead takes SGD or Adam steps on task buffers that
persist across meta-epochs, under one global exploration schedule, with the warm-up on a task's
first visit only: ``paper_loop``.

The inner learners log nothing of their own: TensorBoard and the console are the ``MetaDQN``'s.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback

from sb3_maml.common.adaptation import without_log_folder
from sb3_maml.common.batched_dqn import BatchedDQN

if TYPE_CHECKING:
    from sb3_maml.metadqn.helpers import MetaLearner, _Lane, _PhaseStats


# The inner learners' own logging off: SB3 would give each its own TensorBoard run (``DQN_<n>``) and
# print its device, per task and meta-epoch.
_QUIET: dict[str, Any] = dict(tensorboard_log=None, verbose=0)


def adapt_support_phase(
    meta: MetaLearner, lanes: Sequence[_Lane], seeds: Sequence[int], callback: BaseCallback, stats: _PhaseStats
) -> list[DQN] | None:
    """
    Adapt θ to the task of every lane with ``meta``'s adaptation procedure for ``support_episodes``
    episodes, in lockstep, and leave each adapted network (and its target network) in the lane's slot
    of ``meta.task_q_nets`` (``meta.task_q_nets_target``). Every env step counts in
    ``meta.num_timesteps`` and reaches ``callback`` with SB3's rollout locals.

    :return: the adapted learners (plain SB3 ``DQN``, their replay buffers holding the support
        transitions), or None when the callback stopped training
    """
    models = [
        meta.make_adaptation_model(lane.env, initialization="meta", seed=int(seed), **_QUIET)
        for lane, seed in zip(lanes, seeds, strict=True)
    ]
    batched = BatchedDQN(models)
    relay = _CallbackRelay(meta, callback, stats, lanes)
    batched.learn(n_episodes=meta.support_episodes, step_callback=relay)
    if relay.stopped:
        return None
    with th.no_grad():
        for slot in range(len(lanes)):
            for task_param, adapted in zip(meta.task_q_nets.params, batched.online.params, strict=True):
                task_param[slot].copy_(adapted[slot])
            for task_param, adapted in zip(meta.task_q_nets_target.params, batched.target.params, strict=True):
                task_param[slot].copy_(adapted[slot])
    for slot, (lane, model) in enumerate(zip(lanes, models, strict=True)):
        assert model.replay_buffer is not None
        lane.buffer = model.replay_buffer
        lane.exploration_rate = model.exploration_rate  # the query acts with the adaptation's final ε
        # The env was reset automatically at the end of the last support episode: the query starts there.
        lane.obs = relay.last_obs[slot]
    meta._n_updates += sum(model._n_updates for model in models)
    return models


class _CallbackRelay:
    """
    The ``BatchedDQN`` step hook of a phase run for MetaDQN: every env step is counted by
    ``MetaDQN._on_phase_step``, as in the paper loop's lanes, and reaches the user's callback with
    SB3's rollout locals (plus ``lanes`` and the lane index ``k``).
    """

    def __init__(self, meta: MetaLearner, callback: BaseCallback, stats: _PhaseStats | None, lanes: Sequence[Any]) -> None:
        self.meta, self.callback, self.stats, self.lanes = meta, callback, stats, lanes
        self.stopped = False
        self.last_obs: dict[int, np.ndarray] = {}  # each lane's observation after its last step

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
        self.last_obs[k] = new_obs[0]
        episode = infos[0].get("episode") if dones[0] else None
        lane_locals: dict[str, Any] = dict(
            actions=actions, new_obs=new_obs, rewards=rewards, dones=dones, infos=infos, lanes=self.lanes, k=k
        )
        finished_returns = [] if episode is None else [float(episode["r"])]
        if not self.meta._on_phase_step(infos, dones, finished_returns, self.stats, self.callback, lane_locals):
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
    from sb3_maml.metadqn.general_loop import _QUIET as quiet
    from sb3_maml.metadqn.general_loop import _StepRelay, base_dummy_vec_env

    env = meta.env
    assert env is not None
    base = base_dummy_vec_env(env)
    assert base is not None  # MetaDQN refuses a warm start on other VecEnvs at construction
    originals = list(base.envs)
    base.envs = [ResampleTask(sub_env) for sub_env in originals]
    try:
        model = meta.make_adaptation_model(env, initialization="meta", **quiet)
        relay = _StepRelay(meta, callback, None)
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
    env = ResampleTask(meta._lane_env(0))
    model = meta.make_adaptation_model(env, initialization="meta", **_QUIET)
    relay = _CallbackRelay(meta, callback, None, [])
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
