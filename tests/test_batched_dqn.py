"""BatchedDQN: N independent SB3 DQN learners in lockstep compute what SB3's DQN computes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from sb3_maml import MetaDQN, make_dqn
from sb3_maml.common.adaptation import learn_episodes
from sb3_maml.common.batched_dqn import BatchedDQN
from sb3_maml.evaluation import adaptation_curve, batched_adaptation_curves
from tests.toy_envs import ChainGoalEnv
from uav_aoi_env import UavAoIEnv, paper_tasks

SETTINGS: dict[str, Any] = dict(
    policy="MlpPolicy",
    learning_rate=3e-3,
    buffer_size=1_000,
    learning_starts=20,
    batch_size=16,
    gamma=0.95,
    train_freq=1,
    gradient_steps=1,
    target_update_interval=15,
    exploration_fraction=0.5,
    max_grad_norm=0.5,
    policy_kwargs=dict(net_arch=[32]),
)


def uav_env(task: int) -> UavAoIEnv:
    return UavAoIEnv(num_devices=3, tasks=[paper_tasks(3, "test")[task]], max_episode_steps=10, noise_dbm=-90.0)


def dqn(task: int, seed: int, **overrides: Any) -> DQN:
    return make_dqn(uav_env(task), {**SETTINGS, "seed": seed, **overrides})


def assert_same_learner(lone: DQN, batched: DQN) -> None:
    """Same trajectory, same counters, same weights, target and Adam state up to float rounding."""
    assert lone.replay_buffer is not None and batched.replay_buffer is not None
    size = lone.replay_buffer.size()
    assert batched.replay_buffer.size() == size
    assert batched.replay_buffer.pos == lone.replay_buffer.pos
    # With optimize_memory_usage the next observations live in ``observations`` (one slot on).
    names = ["observations", "actions", "rewards", "dones", "timeouts"]
    names += [] if lone.replay_buffer.optimize_memory_usage else ["next_observations"]
    for name in names:
        np.testing.assert_array_equal(getattr(lone.replay_buffer, name)[:size], getattr(batched.replay_buffer, name)[:size])
    for name in ("num_timesteps", "_n_updates", "_episode_num", "_n_calls", "exploration_rate"):
        assert getattr(lone, name) == getattr(batched, name), name
    for net in ("q_net", "q_net_target"):
        for a, b in zip(getattr(lone, net).parameters(), getattr(batched, net).parameters(), strict=True):
            th.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    lone_state = lone.policy.optimizer.state_dict()["state"]
    batched_state = batched.policy.optimizer.state_dict()["state"]
    assert lone_state.keys() == batched_state.keys()
    for key, state in lone_state.items():
        assert float(state["step"]) == float(batched_state[key]["step"])
        for name in ("exp_avg", "exp_avg_sq"):
            th.testing.assert_close(state[name], batched_state[key][name], rtol=1e-4, atol=1e-7)
    assert lone.get_env().envs[0].get_episode_rewards() == batched.get_env().envs[0].get_episode_rewards()  # type: ignore[union-attr]


@pytest.mark.parametrize(
    "overrides",
    [
        dict(),
        dict(learning_starts=0),
        dict(train_freq=3, gradient_steps=2),
        dict(train_freq=(1, "episode"), gradient_steps=-1),
        dict(tau=0.5, target_update_interval=4),
        dict(policy_kwargs=dict(net_arch=[16, 16], optimizer_class=th.optim.SGD)),
        dict(policy_kwargs=dict(net_arch=[16], activation_fn=th.nn.Tanh)),  # every learner's own activation
        # SB3's memory-saving buffer (next observations one slot on), filled past its 40 slots so the draw wraps.
        dict(optimize_memory_usage=True, replay_buffer_kwargs=dict(handle_timeout_termination=False), buffer_size=40),
    ],
)
def test_each_learner_replays_a_lone_sb3_dqn(overrides: dict) -> None:
    """Three learners (different tasks, seeds, and one starting from given weights) against three DQN.learn runs."""
    seeds, tasks = [0, 1, 2], [3, 7, 3]
    weights = dqn(9, seed=9, **overrides).q_net.state_dict()
    lone, learners = [], []
    for k, (seed, task) in enumerate(zip(seeds, tasks, strict=True)):
        initial = weights if k == 2 else None
        lone.append(learn_episodes(make_dqn(uav_env(task), {**SETTINGS, "seed": seed, **overrides}, initial), n_episodes=6))
        learners.append(make_dqn(uav_env(task), {**SETTINGS, "seed": seed, **overrides}, initial))
    trained = BatchedDQN(learners).learn(n_episodes=6)
    assert trained == learners
    for a, b in zip(lone, trained, strict=True):
        assert_same_learner(a, b)


def test_a_step_budget_like_learn() -> None:
    lone = dqn(2, seed=4, train_freq=4).learn(total_timesteps=47)
    batched = BatchedDQN([dqn(2, seed=4, train_freq=4)]).learn(total_timesteps=47)[0]
    assert batched.num_timesteps == 48  # SB3 finishes the rollout of 4 steps it started
    assert_same_learner(lone, batched)


def test_batched_update_equals_dqn_train() -> None:
    """SB3's DQN.train and the batched update on the same buffers, minibatches and weights."""
    models = [dqn(1, seed=5), dqn(4, seed=6)]
    references = [dqn(1, seed=5), dqn(4, seed=6)]
    for model, reference in zip(models, references, strict=True):
        learn_episodes(reference, n_episodes=3)  # fill a buffer and move the weights and Adam state
        model.replay_buffer = reference.replay_buffer
        model.q_net.load_state_dict(reference.q_net.state_dict())
        model.q_net_target.load_state_dict(reference.q_net_target.state_dict())
        model.policy.optimizer.load_state_dict(reference.policy.optimizer.state_dict())
    batched = BatchedDQN(models)
    for k, reference in enumerate(references):
        np.random.seed(100 + k)
        batched.rngs[k] = np.random.RandomState(100 + k)
        reference.train(gradient_steps=3, batch_size=reference.batch_size)
    batched._train(np.array([3, 3]))
    for k, reference in enumerate(references):
        model = batched.write_back(k)
        for a, b in zip(reference.q_net.parameters(), model.q_net.parameters(), strict=True):
            th.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
        for key, state in reference.policy.optimizer.state_dict()["state"].items():
            other = model.policy.optimizer.state_dict()["state"][key]
            assert float(state["step"]) == float(other["step"])
            th.testing.assert_close(state["exp_avg"], other["exp_avg"], rtol=1e-5, atol=1e-8)
            th.testing.assert_close(state["exp_avg_sq"], other["exp_avg_sq"], rtol=1e-5, atol=1e-10)
        assert model._n_updates == 3


def test_adaptation_returns_match_sb3_over_seeds() -> None:
    """The greedy returns of batched adaptations and of lone SB3 adaptations agree over 5 seeds."""
    seeds = range(5)
    lone = [
        adaptation_curve(dqn(3, seed), uav_env(3), n_episodes=8, eval_every=4, eval_episodes=3).iloc[-1]["return"]
        for seed in seeds
    ]
    curves = batched_adaptation_curves([dqn(3, seed) for seed in seeds], [uav_env(3) for _ in seeds], 8, 4, 3)
    batched = [curve.iloc[-1]["return"] for curve in curves]
    assert [list(curve["episode"]) for curve in curves] == [[0, 4, 8]] * 5
    difference = np.array(lone) - np.array(batched)  # the same mean within a 95% t-interval over seeds ...
    assert abs(difference.mean()) <= 2.78 * difference.std(ddof=1) / np.sqrt(len(difference)) + 1e-9
    np.testing.assert_allclose(batched, lone, rtol=1e-5)  # here, even seed by seed


def test_handed_back_models_are_ordinary_dqns(tmp_path: Path) -> None:
    model = BatchedDQN([dqn(0, seed=0)]).learn(n_episodes=3)[0]
    observations = np.stack([model.observation_space.sample() for _ in range(8)])
    expected = model.predict(observations, deterministic=True)[0]
    model.save(tmp_path / "learner")
    np.testing.assert_array_equal(DQN.load(tmp_path / "learner").predict(observations, deterministic=True)[0], expected)
    model.learn(total_timesteps=20, reset_num_timesteps=False)  # SB3 trains on from the written-back state
    assert model.num_timesteps == 50


def test_metadqn_adapts_many_envs_at_once() -> None:
    meta = MetaDQN("MlpPolicy", ChainGoalEnv(), meta_batch_size=2, support_episodes=1, learning_starts=0, seed=0)
    models = meta.adapt_batched([ChainGoalEnv(), ChainGoalEnv()], n_episodes=3, seeds=[0, 1])
    lone = meta.adapt(ChainGoalEnv(), n_episodes=3, seed=1)
    assert all(type(model) is DQN and model.num_timesteps == 15 for model in models)
    assert_same_learner(lone, models[1])


@pytest.mark.parametrize(
    ("second", "match"),
    [
        (lambda: make_dqn(ChainGoalEnv(), {**SETTINGS, "seed": 0}), r"models\[1\] has observation_space"),
        (lambda: dqn(0, seed=1, policy_kwargs=dict(net_arch=[8])), r"models\[1\] has a Q-network"),
        (lambda: dqn(0, seed=1, batch_size=4), r"models\[1\] differs from models\[0\] in \['batch_size'\]"),
        (lambda: dqn(0, seed=1, learning_rate=1e-4), r"learning_rate"),
        (
            lambda: MetaDQN("MlpPolicy", ChainGoalEnv(), meta_batch_size=2),
            r"models\[1\] cannot be trained in lanes: it is a MetaDQN, not a plain stable_baselines3.DQN",
        ),
        (
            lambda: dqn(0, seed=1, policy_kwargs=dict(net_arch=[32], optimizer_kwargs=dict(eps=1e-5))),
            r"models\[1\] .*optimizer Adam has optimizer_kwargs=\{'eps': 1e-05\}",
        ),
        # The settings are named with both values.
        (lambda: dqn(0, seed=1, learning_rate=1e-4), r"in \['learning_rate'\] .*learning_rate: 0.0001 vs 0.003"),
        # Same parameter shapes, another forward pass: each must be refused, not run with models[0]'s.
        (
            lambda: dqn(0, seed=1, policy_kwargs=dict(net_arch=[32], activation_fn=th.nn.Tanh)),
            r"models\[1\] differs from models\[0\] in \['activation_fn'\] .*Tanh'> vs .*ReLU'>",
        ),
        (lambda: dqn(0, seed=1, policy_kwargs=dict(net_arch=[32], normalize_images=False)), r"in \['normalize_images'\]"),
        (lambda: with_extractor(seed=1, scale=2.0), r"models\[1\] .*features extractor is a ScaledFlatten"),
        (
            lambda: with_module(1, th.nn.LeakyReLU(0.2)),
            r"in \['q_net modules'\] .*LeakyReLU\(negative_slope=0.2\).* vs .*ReLU",
        ),
        (
            lambda: with_module(2, th.nn.Sequential(th.nn.Dropout(0.1), dqn(0, seed=1).q_net.q_net[2])),
            r"models\[1\] .*the module 2.0 \(Dropout\)",
        ),
        # The update: another optimizer setting, timeouts that do bootstrap, n-step returns.
        (lambda: with_optimizer_setting("betas", (0.5, 0.999)), r"models\[1\] .*optimizer Adam has .*'betas': \(0.5, 0.999\)"),
        (
            lambda: dqn(0, seed=1, replay_buffer_kwargs=dict(handle_timeout_termination=False)),
            r"in \['handle_timeout_termination'\] .*False vs True",
        ),
        (lambda: dqn(0, seed=1, n_steps=3), r"models\[1\] cannot be trained in lanes: it has n_steps=3"),
        (lambda: dqn(0, seed=1, gamma=0.9), r"in \['gamma'\] .*gamma: 0.9 vs 0.95"),
    ],
)
def test_learners_that_cannot_share_a_batch(second: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        BatchedDQN([dqn(0, seed=0), second()])


class ScaledFlatten(BaseFeaturesExtractor):
    """Flatten, then scale: a features extractor whose kwargs change the forward pass, not the shapes."""

    def __init__(self, observation_space: spaces.Box, scale: float = 1.0) -> None:
        super().__init__(observation_space, get_flattened_obs_dim(observation_space))
        self.scale = scale

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return observations.flatten(start_dim=1) * self.scale


def with_extractor(seed: int, scale: float) -> DQN:
    kwargs = dict(net_arch=[32], features_extractor_class=ScaledFlatten, features_extractor_kwargs=dict(scale=scale))
    return dqn(0, seed=seed, policy_kwargs=kwargs)


def with_module(position: int, module: th.nn.Module) -> DQN:
    """A learner whose Q-network has ``module`` at ``position`` of its MLP, its policy_kwargs unchanged."""
    model = dqn(0, seed=1)
    model.q_net.q_net[position] = module
    return model


def with_optimizer_setting(name: str, value: Any) -> DQN:
    model = dqn(0, seed=1)
    model.policy.optimizer.param_groups[0][name] = value
    return model


def test_a_custom_features_extractor_takes_sb3s_own_learn() -> None:
    """
    The lanes replay SB3's own extractors only: a custom one is refused by BatchedDQN and trained by SB3's
    own learn in batched_adaptation_curves and adapt_batched, with the curves and weights of lone runs.
    """
    with pytest.raises(ValueError, match=r"models\[0\] .*features extractor is a ScaledFlatten"):
        BatchedDQN([with_extractor(0, scale=2.0)])
    lone = [
        adaptation_curve(with_extractor(seed, scale=2.0), uav_env(0), n_episodes=3, eval_every=1, eval_episodes=1)
        for seed in (0, 1)
    ]
    curves = batched_adaptation_curves(
        [with_extractor(seed, scale=2.0) for seed in (0, 1)],
        [uav_env(0), uav_env(0)],
        n_episodes=3,
        eval_every=1,
        eval_episodes=1,
    )
    for a, b in zip(lone, curves, strict=True):
        pd.testing.assert_frame_equal(a, b)


def test_initial_weights_that_do_not_fit() -> None:
    with pytest.raises(ValueError, match="initial_weights do not fit"):
        make_dqn(uav_env(0), {**SETTINGS, "policy_kwargs": dict(net_arch=[8])}, dqn(0, seed=0).q_net.state_dict())


def test_budget_errors() -> None:
    with pytest.raises(ValueError, match="exactly one of n_episodes and total_timesteps"):
        BatchedDQN([dqn(0, seed=0)]).learn()
    with pytest.raises(ValueError, match="models must hold at least one DQN"):
        BatchedDQN([])
