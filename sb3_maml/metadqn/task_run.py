"""
One task's run in a meta-epoch of ``inner_loop="adaptation"``: the definition that both of its
implementations compute, the general path (``general_loop``: SB3's own code, one task after another,
for every configuration SB3's ``DQN`` takes) and the lockstep lanes (``adaptation_loop``: every task
of the meta-batch at once, for the learners ``sb3_maml.common.batched_dqn.lane_incompatibility``
allows). Both call the functions of this module for everything but the forward pass and the loss.

Task ``i`` of a meta-epoch has a seed ``s_i`` from the model's own stream and a random stream
``rng_i = numpy.random.default_rng(s_i)``. Its run:

1. Learner: ``learner_i = make_adaptation_model(env_i, initialization="meta", seed=s_i)``, a plain SB3
   ``DQN`` from θ whose settings all come from ``adaptation_kwargs()`` (``adapt_kwargs`` included):
   network, optimizer, learning rate, ``gamma``, ``n_steps``, ``learning_starts``, exploration and
   target updates. ``env_i`` is the env with task ``i`` set (``set_task``) on every env of it.
2. Support: ``learner_i`` learns ``support_episodes`` episodes, counted over every env, as ``adapt``
   does (``sb3_maml.learn_episodes``).
3. Query: ``query_episodes`` more episodes, counted over every env, from where the support left the
   envs (``query_phase``). At each step every env acts uniformly (``rng_i.integers``) while the
   learner's step count (its ``num_timesteps``, the query's steps included) is below its
   ``learning_starts``, as ``DQN._sample_action`` warms up; after, each env acts uniformly with
   probability ε (the learner's ε at the end of its support; the coin is ``rng_i.random()``) and
   greedily under ``learner_i``'s Q-network otherwise. Each step is stored as ``learner_i``'s
   ``_store_transition`` stores it (original observations and rewards under ``VecNormalize``,
   terminal observations, time-outs), in a query buffer of its own (``QueryTransitions``): the
   learner's buffer class and arguments, sized to hold every query transition, so that ``buffer_size``
   bounds the support's buffer only. Under ``VecNormalize`` the statistics as they stand at the end of
   the task's query normalise its query loss, whatever the later tasks of the meta-batch do to them.
4. Query loss ``L_i(θ_i')``: ``learner_i``'s own training loss (``learner_i.train``'s; for SB3's
   ``DQN`` the Huber loss of TD targets from its target network, with n-step discounts where its
   buffer gives them) on the query transitions (``query_samples``): all of them in the order stored,
   or ``query_batch_size`` of them drawn from ``rng_i`` afresh for each meta-gradient step; for
   FOMAML with its gradient at θ_i' for every Q-network parameter (frozen ones too).

At every env step of either phase the callback gets the same locals on both paths (``phase_locals``).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

if TYPE_CHECKING:
    from sb3_maml.metadqn.helpers import MetaLearner, _PhaseStats

PHASES = ("warm_start", "support", "query")
# The inner learners' own logging off: SB3 would give each its own TensorBoard run (``DQN_<n>``) and
# print its device, per task and meta-epoch.
QUIET: dict[str, Any] = dict(tensorboard_log=None, verbose=0)
# ``query_loss(with_gradient=...) -> (loss, gradients or None)`` of one task.
QueryLoss = Callable[..., tuple[float, "list[th.Tensor] | None"]]


@dataclass
class EpochRun:
    """What the inner loop of a meta-epoch hands to the meta-update (step 5)."""

    query_losses: list[QueryLoss]
    adapted: list[list[th.Tensor]]  # θ_i' of every task, for Reptile
    buffers_from: list[th.nn.Module] | None = None  # the adapted networks whose buffers θ's take the mean of
    exploration_rate: float | None = None  # the ε to log for the epoch


def phase_locals(
    actions: np.ndarray,
    new_obs: Any,
    rewards: np.ndarray,
    dones: np.ndarray,
    infos: list[dict[str, Any]],
    phase: str,
    task_index: int | None,
    learner: DQN | None,
) -> dict[str, Any]:
    """
    The callback's locals at one env step of a meta-epoch, the same on every path: SB3's rollout names
    of ``DQN.collect_rollouts`` (``actions``, ``new_obs``, ``rewards``, ``dones``, ``infos``, arrays
    over the envs the task runs on), the ``phase`` (``"warm_start"``, ``"support"`` or ``"query"``),
    the ``task_index`` in the meta-batch (None in the warm start) and the task's ``learner`` (the
    adaptation ``DQN``; None in the paper's loop, whose task networks are stacked lanes).
    """
    return dict(
        actions=actions,
        new_obs=new_obs,
        rewards=rewards,
        dones=dones,
        infos=infos,
        phase=phase,
        task_index=task_index,
        learner=learner,
    )


def count_step(
    meta: MetaLearner,
    infos: list[dict[str, Any]],
    dones: np.ndarray,
    finished_returns: Sequence[float],
    stats: _PhaseStats | None,
    callback: BaseCallback,
    step_locals: dict[str, Any],
) -> bool:
    """
    Count one env step (of every env of a ``VecEnv``) of a meta-epoch's phase, on any path: in
    ``num_timesteps`` (one per env), the phase statistics (the ``finished_returns`` of the episodes
    that ended at this step), the episode count and SB3's info buffer; then the callback's ``on_step``
    with ``step_locals`` (``phase_locals``).

    :return: ``False`` where the callback stops training
    """
    meta.num_timesteps += len(dones)
    if stats is not None:
        for info in infos:
            stats.add_step(info)
        for episode_return in finished_returns:
            stats.add_episode(episode_return)
    meta._episode_num += int(np.sum(dones))
    meta._update_info_buffer(infos, dones)
    callback.update_locals(step_locals)
    return callback.on_step()


class EpisodeReturns:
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


def check_task_kept(env: VecEnv, task: Any) -> None:
    """``helpers._check_tasks_kept`` for every env of a ``VecEnv``."""
    from sb3_maml.metadqn.helpers import _check_tasks_kept

    _check_tasks_kept(env.env_method("get_task"), task)


class QueryTransitions:
    """
    The query transitions of one task (step 3 of the module docstring): what ``_store_transition`` hands
    to a replay buffer's ``add``, kept in order, and replayed into a buffer of the learner's class and
    arguments that holds them all (``buffer``). ``finish`` fixes the ``VecNormalize`` statistics the
    task's query loss normalises with.
    """

    def __init__(self, learner: DQN) -> None:
        self.learner = learner
        self.n_envs = learner.n_envs
        self._adds: list[tuple[tuple[Any, ...], dict[str, Any]]] = []
        self._buffer: ReplayBuffer | None = None
        self.normalization: VecNormalize | None = None

    def add(self, *args: Any, **kwargs: Any) -> None:
        """``ReplayBuffer.add``'s arguments, copied as a buffer's ``add`` would copy them (arrays, and the infos' dicts)."""
        self._adds.append((tuple(_copied(arg) for arg in args), {key: _copied(value) for key, value in kwargs.items()}))

    def __len__(self) -> int:
        """The number of transitions: one per env per step."""
        return len(self._adds) * self.n_envs

    def finish(self) -> None:
        """The query is over: a copy of the learner's ``VecNormalize`` statistics as they stand now."""
        self.normalization = frozen_normalization(self.learner._vec_normalize_env)

    @property
    def positions(self) -> list[tuple[int, int]]:
        """(row, env index) of every transition, in the order stored."""
        return [(row, index) for row in range(len(self._adds)) for index in range(self.n_envs)]

    def buffer(self) -> ReplayBuffer:
        """A buffer of the learner's class and arguments holding the query transitions, in rows 0, 1, ..."""
        if self._buffer is None:
            learner = self.learner
            template = learner.replay_buffer
            assert template is not None
            kwargs = dict(learner.replay_buffer_kwargs)
            if isinstance(template, HerReplayBuffer):
                kwargs["env"] = learner.env
            # One row more than the steps: a memory-optimised buffer keeps the last next observation in it.
            buffer = type(template)(
                (len(self._adds) + 1) * self.n_envs,
                learner.observation_space,
                learner.action_space,
                device=learner.device,
                n_envs=self.n_envs,
                optimize_memory_usage=learner.optimize_memory_usage,
                **kwargs,
            )
            for args, add_kwargs in self._adds:
                buffer.add(*args, **add_kwargs)
            self._buffer = buffer
        return self._buffer


def _copied(value: Any) -> Any:
    """A copy of an argument of ``ReplayBuffer.add``: arrays and dicts of arrays copied, each info dict copied (shallow)."""
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, dict):
        return {key: _copied(item) for key, item in value.items()}
    if isinstance(value, list):
        return [dict(item) if isinstance(item, dict) else copy.copy(item) for item in value]
    return copy.copy(value)


def frozen_normalization(vec_normalize: VecNormalize | None) -> VecNormalize | None:
    """A shallow copy of ``vec_normalize`` with copies of its running statistics: it normalises as it does now."""
    if vec_normalize is None:
        return None
    frozen = copy.copy(vec_normalize)
    frozen.obs_rms = copy.deepcopy(vec_normalize.obs_rms)
    frozen.ret_rms = copy.deepcopy(vec_normalize.ret_rms)
    return frozen


# ``greedy(ks) -> {k: actions}``: the greedy action of every env of each learner ``k`` of ``ks`` at its ``_last_obs``.
Greedy = Callable[[list[int]], dict[int, np.ndarray]]


def query_phase(
    meta: MetaLearner,
    learners: Sequence[DQN],
    rngs: Sequence[np.random.Generator],
    task_indices: Sequence[int],
    greedy: Greedy,
    callback: BaseCallback,
    stats: _PhaseStats,
) -> list[QueryTransitions] | None:
    """
    Step 3 for the ``learners`` in lockstep (one learner on the general path, the meta-batch on the
    lanes), each on its own env from where its support left it (its ``_last_obs``): at each lockstep
    step, each learner's uniform draws from its own stream, one ``greedy`` call for the learners with
    an env that acts greedily, then each learner's env step, stored and counted.

    :return: each learner's ``QueryTransitions``, or None when the callback stopped training
    """
    queries = [QueryTransitions(learner) for learner in learners]
    envs = [learner.get_env() for learner in learners]
    steps = [learner.num_timesteps for learner in learners]
    episodes = np.zeros(len(learners), dtype=np.int64)
    returns = [EpisodeReturns() for _ in learners]
    n_actions = int(meta.action_space.n)  # type: ignore[attr-defined]
    while (episodes < meta.query_episodes).any():
        active = [int(k) for k in np.flatnonzero(episodes < meta.query_episodes)]
        actions: dict[int, np.ndarray] = {}
        for k in active:
            env, learner, rng = envs[k], learners[k], rngs[k]
            assert env is not None
            actions[k] = np.full(env.num_envs, -1, dtype=np.int64)
            warming_up = steps[k] < learner.learning_starts
            for index in range(env.num_envs):
                if warming_up or rng.random() < learner.exploration_rate:
                    actions[k][index] = rng.integers(n_actions)
        greedy_learners = [k for k in active if (actions[k] < 0).any()]
        if greedy_learners:
            for k, best in greedy(greedy_learners).items():
                acting = actions[k] < 0
                actions[k][acting] = np.asarray(best).reshape(-1)[acting]
        for k in active:
            env, learner = envs[k], learners[k]
            assert env is not None
            new_obs, rewards, dones, infos = env.step(actions[k])
            steps[k] += env.num_envs
            learner._store_transition(queries[k], actions[k], new_obs, rewards, dones, infos)  # type: ignore[arg-type]
            finished = returns[k].step(learner, rewards, dones, infos)
            episodes[k] += int(np.sum(dones))
            step_locals = phase_locals(actions[k], new_obs, rewards, dones, infos, "query", int(task_indices[k]), learner)
            if not count_step(meta, infos, dones, finished, stats, callback, step_locals):
                return None
    for query in queries:
        query.finish()
    return queries


def query_samples(
    meta: MetaLearner, query: QueryTransitions, rng: np.random.Generator
) -> ReplayBufferSamples | DictReplayBufferSamples:
    """
    The samples of step 4: every query transition in the order stored, or ``query_batch_size`` of them
    drawn from ``rng``; with a ``HerReplayBuffer``, a minibatch of ``query_batch_size`` (else the
    learner's ``batch_size``) as HER's ``sample`` draws and relabels it.
    """
    buffer = query.buffer()
    normalization = query.normalization
    if isinstance(buffer, HerReplayBuffer):
        return buffer.sample(meta.query_batch_size or query.learner.batch_size, env=normalization)  # type: ignore[return-value]
    chosen = query.positions
    if meta.query_batch_size is not None:
        chosen = [chosen[i] for i in rng.integers(0, len(chosen), size=meta.query_batch_size)]
    parts = []
    for env_index in sorted({env_index for _, env_index in chosen}):
        view = buffer if buffer.n_envs == 1 else _env_view(buffer, env_index)
        rows = np.array([row for row, index in chosen if index == env_index], dtype=np.int64)
        parts.append(view._get_samples(rows, env=normalization))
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


class _FixedSamples:
    """Stands in for a learner's replay buffer during ``learner_loss``: every ``sample`` gives the query samples."""

    def __init__(self, samples: Any) -> None:
        self.samples = samples

    def sample(self, batch_size: int, env: Any = None) -> Any:
        return self.samples


class _GradientReader(th.optim.Optimizer):
    """Stands in for a learner's optimizer during ``learner_loss``: ``step`` reads the gradients instead of applying them."""

    def __init__(self, params: list[th.nn.Parameter], lr: float) -> None:
        super().__init__(params, dict(lr=lr))
        self.params = params
        self.gradients: list[th.Tensor] | None = None

    def step(self, closure: Any = None) -> None:  # type: ignore[override]
        self.gradients = [th.zeros_like(param) if param.grad is None else param.grad.detach().clone() for param in self.params]


def learner_loss(learner: DQN, samples: Any, with_gradient: bool) -> tuple[float, list[th.Tensor] | None]:
    """
    Step 4 on the general path: the loss ``learner.train`` computes on ``samples``, and its gradient at the
    learner's weights for every Q-network parameter (frozen ones too), by running one ``train`` step on them
    with the learner's replay buffer, optimizer and gradient clipping replaced: the buffer gives ``samples``,
    the optimizer reads the gradients instead of applying them, and clipping is off (the meta-update clips
    the mean). A ``DQN`` subclass's ``train`` (another loss, double DQN) is honoured as it is. The learner
    is left as it was: weights, optimizer, buffer, update count and training mode.
    """
    params = list(learner.q_net.parameters())
    frozen = [not param.requires_grad for param in params]
    saved = (learner.replay_buffer, learner.policy.optimizer, learner.max_grad_norm, learner._n_updates)
    reader = _GradientReader(params, lr=float(saved[1].param_groups[0]["lr"]))
    learner.logger.name_to_value.pop("train/loss", None)
    try:
        for param in params:
            param.requires_grad_(True)
        learner.replay_buffer = _FixedSamples(samples)  # type: ignore[assignment]
        learner.policy.optimizer = reader
        learner.max_grad_norm = math.inf
        learner.train(gradient_steps=1, batch_size=len(samples.rewards))
    finally:
        learner.replay_buffer, learner.policy.optimizer, learner.max_grad_norm, learner._n_updates = saved
        for param, was_frozen in zip(params, frozen, strict=True):
            param.requires_grad_(not was_frozen)
            param.grad = None
        learner.policy.set_training_mode(False)
    if "train/loss" not in learner.logger.name_to_value:
        raise ValueError(
            f"the adaptation learner's train ({type(learner).__name__}.train) must record its loss as 'train/loss' "
            f"in its logger, as SB3's DQN.train does, so that the query loss is its own training loss"
        )
    loss = float(learner.logger.name_to_value["train/loss"])
    return loss, reader.gradients if with_gradient else None
