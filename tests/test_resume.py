"""Resume checkpoints: an interrupted run, resumed, ends with the weights of the uninterrupted run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from sb3_maml import MetaDQN, ResumeCheckpointCallback, load_resume_checkpoint, save_resume_checkpoint
from tests.test_metadqn import assert_same_state, state_of
from tests.toy_envs import ChainGoalEnv

META = dict(
    meta_batch_size=2,
    support_episodes=2,
    query_episodes=1,
    learning_starts=4,
    batch_size=8,
    train_freq=1,
    target_update_interval=4,
    exploration_fraction=0.5,
    learning_rate=1e-2,
    inner_learning_rate=1e-2,
    policy_kwargs=dict(net_arch=[16]),
    seed=3,
)
DQN_SETTINGS = dict(
    learning_starts=10, batch_size=8, train_freq=1, target_update_interval=7, exploration_fraction=0.5,
    learning_rate=1e-2, policy_kwargs=dict(net_arch=[16]), seed=5,
)  # fmt: skip


class Crash(BaseCallback):
    """Raises at environment step ``at``, as a lost machine would end the run there."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.at:
            raise KeyboardInterrupt
        return True


def _env() -> ChainGoalEnv:
    return ChainGoalEnv(terminate_at_goal=True)


def _interrupted_then_resumed(make: Any, total: int, crash_at: int, save_freq: int, path: Path) -> DQN:
    model = make()
    with pytest.raises(KeyboardInterrupt):
        model.learn(total, callback=CallbackList([ResumeCheckpointCallback(save_freq, path), Crash(crash_at)]))
    resumed, extra = load_resume_checkpoint(path, _env(), type(model))
    assert extra == {}
    assert 0 < resumed.num_timesteps < crash_at
    resumed.learn(total - resumed.num_timesteps, reset_num_timesteps=False)
    return resumed


def _assert_same_run(a: DQN, b: DQN) -> None:
    assert a.num_timesteps == b.num_timesteps
    assert a._n_updates == b._n_updates
    assert a.exploration_rate == b.exploration_rate
    assert_same_state(state_of(a.q_net), state_of(b.q_net))
    assert_same_state(state_of(a.q_net_target), state_of(b.q_net_target))
    for x, y in zip(a.q_net.parameters(), b.q_net.parameters(), strict=True):
        x_state, y_state = a.policy.optimizer.state.get(x, {}), b.policy.optimizer.state.get(y, {})
        assert x_state.keys() == y_state.keys()
        for name in x_state:
            assert th.equal(x_state[name], y_state[name]), name


@pytest.mark.parametrize(
    "settings",
    [
        dict(inner_loop="adaptation"),
        dict(inner_loop="paper", inner_optimizer="adam"),
        dict(inner_loop="adaptation", warm_start_timesteps=40, meta_gradient_steps=2, query_batch_size=8),
    ],
    ids=["adaptation", "paper", "warm-start"],
)
def test_a_resumed_meta_training_ends_as_the_uninterrupted_one(tmp_path: Path, settings: dict) -> None:
    def make() -> MetaDQN:
        return MetaDQN("MlpPolicy", _env(), **META, **settings)

    total = 8 * 15 + settings.get("warm_start_timesteps", 0)  # about 8 meta-epochs of at most 15 steps
    reference = make().learn(total)
    resumed = _interrupted_then_resumed(make, total, crash_at=total - 20, save_freq=2, path=tmp_path / "run.pt")
    assert isinstance(resumed, MetaDQN)
    assert resumed._meta_epochs == reference._meta_epochs
    _assert_same_run(resumed, reference)
    assert resumed.task_buffers.keys() == reference.task_buffers.keys()
    for key, buffer in reference.task_buffers.items():
        assert buffer.pos == resumed.task_buffers[key].pos
        assert (buffer.observations == resumed.task_buffers[key].observations).all()


def test_a_resumed_dqn_ends_as_the_uninterrupted_one(tmp_path: Path) -> None:
    def make() -> DQN:
        return DQN("MlpPolicy", _env(), **DQN_SETTINGS)

    reference = make().learn(150)
    resumed = _interrupted_then_resumed(make, 150, crash_at=120, save_freq=30, path=tmp_path / "run.pt")
    _assert_same_run(resumed, reference)
    assert resumed.replay_buffer is not None and reference.replay_buffer is not None
    assert resumed.replay_buffer.pos == reference.replay_buffer.pos
    assert (resumed.replay_buffer.actions == reference.replay_buffer.actions).all()


def test_the_checkpoint_keeps_extra_and_is_replaced_atomically(tmp_path: Path) -> None:
    model = MetaDQN("MlpPolicy", _env(), **META)
    path = tmp_path / "run.pt"
    calls = []

    def extra() -> dict:
        calls.append(model._meta_epochs)
        return {"epoch": model._meta_epochs, "rows": [1.5, 2.5]}

    model.learn(6 * 15, callback=ResumeCheckpointCallback(2, path, extra=extra))
    assert calls and all(epoch % 2 == 0 for epoch in calls)
    assert not (tmp_path / "run.pt.tmp").exists()
    _, saved = load_resume_checkpoint(path, _env())
    assert saved == {"epoch": calls[-1], "rows": [1.5, 2.5]}


def test_bad_checkpoints_name_their_path(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"garbage\.pt.*not a readable resume checkpoint"):
        load_resume_checkpoint(garbage, _env())
    other = tmp_path / "other.pt"
    th.save({"format": "something else"}, other)
    with pytest.raises(ValueError, match=r"other\.pt.*not a readable"):
        load_resume_checkpoint(other, _env())
    dqn = DQN("MlpPolicy", _env(), **DQN_SETTINGS)
    dqn.learn(20)
    path = tmp_path / "dqn.pt"
    save_resume_checkpoint(dqn, path)
    with pytest.raises(ValueError, match=r"dqn\.pt.*holds a DQN checkpoint, but a MetaDQN run"):
        load_resume_checkpoint(path, _env(), MetaDQN)
    with pytest.raises(ValueError, match=r"dqn\.pt.*another env"):
        load_resume_checkpoint(path, _OtherEnv())
    with pytest.raises(ValueError, match="save_freq must be an integer >= 1, got 0"):
        ResumeCheckpointCallback(0, path)


class _OtherEnv(ChainGoalEnv):
    def __init__(self) -> None:
        super().__init__(terminate_at_goal=True)
        self.extra_attribute = 1
