"""
MetaDQN, ``adapt``, ``BatchedDQN`` and the evaluation helpers on envs as users build them: directly
(no ``gym.make``, no spec), with no declared episode length, ending their episodes their own way.
"""

from __future__ import annotations

import itertools
import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium.wrappers import TimeLimit
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, StopTrainingOnMaxEpisodes
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_maml import MetaDQN
from sb3_maml.common.adaptation import EpisodeBudget, declared_episode_length, learn_episodes, make_dqn
from sb3_maml.common.batched_dqn import BatchedDQN
from sb3_maml.evaluation import adaptation_curve, batched_adaptation_curves
from tests.toy_envs import ChainGoalEnv

# The DQN settings of every learner here; MetaDQN's add its meta-training ones.
DQN_SETTINGS = dict(
    policy="MlpPolicy",
    learning_starts=4,
    batch_size=8,
    train_freq=1,
    target_update_interval=4,
    exploration_fraction=0.5,
    learning_rate=1e-2,
    buffer_size=500,
    policy_kwargs=dict(net_arch=[16]),
)
SETTINGS = dict(
    {name: value for name, value in DQN_SETTINGS.items() if name != "policy"},
    meta_batch_size=2,
    support_episodes=3,
    query_episodes=1,
    inner_learning_rate=1e-2,
    seed=3,
)


def _undeclared(kind: str) -> gym.Env:
    """A directly built env of one of three kinds, none with a spec."""
    if kind == "time-limit":  # cut by gymnasium's TimeLimit wrapper, applied by hand
        return TimeLimit(ChainGoalEnv(horizon=6, declare_length=False), max_episode_steps=5)
    if kind == "truncates":  # truncates itself after 5 steps, and declares no length
        return ChainGoalEnv(horizon=5, declare_length=False)
    assert kind == "terminates"  # ends at the goal after any number of steps, else truncates at 8
    return ChainGoalEnv(n_cells=5, horizon=8, terminate_at_goal=True, declare_length=False)


KINDS = ["time-limit", "truncates", "terminates"]


class _Episodes(BaseCallback):
    """Counts the episodes of a ``learn`` and the ε at each step."""

    def __init__(self) -> None:
        super().__init__()
        self.episodes = 0
        self.lengths: list[int] = []
        self._steps = 0

    def _on_step(self) -> bool:
        self._steps += 1
        if self.locals["dones"][0]:
            self.episodes += 1
            self.lengths.append(self._steps)
            self._steps = 0
        return True


def test_the_envs_declare_what_they_say() -> None:
    assert _undeclared("truncates").spec is None
    assert declared_episode_length(DummyVecEnv([lambda: _undeclared("time-limit")])) == 5
    assert declared_episode_length(DummyVecEnv([lambda: _undeclared("truncates")])) is None
    assert declared_episode_length(DummyVecEnv([lambda: _undeclared("terminates")])) is None
    assert declared_episode_length(DummyVecEnv([lambda: ChainGoalEnv(horizon=7)])) == 7


@pytest.mark.parametrize("inner_loop", ["adaptation", "paper"])
@pytest.mark.parametrize("kind", KINDS)
def test_metadqn_defaults_learn_and_adapt(kind: str, inner_loop: str, tmp_path) -> None:
    meta = MetaDQN("MlpPolicy", _undeclared(kind), inner_loop=inner_loop, **SETTINGS)
    counter = _Episodes()
    meta.learn(total_timesteps=40, callback=counter)
    # Whole meta-epochs of 2 tasks x (3 + 1) episodes each, however long those episodes were.
    assert meta.num_timesteps >= 40
    assert counter.episodes % 8 == 0 and counter.episodes >= 8
    assert sum(counter.lengths) == meta.num_timesteps

    episodes = _Episodes()
    adapted = meta.adapt(_undeclared(kind), n_episodes=3, callback=episodes)
    assert isinstance(adapted, DQN) and episodes.episodes == 3
    by_steps = meta.adapt(_undeclared(kind), total_timesteps=12)
    assert by_steps.num_timesteps == 12
    batched = meta.adapt_batched([_undeclared(kind), _undeclared(kind)], n_episodes=2, seeds=[0, 1])
    # SB3's own count: learn stops at the last episode's end before it counts that episode.
    assert [model._episode_num for model in batched] == [1, 1]

    # Save, load and go on meta-training.
    meta.save(tmp_path / "meta.zip")
    loaded = MetaDQN.load(tmp_path / "meta.zip", env=_undeclared(kind))
    for name, value in meta.q_net.state_dict().items():
        assert th.equal(loaded.q_net.state_dict()[name], value)
    steps = loaded.num_timesteps
    loaded.learn(total_timesteps=10, reset_num_timesteps=False)
    assert loaded.num_timesteps > steps
    episodes = _Episodes()
    loaded.adapt(_undeclared(kind), n_episodes=2, callback=episodes)
    assert episodes.episodes == 2


@pytest.mark.parametrize("kind", KINDS)
def test_the_evaluation_helpers_run(kind: str) -> None:
    model = make_dqn(_undeclared(kind), {**DQN_SETTINGS, "seed": 0})
    curve = adaptation_curve(model, _undeclared(kind), n_episodes=4, eval_every=2, eval_episodes=2, eval_seed=0)
    assert list(curve["episode"]) == [0, 2, 4]
    models = [make_dqn(_undeclared(kind), {**DQN_SETTINGS, "seed": seed}) for seed in (0, 1)]
    curves = batched_adaptation_curves(models, [_undeclared(kind) for _ in models], 4, 2, 2, 0)
    assert [list(frame["episode"]) for frame in curves] == [[0, 2, 4], [0, 2, 4]]


def test_the_episode_budget_by_hand() -> None:
    declared = EpisodeBudget(4, episode_length=10)
    assert declared.steps == 40 and declared.progress_remaining() == 1.0
    for _ in range(3):
        declared.step(False)
    assert declared.elapsed() == (3, 40)
    declared.step(True)  # an episode that ended early (4 of 10 steps) counts as a whole one
    assert declared.elapsed() == (10, 40)
    assert declared.progress_remaining() == 0.75
    undeclared = EpisodeBudget(4, episode_length=None)
    assert undeclared.steps == EpisodeBudget.UNBOUNDED_STEPS
    undeclared.step(False)
    assert undeclared.progress_remaining() == 1.0  # nothing is known of the first episode's length
    undeclared.step(True)  # length 2
    for _ in range(3):
        undeclared.step(False)
    undeclared.step(True)  # length 4: the mean length is now 3
    undeclared.step(False)
    assert undeclared.elapsed() == (2 * 3 + 1, 4 * 3)
    for _ in range(5):  # past the mean length, the current episode counts as one whole episode at most
        undeclared.step(False)
    assert undeclared.elapsed() == (3 * 3, 4 * 3)


@pytest.mark.parametrize("kind", ["truncates", "terminates"])
def test_exploration_follows_the_episodes(kind: str) -> None:
    """ε falls to its final value over the first half of the 6 episodes, whatever their length."""
    model = make_dqn(_undeclared(kind), {**DQN_SETTINGS, "seed": 0, "exploration_final_eps": 0.1})
    rates: list[tuple[int, float]] = []

    class Record(BaseCallback):
        def _on_step(self) -> bool:
            rates.append((self.model._episode_num, self.model.exploration_rate))
            return True

    counter = _Episodes()
    learn_episodes(model, n_episodes=6, callback=CallbackList([Record(), counter]))
    assert counter.episodes == 6
    rates = rates[1:]  # the first step's callback sees SB3's ε before any schedule (0)
    # Nothing is known of the first episode's length until it ends: ε stays at its start value.
    assert all(rate == 1.0 for episode, rate in rates if episode == 0)
    by_episode = {episode: rate for episode, rate in rates}
    assert by_episode[4] == pytest.approx(0.1) and by_episode[5] == pytest.approx(0.1)
    assert all(b <= a + 1e-12 for (_, a), (_, b) in itertools.pairwise(rates))
    assert math.isclose(model.exploration_rate, 0.1)


def test_fixed_length_episodes_keep_sb3s_step_schedule() -> None:
    """
    On an env whose episodes all last their declared T, a budget of K episodes is SB3's learn(K * T) stopped after
    K episodes, bit for bit.
    """
    by_episodes = learn_episodes(make_dqn(ChainGoalEnv(horizon=5), {**DQN_SETTINGS, "seed": 4}), n_episodes=6)
    stop = StopTrainingOnMaxEpisodes(max_episodes=6)
    by_steps = make_dqn(ChainGoalEnv(horizon=5), {**DQN_SETTINGS, "seed": 4}).learn(30, callback=stop)
    assert by_episodes.exploration_rate == by_steps.exploration_rate
    for name, value in by_steps.q_net.state_dict().items():
        assert th.equal(by_episodes.q_net.state_dict()[name], value)


@pytest.mark.parametrize("kind", ["truncates", "terminates"])
def test_batched_learners_follow_the_lone_episode_schedule(kind: str) -> None:
    lone = learn_episodes(make_dqn(_undeclared(kind), {**DQN_SETTINGS, "seed": 2}), n_episodes=5)
    batched = BatchedDQN([make_dqn(_undeclared(kind), {**DQN_SETTINGS, "seed": 2})]).learn(n_episodes=5)[0]
    assert batched.num_timesteps == lone.num_timesteps
    assert batched.exploration_rate == pytest.approx(lone.exploration_rate)
    for name, value in lone.q_net.state_dict().items():
        np.testing.assert_allclose(batched.q_net.state_dict()[name].numpy(), value.numpy(), atol=1e-6)


def test_an_episode_budget_refuses_to_go_on() -> None:
    learner = BatchedDQN([make_dqn(_undeclared("truncates"), {**DQN_SETTINGS, "seed": 0})])
    with pytest.raises(ValueError, match="reset_num_timesteps must be True"):
        learner.learn(n_episodes=2, reset_num_timesteps=False)
