"""
MetaDQN, ``adapt_batched``, ``BatchedDQN`` and the episode budget wherever SB3's DQN runs: the general
inner loop (lone SB3 learners on the user's own env) for what the lockstep lanes cannot compute
exactly, the lanes as a fast path with the same results, and the cases a review found computed wrongly.
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN, HerReplayBuffer
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecFrameStack, VecNormalize
from stable_baselines3.dqn.policies import DQNPolicy, QNetwork

import sb3_maml.metadqn.metadqn as metadqn_module
from sb3_maml import MetaDQN
from sb3_maml.common.adaptation import learn_episodes, make_dqn
from sb3_maml.common.batched_dqn import BatchedDQN, lane_incompatibility
from tests.test_any_env import _undeclared
from tests.toy_envs import ChainGoalEnv
from uav_aoi_env import UavAoIEnv

TINY: dict[str, Any] = dict(
    learning_starts=4,
    batch_size=8,
    train_freq=1,
    target_update_interval=4,
    exploration_fraction=0.5,
    learning_rate=1e-2,
    buffer_size=500,
    policy_kwargs=dict(net_arch=[16]),
    meta_batch_size=2,
    support_episodes=2,
    query_episodes=1,
    inner_learning_rate=1e-2,
    seed=3,
)
DQN_TINY = {
    k: v for k, v in TINY.items() if k not in ("meta_batch_size", "support_episodes", "query_episodes", "inner_learning_rate")
}


class GoalGrid(gym.Env):
    """
    A 3 x 3 grid whose goal cell is the task, seen through any observation space: ``"discrete"`` (the
    cell index, FrozenLake style), ``"multidiscrete"`` (row, column), ``"multibinary"`` (one-hot cell),
    ``"dict"`` (the cell one-hot and the step count), ``"image"`` (a uint8 image, channel-last) or
    ``"goal"`` (a goal-conditioned Dict for HER). Truncated after 6 steps.
    """

    def __init__(self, kind: str = "discrete") -> None:
        super().__init__()
        self.kind = kind
        self.action_space = spaces.Discrete(5)
        self.observation_space = {
            "discrete": spaces.Discrete(9),
            "multidiscrete": spaces.MultiDiscrete([3, 3]),
            "multibinary": spaces.MultiBinary(9),
            "dict": spaces.Dict({"cell": spaces.MultiBinary(9), "t": spaces.Box(0.0, 1.0, (1,), np.float32)}),
            "image": spaces.Box(0, 255, (36, 36, 1), np.uint8),
            "goal": spaces.Dict(
                {name: spaces.Box(0.0, 2.0, (2,), np.float32) for name in ("observation", "achieved_goal", "desired_goal")}
            ),
        }[kind]
        self._task = 8
        self._task_rng = np.random.default_rng(0)
        self._cell = 0
        self._t = 0

    def sample_tasks(self, n: int) -> list[int]:
        return [int(g) for g in self._task_rng.choice(9, size=n, replace=False)]

    def set_task(self, task: int) -> None:
        self._task = int(task)

    def get_task(self) -> int:
        return self._task

    def _obs(self) -> Any:
        row, col = divmod(self._cell, 3)
        one_hot = np.zeros(9, dtype=np.int8)
        one_hot[self._cell] = 1
        if self.kind == "discrete":
            return self._cell
        if self.kind == "multidiscrete":
            return np.array([row, col])
        if self.kind == "multibinary":
            return one_hot
        if self.kind == "dict":
            return {"cell": one_hot, "t": np.array([self._t / 6], dtype=np.float32)}
        if self.kind == "image":
            image = np.zeros((36, 36, 1), dtype=np.uint8)
            image[row * 12 : row * 12 + 12, col * 12 : col * 12 + 12] = 255
            return image
        goal = np.array(divmod(self._task, 3), dtype=np.float32)
        return {
            "observation": np.array([row, col], np.float32),
            "achieved_goal": np.array([row, col], np.float32),
            "desired_goal": goal,
        }

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> np.ndarray:
        return -(np.abs(achieved_goal - desired_goal).sum(axis=-1) > 0).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self._cell = int(self.np_random.integers(9))
        self._t = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        row, col = divmod(self._cell, 3)
        move = int(action)
        row = min(max(row + (move == 0) - (move == 2), 0), 2)
        col = min(max(col + (move == 1) - (move == 3), 0), 2)
        self._cell = row * 3 + col
        self._t += 1
        reward = float(self._cell == self._task) - 0.1
        return self._obs(), reward, False, self._t >= 6, {}


def _theta(model: MetaDQN) -> list[th.Tensor]:
    return [param.detach().clone() for param in model.q_net.parameters()]


def _assert_theta_moved_and_finite(before: list[th.Tensor], model: MetaDQN) -> None:
    after = _theta(model)
    assert all(th.isfinite(p).all() for p in after)
    assert any(not th.equal(a, b) for a, b in zip(before, after, strict=True))


# ---------------------------------------------------------------------------------------------- the two paths
def _uav(**overrides: Any) -> MetaDQN:
    env = UavAoIEnv(num_devices=3, tasks="paper-train", max_episode_steps=10, noise_dbm=-90.0)
    settings = dict(
        meta_batch_size=3,
        support_episodes=3,
        query_episodes=2,
        learning_starts=5,
        batch_size=8,
        train_freq=1,
        target_update_interval=7,
        policy_kwargs=dict(net_arch=[16]),
        seed=3,
    )
    return MetaDQN("MlpPolicy", env, **{**settings, **overrides})


def test_the_fast_path_is_an_allowlist() -> None:
    assert _uav().lane_blocker() is None
    blockers = {
        "AdamW": _uav(policy_kwargs=dict(net_arch=[16], optimizer_class=th.optim.AdamW)),
        "eps": _uav(policy_kwargs=dict(net_arch=[16], optimizer_kwargs=dict(eps=1e-5))),
        "Dropout": _uav(policy_kwargs=dict(net_arch=[16], activation_fn=th.nn.Dropout)),
        "n_steps=3": _uav(n_steps=3),
        "num_envs=2": MetaDQN("MlpPolicy", make_vec_env(ChainGoalEnv, n_envs=2), **TINY),
        "VecNormalize": MetaDQN("MlpPolicy", VecNormalize(DummyVecEnv([ChainGoalEnv])), **TINY),
    }
    for expected, model in blockers.items():
        reason = model.lane_blocker()
        assert reason is not None and expected in reason, (expected, reason)


# ---------------------------------------------------------------------------------------------- every space and wrapper
@pytest.mark.parametrize("kind", ["discrete", "multidiscrete", "multibinary", "dict", "image"])
def test_metadqn_learns_and_adapts_on_every_observation_space(kind: str) -> None:
    policy = "MultiInputPolicy" if kind == "dict" else ("CnnPolicy" if kind == "image" else "MlpPolicy")
    extra = dict(policy_kwargs=dict(features_extractor_kwargs=dict(features_dim=16))) if kind == "image" else {}
    model = MetaDQN(policy, GoalGrid(kind), **{**TINY, **extra})
    assert model.lane_blocker() is not None  # the lanes take Box observations of a plain MLP only
    before = _theta(model)
    model.learn(60)
    assert model._meta_epochs >= 1
    _assert_theta_moved_and_finite(before, model)
    adapted = model.adapt(GoalGrid(kind), n_episodes=2)
    assert type(adapted) is DQN and adapted.num_timesteps == 12
    obs, _ = GoalGrid(kind).reset(seed=0)
    action, _ = adapted.predict(obs, deterministic=True)
    assert 0 <= int(action) < 5


def test_the_exported_multi_input_policy_class_builds_a_dict_model() -> None:
    from sb3_maml.metadqn import MultiInputPolicy

    model = MetaDQN(MultiInputPolicy, GoalGrid("dict"), **TINY)
    assert type(model.policy) is MultiInputPolicy
    model.learn(30)
    assert model._meta_epochs >= 1


def test_channel_last_images_are_transposed_as_sb3_does() -> None:
    model = MetaDQN(
        "CnnPolicy", GoalGrid("image"), **{**TINY, "policy_kwargs": dict(features_extractor_kwargs=dict(features_dim=8))}
    )
    assert type(model.env).__name__ == "VecTransposeImage"
    model.learn(30)
    assert model.observation_space.shape == (1, 36, 36)


@pytest.mark.parametrize(
    "make_env",
    [
        lambda: make_vec_env(lambda: GoalGrid("multibinary"), n_envs=2),
        lambda: VecNormalize(make_vec_env(ChainGoalEnv, n_envs=2)),
        lambda: VecFrameStack(make_vec_env(ChainGoalEnv, n_envs=2), n_stack=2),
    ],
    ids=["n_envs=2", "VecNormalize", "VecFrameStack"],
)
def test_metadqn_on_vec_envs_and_their_wrappers(make_env: Any) -> None:
    env = make_env()
    model = MetaDQN("MlpPolicy", env, **TINY)
    model.learn(1)
    # One meta-epoch: each of the 2 tasks adapts for 2 episodes and queries 1, counted over both envs.
    assert model._meta_epochs == 1
    assert model._episode_num >= 2 * (2 + 1)
    assert model.num_timesteps % env.num_envs == 0
    assert all(task == env.env_method("get_task")[0] for task in env.env_method("get_task"))


def test_metadqn_on_a_subprocess_vec_env() -> None:
    env = make_vec_env(ChainGoalEnv, n_envs=2, vec_env_cls=SubprocVecEnv, vec_env_kwargs=dict(start_method="fork"))
    try:
        model = MetaDQN("MlpPolicy", env, **TINY)
        model.learn(1)
        assert model._meta_epochs == 1
        with pytest.raises(ValueError, match=r"warm_start_timesteps=10 .* SubprocVecEnv"):
            MetaDQN("MlpPolicy", env, **{**TINY, "warm_start_timesteps": 10})
    finally:
        env.close()


def test_her_n_steps_and_optimizers() -> None:
    her = MetaDQN(
        "MultiInputPolicy",
        GoalGrid("goal"),
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=2, goal_selection_strategy="future"),
        **{**TINY, "learning_starts": 7},  # HER samples finished episodes only
    )
    her.learn(30)
    assert her._meta_epochs >= 1
    assert type(her.adapt(GoalGrid("goal"), n_episodes=1).replay_buffer) is HerReplayBuffer
    # An explicit n-step buffer keeps its own n_steps and gamma, as SB3's DQN keeps them.
    given = dict(n_steps=3, replay_buffer_class=NStepReplayBuffer, replay_buffer_kwargs=dict(n_steps=4, gamma=0.95))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # SB3 2.9 warns that n_steps=3 is ignored for a given class
        explicit = MetaDQN("MlpPolicy", ChainGoalEnv(), **given, **TINY).adapt(ChainGoalEnv(), n_episodes=1)
    assert (explicit.replay_buffer.n_steps, explicit.replay_buffer.gamma) == (4, 0.95)
    n_step = MetaDQN("MlpPolicy", ChainGoalEnv(), n_steps=3, **TINY)
    n_step.learn(20)
    adapted = n_step.adapt(ChainGoalEnv(), n_episodes=1)
    assert adapted.n_steps == 3 and type(adapted.replay_buffer).__name__ == "NStepReplayBuffer"
    for optimizer in (th.optim.AdamW, th.optim.RMSprop):
        model = MetaDQN(
            "MlpPolicy", ChainGoalEnv(), **{**TINY, "policy_kwargs": dict(net_arch=[16], optimizer_class=optimizer)}
        )
        before = _theta(model)
        model.learn(20)
        _assert_theta_moved_and_finite(before, model)
        assert (
            type(model.policy.optimizer) is optimizer
            and type(model.adapt(ChainGoalEnv(), n_episodes=1).policy.optimizer) is optimizer
        )


class _BatchNormPolicy(DQNPolicy):
    """An MLP Q-network with batch norm between its layers."""

    def make_q_net(self) -> QNetwork:
        q_net = super().make_q_net()
        width = q_net.q_net[0].out_features
        q_net.q_net = th.nn.Sequential(q_net.q_net[0], th.nn.BatchNorm1d(width), th.nn.ReLU(), q_net.q_net[2])
        return q_net.to(self.device)


def test_dropout_and_batch_norm_take_the_general_path_in_sb3s_modes() -> None:
    dropout = MetaDQN(
        "MlpPolicy", ChainGoalEnv(), **{**TINY, "policy_kwargs": dict(net_arch=[16], activation_fn=th.nn.Dropout)}
    )
    dropout.learn(20)
    assert not dropout.q_net.training  # SB3 leaves the networks in eval mode between updates
    norm = MetaDQN(_BatchNormPolicy, ChainGoalEnv(), **TINY)
    running = norm.q_net.q_net[1].running_mean.clone()
    norm.learn(20)
    # The meta-update moves the parameters; θ's running statistics take the mean of the tasks' adapted ones.
    assert not th.equal(norm.q_net.q_net[1].running_mean, running)
    th.testing.assert_close(norm.q_net_target.q_net[1].running_mean, norm.q_net.q_net[1].running_mean)
    with pytest.raises(ValueError, match=r"inner_loop='paper' runs on the lockstep lanes only.*BatchNorm1d"):
        MetaDQN(_BatchNormPolicy, ChainGoalEnv(), inner_loop="paper", **TINY)


# ---------------------------------------------------------------------------------------------- the review's cases
class _DuelingQNetwork(QNetwork):
    """The MLP outputs [V, A]; the forward returns V + A - mean A: a forward the lanes' MLP replay would drop."""

    def forward(self, obs: th.Tensor) -> th.Tensor:
        out = self.q_net(self.extract_features(obs, self.features_extractor))
        value, advantages = out[:, :1], out[:, 1:]
        return value + advantages - advantages.mean(dim=1, keepdim=True)


class _DuelingPolicy(DQNPolicy):
    def make_q_net(self) -> QNetwork:
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        q_net = _DuelingQNetwork(**net_args)
        last = q_net.q_net[-1]
        q_net.q_net[-1] = th.nn.Linear(last.in_features, last.out_features + 1)
        return q_net.to(self.device)


def _dqn(env: gym.Env, seed: int, **overrides: Any) -> DQN:
    return make_dqn(env, {**DQN_TINY, "policy": "MlpPolicy", "seed": seed, **overrides})


def test_a_custom_q_network_forward_is_kept() -> None:
    """The dueling head: refused by the lanes, trained by SB3's own code, so Q-values are the lone learner's."""
    with pytest.raises(ValueError, match=r"models\[0\] cannot be trained in lanes: its policy is a _DuelingPolicy"):
        BatchedDQN([_dqn(ChainGoalEnv(), 0, policy=_DuelingPolicy)])
    meta = MetaDQN(_DuelingPolicy, ChainGoalEnv(), **TINY)
    assert "_DuelingQNetwork" in str(meta.lane_blocker())
    meta.learn(20)
    batched = meta.adapt_batched([ChainGoalEnv(), ChainGoalEnv()], n_episodes=2, seeds=[0, 1])
    lone = meta.adapt(ChainGoalEnv(), n_episodes=2, seed=1)
    obs = th.eye(4)
    th.testing.assert_close(batched[1].q_net(obs), lone.q_net(obs))


def test_learners_on_one_env_object_do_not_share_episodes() -> None:
    env = ChainGoalEnv(horizon=8)
    with pytest.raises(ValueError, match=r"models\[1\] runs on the same env object as models\[0\]"):
        BatchedDQN([_dqn(env, 0), _dqn(env, 1)])
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(horizon=8), **TINY)
    shared = meta.adapt_batched([env, env], n_episodes=3, seeds=[0, 1])
    apart = meta.adapt_batched([ChainGoalEnv(horizon=8), ChainGoalEnv(horizon=8)], n_episodes=3, seeds=[0, 1])
    for a, b in zip(shared, apart, strict=True):
        assert a.num_timesteps == b.num_timesteps == 24
        for p, q in zip(a.q_net.parameters(), b.q_net.parameters(), strict=True):
            th.testing.assert_close(p, q)


class _HeadOnlyPolicy(DQNPolicy):
    """An optimizer that holds the last layer only: SB3 leaves the body where it is."""

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        self.optimizer = self.optimizer_class(self.q_net.q_net[-1].parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)


def test_an_optimizer_holding_some_parameters_trains_those_only() -> None:
    model = _dqn(ChainGoalEnv(), 0)
    model.policy.optimizer = th.optim.Adam(model.q_net.q_net[-1].parameters())
    assert lane_incompatibility(model) == "its optimizer does not hold exactly the Q-network's parameters"
    meta = MetaDQN(_HeadOnlyPolicy, ChainGoalEnv(), **TINY)
    body = meta.q_net.q_net[0].weight.detach().clone()
    (adapted,) = meta.adapt_batched([ChainGoalEnv()], n_episodes=4, seeds=[0])
    assert adapted._n_updates > 0
    th.testing.assert_close(adapted.q_net.q_net[0].weight, body)
    assert not th.equal(adapted.q_net.q_net[-1].weight, meta.q_net.q_net[-1].weight)


def test_multidiscrete_observations_are_one_hot_encoded_as_sb3_does() -> None:
    meta = MetaDQN("MlpPolicy", GoalGrid("multidiscrete"), **TINY)
    assert meta.q_net.features_extractor.features_dim == 6  # SB3's one-hot of [3, 3]
    meta.learn(30)
    assert meta._meta_epochs >= 1


def test_an_episode_budget_counts_the_episodes_of_every_env() -> None:
    """10 episodes asked on 2 envs: 10 run (not 20), and ε ends where SB3's schedule ends."""
    env = make_vec_env(ChainGoalEnv, n_envs=2)
    model = make_dqn(env, {**DQN_TINY, "policy": "MlpPolicy", "exploration_final_eps": 0.0, "exploration_fraction": 1.0})
    learn_episodes(model, n_episodes=10)
    assert model.num_timesteps == 2 * 25  # 5 episodes of 5 steps on each env
    assert model.exploration_rate == 0.0
    meta = MetaDQN("MlpPolicy", make_vec_env(ChainGoalEnv, n_envs=2), **{**TINY, "exploration_final_eps": 0.0})
    adapted = meta.adapt(make_vec_env(ChainGoalEnv, n_envs=2), n_episodes=4)
    assert adapted.num_timesteps == 2 * 10 and adapted.exploration_rate == 0.0


def test_a_second_learn_goes_on_meta_training_without_a_second_warm_start(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    warm_start = metadqn_module.multitask_warm_start

    def spy(meta: Any, total_timesteps: int, callback: Any) -> bool:
        calls.append(total_timesteps)
        return warm_start(meta, total_timesteps, callback)

    monkeypatch.setattr(metadqn_module, "multitask_warm_start", spy)
    model = _uav(warm_start_timesteps=40)
    model.learn(100)
    epochs = model._meta_epochs
    model.learn(100)  # SB3's default reset_num_timesteps=True
    assert calls == [40] and model._meta_epochs > epochs


class _EpsilonRecorder(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.rates: list[float] = []

    def _on_step(self) -> bool:
        # SB3 updates ε right after the callbacks of a step: record the rate the step acted with.
        self.rates.append(float(self.model.exploration_rate))
        return True


@pytest.mark.parametrize("kind", ["time-limit", "truncates", "terminates"])
def test_lone_and_batched_learners_follow_one_epsilon_at_every_step(kind: str) -> None:
    lone = make_dqn(_undeclared(kind), {**DQN_TINY, "policy": "MlpPolicy", "exploration_fraction": 1.0})
    recorder = _EpsilonRecorder()
    learn_episodes(lone, n_episodes=3, callback=recorder)
    batched_rates: list[float] = []

    def record(batched: BatchedDQN, k: int, *_: Any) -> bool:
        batched_rates.append(float(batched.models[k].exploration_rate))
        return True

    (twin,) = BatchedDQN(
        [make_dqn(_undeclared(kind), {**DQN_TINY, "policy": "MlpPolicy", "exploration_fraction": 1.0})]
    ).learn(n_episodes=3, step_callback=record)
    assert batched_rates == recorder.rates
    assert twin.exploration_rate == lone.exploration_rate == pytest.approx(lone.exploration_final_eps)


# ---------------------------------------------------------------------------------------------- replay buffers
def test_replay_buffers_hold_what_a_resumed_meta_training_needs(tmp_path: Any) -> None:
    adaptation = MetaDQN("MlpPolicy", ChainGoalEnv(), **TINY)
    assert adaptation.replay_buffer is None  # each task's learner has its own, new every meta-epoch
    with pytest.raises(ValueError, match="inner_loop='adaptation' keeps no replay buffer"):
        adaptation.save_replay_buffer(tmp_path / "none.pkl")
    paper = MetaDQN("MlpPolicy", ChainGoalEnv(), inner_loop="paper", **TINY)
    checkpoints = CheckpointCallback(save_freq=15, save_path=str(tmp_path), save_replay_buffer=True)
    paper.learn(30, callback=checkpoints)
    assert paper.replay_buffer is paper.task_buffers and paper.task_buffers
    saved = sorted(tmp_path.glob("*replay_buffer*.pkl"))
    assert saved
    paper.save_replay_buffer(tmp_path / "buffers.pkl")
    loaded = MetaDQN("MlpPolicy", ChainGoalEnv(), inner_loop="paper", **TINY)
    loaded.load_replay_buffer(tmp_path / "buffers.pkl")
    assert set(loaded.task_buffers) == set(paper.task_buffers)
    for key, buffer in paper.task_buffers.items():
        np.testing.assert_array_equal(loaded.task_buffers[key].observations, buffer.observations)
