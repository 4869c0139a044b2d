"""
The paper's inner loop (``inner_loop="paper"``, algorithm 3 as written) and the lockstep lanes that
run it: the support phase takes inner TD steps ``θ_i <- θ_i - α ∇L_i(θ_i)`` on task buffers that
persist across meta-epochs, under the meta-epoch's ε of one global exploration schedule, with the
warm-up (``learning_starts``) on a task's first visit only. ``run_lanes`` also runs its query
episodes (``adapt=False``: no inner steps); the adaptation loop's query is ``task_run.query_phase``.

The paper's loop runs on these lanes only (``MetaDQN`` refuses, by name, a model they cannot run
exactly). The functions take the ``MetaDQN`` as ``meta``, typed by what they use of it (``MetaLearner``).
"""

from __future__ import annotations

from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

from sb3_maml.common.adaptation import head_parameter_names
from sb3_maml.common.lanes import StackedBatch, buffer_add, gather_batch, td_losses
from sb3_maml.metadqn.helpers import MetaLearner, _check_lane_task, _Lane, _PhaseStats, _task_key
from sb3_maml.metadqn.task_run import EpochRun, QueryLoss, count_step, phase_locals

if TYPE_CHECKING:
    from sb3_maml.metadqn.helpers import _EpochStats


def paper_meta_epoch(
    meta: MetaLearner, tasks: list[Any], seeds: list[int], callback: BaseCallback, stats: _EpochStats
) -> EpochRun | None:
    """
    Steps 2 to 4 of the paper's algorithm 3 on the lanes: all tasks at once (``batch_tasks=True``) or one
    after another, each from θ with a fresh inner optimizer state, support with inner steps, then query.

    :return: the query losses and adapted weights for the meta-update, or None when the callback stopped training
    """
    from sb3_maml.metadqn.adaptation_loop import lane_env

    n_tasks = len(tasks)
    groups = [list(range(n_tasks))] if meta.batch_tasks else [[k] for k in range(n_tasks)]
    query_losses: list[QueryLoss] = []
    adapted_weights: list[list[th.Tensor]] = []
    for group in groups:
        lanes = [start_lane(meta, lane_env(meta, slot), tasks[k], int(seeds[k]), k) for slot, k in enumerate(group)]
        # Step 2: every task network and its target start from θ; a fresh inner optimizer state.
        meta.task_q_nets.load_(meta.q_net)
        meta.task_q_nets_target.load_(meta.q_net)
        meta.lane_optimizer.reset()
        if not run_lanes(meta, lanes, meta.support_episodes, callback, stats.support, adapt=True):
            return None
        # Step 4.
        if not run_lanes(meta, lanes, meta.query_episodes, callback, stats.query, adapt=False):
            return None
        for slot, lane in enumerate(lanes):
            adapted = [param[slot].detach().clone() for param in meta.task_q_nets.params]
            query_losses.append(partial(query_loss, meta, lane, adapted))
            adapted_weights.append(adapted)
    return EpochRun(query_losses=query_losses, adapted=adapted_weights)


def start_lane(meta: MetaLearner, env: Any, task: Any, seed: int, task_index: int) -> _Lane:
    """
    Set ``task`` in the lane's ``env`` and reset it with a seed of the task's own stream; the lane writes
    into the task's buffer that persists across meta-epochs.
    """
    env.get_wrapper_attr("set_task")(task)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
    lane = _Lane(
        env=env, buffer=task_buffer(meta, task), rng=rng, obs=obs, task=task, task_key=_task_key(task), task_index=task_index
    )
    _check_lane_task(lane)
    return lane


def query_batch(meta: MetaLearner, lane: _Lane) -> StackedBatch:
    """
    The lane's query transitions (or a minibatch of ``query_batch_size`` of them). The paper's loop keeps
    them in the task's buffer, which must hold them all at once.
    """
    positions = np.asarray(lane.positions, dtype=np.int64)
    if len(set(lane.positions)) != len(positions):
        raise ValueError(
            f"buffer_size={meta.buffer_size} must hold the {len(positions)} transitions of the query phase of a task: "
            f"inner_loop='paper' keeps them in the task's replay buffer (algorithm 3), and its query loss is taken on them"
        )
    if meta.query_batch_size is not None:
        positions = positions[lane.rng.integers(0, len(positions), size=meta.query_batch_size)]
    return gather_batch([lane.buffer], [positions], meta.device)


def query_loss(
    meta: MetaLearner, lane: _Lane, adapted: list[th.Tensor], with_gradient: bool
) -> tuple[float, list[th.Tensor] | None]:
    """
    Query loss ``L_i(θ_i')`` with TD targets from θ_i' itself (eq. ``loss_each_task``) and, for FOMAML,
    its gradient at θ_i'.
    """
    params = [param.unsqueeze(0).clone().requires_grad_(with_gradient) for param in adapted]
    batch = query_batch(meta, lane)
    loss = td_losses(meta.task_q_nets, None, batch, meta.gamma, params=params).sum()
    if not with_gradient:
        return loss.item(), None
    gradients = th.autograd.grad(loss, params)
    return loss.item(), [grad.squeeze(0).detach() for grad in gradients]


def task_buffer(meta: MetaLearner, task: Any) -> ReplayBuffer:
    """The replay buffer of ``task`` that persists across meta-epochs (made on the task's first visit)."""
    key = _task_key(task)
    buffer = meta.task_buffers.get(key)
    if buffer is None:
        buffer = ReplayBuffer(
            meta.buffer_size,
            meta.observation_space,
            meta.action_space,
            device=meta.device,
            n_envs=1,
            optimize_memory_usage=meta.optimize_memory_usage,
            **meta.replay_buffer_kwargs,
        )
        meta.task_buffers[key] = buffer
    return buffer


def run_lanes(
    meta: MetaLearner,
    lanes: list[_Lane],
    n_episodes: int,
    callback: BaseCallback,
    stats: _PhaseStats,
    adapt: bool,
) -> bool:
    """
    Run ``n_episodes`` episodes in every lane, in lockstep: one batched action selection and one
    env step per active lane, then (if ``adapt``) target updates and one batched TD update of
    every lane that is due (steps 3 and 4).
    """
    train_freq = meta.train_freq
    assert isinstance(train_freq, TrainFreq)
    per_episode = train_freq.unit == TrainFrequencyUnit.EPISODE
    n_lanes = len(lanes)
    active = np.full(n_lanes, n_episodes > 0)
    for lane in lanes:
        lane.start_phase()
    while active.any():
        stepped = active.copy()
        lane_actions = choose_actions(meta, lanes, stepped)
        due = np.zeros(n_lanes, dtype=bool)
        for k in np.flatnonzero(stepped):
            lane = lanes[k]
            action = int(lane_actions[k])
            next_obs, reward, terminated, truncated, info = lane.env.step(action)
            done = terminated or truncated
            timeout = bool(truncated and not terminated)
            position = buffer_add(lane.buffer, lane.obs, next_obs, action, float(reward), done, timeout)
            lane.positions.append(position)
            lane.steps += 1
            lane.steps_since_train += 1
            lane.episode_return += float(reward)
            episode_return = lane.episode_return
            # What SB3's DummyVecEnv adds to the info of a step.
            info["TimeLimit.truncated"] = timeout
            if done:
                info["terminal_observation"] = next_obs
                lane.episodes += 1
                lane.episode_return = 0.0
                lane.obs, _ = lane.env.reset()
                _check_lane_task(lane)
                active[k] = lane.episodes < n_episodes
            else:
                lane.obs = next_obs
            # The callback sees SB3's names and shapes of one env step of DQN.collect_rollouts (new_obs
            # after the automatic reset), as on the other paths.
            dones = np.array([done])
            step_locals = phase_locals(
                np.array([action]),
                lane.obs[np.newaxis],
                np.array([reward], dtype=np.float32),
                dones,
                [info],
                "support" if adapt else "query",
                lane.task_index,
                None,
            )
            finished_returns = [episode_return] if done else []
            if not count_step(meta, [info], dones, finished_returns, stats, callback, step_locals):
                return False
            if adapt:
                episode_due = done and lane.episodes % train_freq.frequency == 0
                due[k] = episode_due if per_episode else lane.steps % train_freq.frequency == 0
        if adapt:
            adapt_lanes(meta, lanes, stepped, due, stats)
    return True


def choose_actions(meta: MetaLearner, lanes: list[_Lane], stepped: np.ndarray) -> np.ndarray:
    """
    ε-greedy actions of the task networks at the meta-epoch's ε (uniform while a task's buffer holds fewer
    than ``learning_starts`` transitions: the warm-up on a task's first visit).
    """
    actions = np.full(len(lanes), -1, dtype=np.int64)
    n_actions = int(meta.action_space.n)  # type: ignore[attr-defined]
    for k in np.flatnonzero(stepped):
        lane = lanes[k]
        if lane.buffer.size() < meta.learning_starts or lane.rng.random() < meta.exploration_rate:
            actions[k] = lane.rng.integers(n_actions)
    greedy = stepped & (actions < 0)
    if greedy.any():
        with th.no_grad():
            obs = th.as_tensor(np.stack([lane.obs for lane in lanes]), device=meta.device).unsqueeze(1)
            best = meta.task_q_nets.forward(obs).argmax(dim=2).squeeze(1).cpu().numpy()
        actions[greedy] = best[greedy]
    return actions


def adapt_lanes(meta: MetaLearner, lanes: list[_Lane], stepped: np.ndarray, due: np.ndarray, stats: _PhaseStats) -> None:
    """Target updates, then the inner TD steps (eq. ``Task_update``) of the lanes that are due."""
    interval = max(meta.target_update_interval, 1)
    targets_due = stepped & np.array([lane.steps % interval == 0 for lane in lanes])
    if targets_due.any():
        meta.task_q_nets_target.copy_from_(meta.task_q_nets, th.as_tensor(targets_due), tau=meta.tau)
    trainable = due & np.array([lane.buffer.size() > meta.learning_starts for lane in lanes])
    if not trainable.any():
        return
    counts = np.array([meta.gradient_steps if meta.gradient_steps >= 0 else lane.steps_since_train for lane in lanes])
    counts[~trainable] = 0
    for gradient_step in range(int(counts.max())):
        mask = counts > gradient_step
        losses = inner_step(meta, lanes, mask)
        stats.losses.extend(losses[mask].tolist())
    for k in np.flatnonzero(trainable):
        lanes[k].steps_since_train = 0


def sample_lanes(meta: MetaLearner, lanes: list[_Lane], mask: np.ndarray) -> StackedBatch:
    """A minibatch from each masked lane's task buffer (placeholder rows for the others)."""
    indices = []
    for lane, selected in zip(lanes, mask, strict=True):
        if selected:
            buffer = lane.buffer
            if buffer.optimize_memory_usage and buffer.full:
                # The slot at ``pos`` holds the next observation of the newest transition, not a transition of its own.
                indices.append(
                    (lane.rng.integers(1, buffer.buffer_size, size=meta.batch_size) + buffer.pos) % buffer.buffer_size
                )
            else:
                indices.append(lane.rng.integers(0, buffer.buffer_size if buffer.full else buffer.pos, size=meta.batch_size))
        else:
            indices.append(np.zeros(meta.batch_size, dtype=np.int64))
    return gather_batch([lane.buffer for lane in lanes], indices, meta.device)


def inner_step(meta: MetaLearner, lanes: list[_Lane], mask: np.ndarray) -> np.ndarray:
    """One TD step on every masked task network at once; returns the per-lane losses."""
    batch = sample_lanes(meta, lanes, mask)
    mask_tensor = th.as_tensor(mask, device=meta.device)
    losses = td_losses(meta.task_q_nets, meta.task_q_nets_target, batch, meta.gamma)
    total = (losses * mask_tensor).sum()
    gradients = list(th.autograd.grad(total, meta.task_q_nets.params))
    if meta.adapt_layers == "head":  # ANIL: the body stays at θ (zero gradients move neither SGD nor fresh Adam)
        head = head_parameter_names(meta.q_net)
        for index, name in enumerate(meta.task_q_nets.names):
            if name not in head:
                gradients[index] = th.zeros_like(gradients[index])
    meta.lane_optimizer.step(gradients, mask_tensor)
    return losses.detach().cpu().numpy()
