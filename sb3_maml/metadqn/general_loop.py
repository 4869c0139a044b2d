"""
The general inner loop of ``inner_loop="adaptation"``: each task of a meta-batch is adapted by the
very learner ``MetaDQN.adapt`` returns, a plain SB3 ``DQN`` from θ trained by its own ``learn``, one
task after another, on the model's own env (the task set on every env of its ``VecEnv`` with
``env_method("set_task", task)``). It takes every configuration SB3's ``DQN`` takes: any observation
space and ``MultiInputPolicy``, images in either channel order, ``DummyVecEnv`` or ``SubprocVecEnv``
with several envs and ``VecEnv`` wrappers such as ``VecNormalize``, ``HerReplayBuffer``, ``n_steps``,
``optimize_memory_usage``, any optimizer, dropout and batch norm, a custom ``QNetwork``.

The lockstep lanes (``adaptation_loop``) are a fast path of the same computation, taken only where
``sb3_maml.common.batched_dqn.lane_incompatibility`` finds nothing they would compute differently;
both draw a task's random numbers from the same streams, so on a configuration both take they give
the same θ up to float rounding.

Per task, with the task's seed ``s`` and its stream ``rng = numpy.random.default_rng(s)``:

- support: ``make_adaptation_model(env, seed=s)`` learns ``support_episodes`` episodes (counted over
  every env, ``sb3_maml.learn_episodes``);
- query: ``query_episodes`` more episodes (counted over every env), each action uniform with the
  adaptation's final ε (or while the learner's buffer holds fewer than ``learning_starts``
  transitions) and greedy otherwise, from ``rng``; the transitions go to the learner's replay buffer
  (``DQN._store_transition``, so ``VecNormalize``, terminal observations and time-outs are SB3's);
- query loss: SB3's ``DQN.train`` loss of the adapted learner (its TD targets from its target
  network, n-step discounts where its buffer gives them) on the query transitions, all of them or
  ``query_batch_size`` drawn from ``rng``, in train mode as ``DQN.train`` sets it. With a
  ``HerReplayBuffer`` the query episodes go to a buffer of their own, and the loss takes a minibatch
  of ``query_batch_size`` (else ``batch_size``) of it, relabelled as HER's ``sample`` relabels.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer
from torch.nn import functional as F

from sb3_maml.common.adaptation import learn_episodes

if TYPE_CHECKING:
    from sb3_maml.metadqn.helpers import MetaLearner, _PhaseStats

# The inner learners' own logging off, as in the lanes.
_QUIET: dict[str, Any] = dict(tensorboard_log=None, verbose=0)


@dataclass
class TaskRun:
    """One task of a meta-epoch on the general path: its adapted learner and its query transitions."""

    learner: DQN
    rng: np.random.Generator
    positions: list[tuple[int, int]] = field(default_factory=list)  # (buffer position, env index) per transition
    query_buffer: ReplayBuffer | None = None  # HerReplayBuffer: the query's own buffer (it relabels, no positions)


def adapt_tasks(
    meta: MetaLearner,
    tasks: Sequence[Any],
    seeds: Sequence[int],
    callback: BaseCallback,
    support: _PhaseStats,
    query: _PhaseStats,
) -> list[TaskRun] | None:
    """
    Adapt θ to each task with a lone SB3 ``DQN`` on the model's env, then run its query episodes.

    :return: one ``TaskRun`` per task, or None when the callback stopped training
    """
    env = meta.env
    assert env is not None
    runs = []
    for task, seed in zip(tasks, seeds, strict=True):
        rng = np.random.default_rng(int(seed))
        rng.integers(2**31 - 1)  # the lanes draw their env's first reset seed here: the same stream after it
        env.env_method("set_task", task)
        learner = meta.make_adaptation_model(env, initialization="meta", seed=int(seed), **_QUIET)
        relay = _StepRelay(meta, callback, support)
        learn_episodes(learner, n_episodes=meta.support_episodes, callback=relay)
        meta._n_updates += learner._n_updates
        if relay.stopped:
            return None
        _check_task_kept(env, task)
        run = TaskRun(learner=learner, rng=rng)
        if not _run_query(meta, run, relay, callback, query):
            return None
        runs.append(run)
    return runs


def _check_task_kept(env: VecEnv, task: Any) -> None:
    from sb3_maml.metadqn.helpers import _task_key

    for index, current in enumerate(env.env_method("get_task")):
        if _task_key(current) != _task_key(task):
            raise ValueError(
                f"env must keep the task set with set_task across resets, but after a reset env {index}'s get_task() "
                f"returned {current!r} instead of {task!r}: an env that draws a new task at every reset (such as one "
                f"built with resample_tasks=True) cannot be meta-trained; build it without resampling"
            )


class _StepRelay(BaseCallback):
    """
    The inner learner's callback: every env step of its ``learn`` is counted by ``MetaDQN._on_phase_step``
    (and reaches the user's callback with SB3's rollout locals); it keeps the observations after the last
    step, where the query goes on.
    """

    def __init__(self, meta: MetaLearner, callback: BaseCallback, stats: _PhaseStats | None) -> None:
        super().__init__()
        self.meta, self.user_callback, self.stats = meta, callback, stats
        self.stopped = False
        self.returns = _Returns()
        self.last_obs: Any = None
        self.last_original_obs: Any = None

    def _on_step(self) -> bool:
        new_obs, rewards, dones, infos = (self.locals[name] for name in ("new_obs", "rewards", "dones", "infos"))
        self.last_obs = new_obs
        vec_normalize = self.model._vec_normalize_env
        self.last_original_obs = None if vec_normalize is None else vec_normalize.get_original_obs()
        finished = self.returns.step(self.model, rewards, dones, infos)  # type: ignore[arg-type]
        if not self.meta._on_phase_step(infos, dones, finished, self.stats, self.user_callback, self.locals):
            self.stopped = True
            return False
        return True


class _Returns:
    """The return of each env's current episode (the ``Monitor``'s where it reports one, else the original rewards)."""

    def __init__(self) -> None:
        self.sums: np.ndarray | None = None

    def step(self, model: DQN, rewards: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> list[float]:
        vec_normalize = model._vec_normalize_env
        original = rewards if vec_normalize is None else vec_normalize.get_original_reward()
        if self.sums is None:
            self.sums = np.zeros(len(dones))
        self.sums += np.asarray(original, dtype=np.float64)
        finished = []
        for index in np.flatnonzero(dones):
            episode = infos[index].get("episode")
            finished.append(float(episode["r"]) if episode is not None else float(self.sums[index]))
            self.sums[index] = 0.0
        return finished


def _run_query(meta: MetaLearner, run: TaskRun, relay: _StepRelay, callback: BaseCallback, stats: _PhaseStats) -> bool:
    """The query episodes of one task with its adapted learner; False when the callback stopped training."""
    learner = run.learner
    env = learner.get_env()
    assert env is not None and learner.replay_buffer is not None
    buffer = learner.replay_buffer
    if isinstance(buffer, HerReplayBuffer):
        run.query_buffer = _fresh_buffer_like(learner)
    # Where the support's last step left the envs (SB3 returns from that step before it records it).
    learner._last_obs = relay.last_obs
    if relay.last_original_obs is not None:
        learner._last_original_obs = relay.last_original_obs
    n_envs = env.num_envs
    n_actions = int(meta.action_space.n)  # type: ignore[attr-defined]
    exploration_rate = learner.exploration_rate
    returns = _Returns()
    finished_episodes = 0
    while finished_episodes < meta.query_episodes:
        actions = np.full(n_envs, -1, dtype=np.int64)
        for index in range(n_envs):
            if buffer.size() < meta.learning_starts or run.rng.random() < exploration_rate:
                actions[index] = run.rng.integers(n_actions)
        greedy = actions < 0
        if greedy.any():
            best, _ = learner.policy.predict(learner._last_obs, deterministic=True)  # type: ignore[arg-type]
            actions[greedy] = np.asarray(best).reshape(n_envs)[greedy]
        new_obs, rewards, dones, infos = env.step(actions)
        target = buffer if run.query_buffer is None else run.query_buffer
        if run.query_buffer is None:
            run.positions.extend((buffer.pos, index) for index in range(n_envs))
        learner._store_transition(target, actions, new_obs, rewards, dones, infos)  # type: ignore[arg-type]
        if run.query_buffer is not None:  # HER keeps its episodes apart: its samples come from its own buffer
            run.positions.extend((-1, index) for index in range(n_envs))
        finished = returns.step(learner, rewards, dones, infos)
        finished_episodes += int(np.sum(dones))
        step_locals = dict(actions=actions, new_obs=new_obs, rewards=rewards, dones=dones, infos=infos)
        if not meta._on_phase_step(infos, dones, finished, stats, callback, step_locals):
            return False
    return True


def _fresh_buffer_like(learner: DQN) -> ReplayBuffer:
    """An empty buffer of the learner's class and arguments, as ``OffPolicyAlgorithm._setup_model`` builds it."""
    buffer = learner.replay_buffer
    assert buffer is not None
    kwargs = dict(learner.replay_buffer_kwargs)
    if isinstance(buffer, HerReplayBuffer):
        kwargs["env"] = learner.env
    return type(buffer)(
        learner.buffer_size,
        learner.observation_space,
        learner.action_space,
        device=learner.device,
        n_envs=learner.n_envs,
        optimize_memory_usage=learner.optimize_memory_usage,
        **kwargs,
    )


def query_loss(meta: MetaLearner, run: TaskRun, with_gradient: bool) -> tuple[float, list[th.Tensor] | None]:
    """
    The query loss ``L_i(θ_i')`` of one task (SB3's ``DQN.train`` loss of its adapted learner on query
    transitions) and, for FOMAML, its gradient at θ_i' for every Q-network parameter (frozen ones too).
    """
    learner = run.learner
    samples = _query_samples(meta, run)
    discounts = samples.discounts if samples.discounts is not None else learner.gamma
    q_net, q_net_target = learner.q_net, learner.q_net_target
    params = list(q_net.parameters())
    frozen = [not param.requires_grad for param in params]
    learner.policy.set_training_mode(True)
    try:
        with th.no_grad():
            next_q_values = q_net_target(samples.next_observations).max(dim=1).values.reshape(-1, 1)
            target_q_values = samples.rewards + (1 - samples.dones) * discounts * next_q_values
        for param in params:
            param.requires_grad_(with_gradient)
        current_q_values = th.gather(q_net(samples.observations), dim=1, index=samples.actions.long())
        loss = F.smooth_l1_loss(current_q_values, target_q_values)
        gradients = None
        if with_gradient:
            gradients = [grad.detach() for grad in th.autograd.grad(loss, params)]
    finally:
        for param, was_frozen in zip(params, frozen, strict=True):
            param.requires_grad_(not was_frozen)
        learner.policy.set_training_mode(False)
    return loss.item(), gradients


def _query_samples(meta: MetaLearner, run: TaskRun) -> ReplayBufferSamples | DictReplayBufferSamples:
    learner = run.learner
    vec_normalize = learner._vec_normalize_env
    n_query = len(run.positions)
    if run.query_buffer is not None:  # HER samples (and relabels) its own episodes: a minibatch as its training takes
        batch_size = meta.query_batch_size or learner.batch_size
        return run.query_buffer.sample(batch_size, env=vec_normalize)  # type: ignore[return-value]
    buffer = learner.replay_buffer
    assert buffer is not None
    if len(set(run.positions)) != n_query:
        raise ValueError(f"buffer_size={meta.buffer_size} must hold the {n_query} transitions of the query phase of a task")
    chosen = run.positions
    if meta.query_batch_size is not None:
        chosen = [run.positions[i] for i in run.rng.integers(0, n_query, size=meta.query_batch_size)]
    parts = []
    for env_index in sorted({env_index for _, env_index in chosen}):
        view = buffer if buffer.n_envs == 1 else _env_view(buffer, env_index)
        rows = np.array([position for position, index in chosen if index == env_index], dtype=np.int64)
        parts.append(view._get_samples(rows, env=vec_normalize))
    return _concatenate(parts)


def _env_view(buffer: ReplayBuffer, env_index: int) -> ReplayBuffer:
    """A view of one env's column of a buffer of several envs: a buffer of one env over the same arrays."""
    view = copy.copy(buffer)
    shape = (buffer.buffer_size, buffer.n_envs)
    for name, value in vars(buffer).items():
        if isinstance(value, np.ndarray) and value.shape[:2] == shape:
            setattr(view, name, value[:, env_index : env_index + 1])
        elif (
            isinstance(value, dict)
            and value
            and all(isinstance(v, np.ndarray) and v.shape[:2] == shape for v in value.values())
        ):
            setattr(view, name, {key: v[:, env_index : env_index + 1] for key, v in value.items()})
    view.n_envs = 1
    return view


def _concatenate(parts: list[Any]) -> Any:
    if len(parts) == 1:
        return parts[0]

    def join(values: list[Any]) -> Any:
        if values[0] is None:
            return None
        if isinstance(values[0], dict):
            return {key: th.cat([value[key] for value in values]) for key in values[0]}
        return th.cat(values)

    return type(parts[0])(*(join([part[i] for part in parts]) for i in range(len(parts[0]))))


def base_dummy_vec_env(env: VecEnv) -> DummyVecEnv | None:
    """The ``DummyVecEnv`` under a chain of ``VecEnv`` wrappers, or None (a ``SubprocVecEnv``, say)."""
    while isinstance(env, VecEnvWrapper):
        env = env.venv
    return env if isinstance(env, DummyVecEnv) else None
