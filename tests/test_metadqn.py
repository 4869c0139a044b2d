"""MetaDQN: tiny-budget runs, the exact meta-update, adaptation, save/load, determinism and errors."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from torch.nn import functional as F

from sb3_maml import MetaDQN
from sb3_maml.common import fomaml_meta_gradient, reptile_meta_gradient
from tests.toy_envs import ChainGoalEnv
from uav_aoi_env import UavAoIEnv

TINY = dict(
    meta_batch_size=2,
    support_episodes=2,
    query_episodes=1,
    learning_starts=0,
    batch_size=8,
    train_freq=1,
    policy_kwargs=dict(net_arch=[16]),
)


def chain_model(**kwargs) -> MetaDQN:
    return MetaDQN("MlpPolicy", ChainGoalEnv(), **{**TINY, **kwargs})


def epoch_steps(model: MetaDQN, horizon: int) -> int:
    return model.meta_batch_size * (model.support_episodes + model.query_episodes) * horizon


def state_of(module: th.nn.Module) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def assert_same_state(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert th.equal(a[key], b[key]), key


@pytest.mark.parametrize("meta_algorithm", ["fomaml", "reptile"])
@pytest.mark.parametrize("inner_optimizer", ["sgd", "adam"])
@pytest.mark.parametrize("env_name", ["chain", "uav"])
def test_tiny_run(meta_algorithm: str, inner_optimizer: str, env_name: str) -> None:
    if env_name == "chain":
        env: gym.Env = ChainGoalEnv()
        horizon = 5
    else:
        env = UavAoIEnv(num_devices=3, tasks="paper-train", max_episode_steps=10)
        horizon = 10
    model = MetaDQN("MlpPolicy", env, meta_algorithm=meta_algorithm, inner_optimizer=inner_optimizer, seed=0, **TINY)
    before = state_of(model.q_net)
    model.learn(total_timesteps=2 * epoch_steps(model, horizon))
    assert model._meta_epochs == 2
    assert model.num_timesteps == 2 * epoch_steps(model, horizon)
    after = state_of(model.q_net)
    assert any(not th.equal(before[k], after[k]) for k in before)
    # The policy's target network follows θ after every meta-update.
    assert_same_state(after, state_of(model.q_net_target))
    assert len(model.task_buffers) >= 2


def test_total_timesteps_runs_whole_meta_epochs() -> None:
    model = chain_model(seed=0)
    steps = epoch_steps(model, 5)
    model.learn(total_timesteps=steps + 1)
    assert model.num_timesteps == 2 * steps
    assert model._meta_epochs == 2


class _Recorder:
    """Records, per task in the order tasks start, the minibatches of its inner steps and its query batch."""

    def __init__(self, model: MetaDQN, monkeypatch: pytest.MonkeyPatch) -> None:
        self.inner: list[list] = []
        self.query: list = []
        task_of_lane: dict[int, int] = {}
        start_lane, sample_lanes, query_batch = model._start_lane, model._sample_lanes, model._query_batch

        def recording_start_lane(*args):
            lane = start_lane(*args)
            task_of_lane[id(lane)] = len(self.inner)
            self.inner.append([])
            return lane

        def recording_sample_lanes(lanes, mask):
            batch = sample_lanes(lanes, mask)
            for slot, lane in enumerate(lanes):
                if mask[slot]:
                    self.inner[task_of_lane[id(lane)]].append(_lane_slice(batch, slot))
            return batch

        def recording_query_batch(lane):
            batch = query_batch(lane)
            self.query.append(_lane_slice(batch, 0))
            return batch

        monkeypatch.setattr(model, "_start_lane", recording_start_lane)
        monkeypatch.setattr(model, "_sample_lanes", recording_sample_lanes)
        monkeypatch.setattr(model, "_query_batch", recording_query_batch)


def _lane_slice(batch, slot: int) -> SimpleNamespace:
    return SimpleNamespace(**{name: getattr(batch, name)[slot] for name in batch._fields})


def _mlp(params: list[th.Tensor], obs: th.Tensor) -> th.Tensor:
    w1, b1, w2, b2 = params
    return F.relu(obs @ w1.T + b1) @ w2.T + b2


def _td_loss(params: list[th.Tensor], target: list[th.Tensor], batch, gamma: float) -> th.Tensor:
    with th.no_grad():
        next_q = _mlp(target, batch.next_observations).max(dim=1).values.reshape(-1, 1)
        y = batch.rewards + (1 - batch.dones) * gamma * next_q
    q = _mlp(params, batch.observations).gather(1, batch.actions.long())
    return F.smooth_l1_loss(q, y)


def _reference_adapt(theta, batches, alpha, gamma, inner_optimizer):
    """Hand-written inner loop: SGD, or Adam with a fresh state, on the recorded minibatches; target = θ."""
    params = [t.clone().requires_grad_(True) for t in theta]
    target = [t.clone() for t in theta]
    m = [th.zeros_like(t) for t in theta]
    v = [th.zeros_like(t) for t in theta]
    for step, batch in enumerate(batches, start=1):
        grads = th.autograd.grad(_td_loss(params, target, batch, gamma), params)
        new = []
        for i, (p, g) in enumerate(zip(params, grads, strict=True)):
            if inner_optimizer == "sgd":
                update = alpha * g
            else:
                m[i] = 0.9 * m[i] + 0.1 * g
                v[i] = 0.999 * v[i] + 0.001 * g * g
                m_hat, v_hat = m[i] / (1 - 0.9**step), v[i] / (1 - 0.999**step)
                update = alpha * m_hat / (v_hat.sqrt() + 1e-8)
            new.append((p - update).detach().requires_grad_(True))
        params = new
    return params


@pytest.mark.parametrize("meta_algorithm", ["fomaml", "reptile"])
@pytest.mark.parametrize("inner_optimizer", ["sgd", "adam"])
def test_meta_update_matches_reference(meta_algorithm: str, inner_optimizer: str, monkeypatch: pytest.MonkeyPatch) -> None:
    alpha, beta, gamma = 0.05, 0.1, 0.9
    model = chain_model(
        seed=3,
        meta_algorithm=meta_algorithm,
        inner_optimizer=inner_optimizer,
        inner_learning_rate=alpha,
        learning_rate=beta,
        gamma=gamma,
        target_update_interval=10**9,
        max_grad_norm=1e9,
        policy_kwargs=dict(net_arch=[8], optimizer_class=th.optim.SGD),
    )
    recorder = _Recorder(model, monkeypatch)
    theta = [p.detach().clone() for p in model.q_net.parameters()]
    model.learn(total_timesteps=1)
    assert model._meta_epochs == 1
    assert len(recorder.inner) == 2 and all(len(batches) == 10 for batches in recorder.inner)

    expected_gradient = []
    for task, batches in enumerate(recorder.inner):
        adapted = _reference_adapt(theta, batches, alpha, gamma, inner_optimizer)
        if meta_algorithm == "fomaml":
            query_loss = _td_loss(adapted, [p.detach() for p in adapted], recorder.query[task], gamma)
            expected_gradient.append(th.autograd.grad(query_loss, adapted))
        else:
            expected_gradient.append([t - p.detach() for t, p in zip(theta, adapted, strict=True)])
    mean_gradient = [th.stack(g).mean(dim=0) for g in zip(*expected_gradient, strict=True)]
    expected = [t - beta * g for t, g in zip(theta, mean_gradient, strict=True)]
    for got, want in zip(model.q_net.parameters(), expected, strict=True):
        th.testing.assert_close(got.detach(), want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("meta_algorithm", ["fomaml", "reptile"])
@pytest.mark.parametrize("inner_optimizer", ["sgd", "adam"])
def test_batched_tasks_equal_per_task_loop(meta_algorithm: str, inner_optimizer: str) -> None:
    states, logs = [], []
    for batch_tasks in (True, False):
        model = MetaDQN(
            "MlpPolicy",
            UavAoIEnv(num_devices=3, max_episode_steps=10),
            seed=5,
            batch_tasks=batch_tasks,
            meta_algorithm=meta_algorithm,
            inner_optimizer=inner_optimizer,
            inner_learning_rate=1e-3,
            target_update_interval=7,
            **{**TINY, "meta_batch_size": 3, "policy_kwargs": dict(net_arch=[32, 32])},
        )
        model.learn(total_timesteps=3 * epoch_steps(model, 10))
        states.append(state_of(model.q_net))
        logs.append({key: model.task_buffers[key].rewards.copy() for key in model.task_buffers})
    assert logs[0].keys() == logs[1].keys()
    for key in logs[0]:  # the same trajectories ...
        np.testing.assert_array_equal(logs[0][key], logs[1][key])
    for key in states[0]:  # ... and the same weights up to float rounding
        th.testing.assert_close(states[0][key], states[1][key], rtol=1e-5, atol=1e-6)


def test_meta_gradient_functions() -> None:
    grads = [[th.tensor([1.0, 2.0]), th.tensor(3.0)], [th.tensor([3.0, 0.0]), th.tensor(-1.0)]]
    fomaml = fomaml_meta_gradient(grads)
    assert th.equal(fomaml[0], th.tensor([2.0, 1.0])) and th.equal(fomaml[1], th.tensor(1.0))
    theta = [th.tensor([1.0, 1.0])]
    reptile = reptile_meta_gradient(theta, [[th.tensor([0.0, 2.0])], [th.tensor([1.0, 4.0])]])
    assert th.equal(reptile[0], th.tensor([0.5, -2.0]))
    with pytest.raises(ValueError, match="task_gradients"):
        fomaml_meta_gradient([])
    with pytest.raises(ValueError, match="adapted_parameters"):
        reptile_meta_gradient(theta, [[th.zeros(2), th.zeros(1)]])


def test_same_seed_same_weights() -> None:
    states = []
    for _ in range(2):
        model = MetaDQN("MlpPolicy", UavAoIEnv(num_devices=3, max_episode_steps=10), seed=7, **TINY)
        model.learn(total_timesteps=2 * epoch_steps(model, 10))
        states.append(state_of(model.q_net))
    assert_same_state(*states)
    other = MetaDQN("MlpPolicy", UavAoIEnv(num_devices=3, max_episode_steps=10), seed=8, **TINY)
    other.learn(total_timesteps=2 * epoch_steps(other, 10))
    assert any(not th.equal(states[0][k], v) for k, v in state_of(other.q_net).items())


def test_save_load_round_trip(tmp_path: Path) -> None:
    env = UavAoIEnv(num_devices=3, max_episode_steps=10)
    model = MetaDQN("MlpPolicy", env, seed=1, meta_algorithm="reptile", **{**TINY, "meta_batch_size": 3})
    model.learn(total_timesteps=epoch_steps(model, 10))
    path = tmp_path / "metadqn.zip"
    model.save(path)

    with zipfile.ZipFile(path) as archive:
        data = json.loads(archive.read("data"))
    assert "task_buffers" not in data and "task_q_net" not in data

    loaded = MetaDQN.load(path)  # no env needed to predict
    assert loaded.env is None
    for name in ("meta_batch_size", "support_episodes", "query_episodes", "inner_learning_rate", "meta_algorithm"):
        assert getattr(loaded, name) == getattr(model, name)
    assert loaded.inner_optimizer_name == model.inner_optimizer_name
    assert loaded.task_buffers == {}
    assert_same_state(state_of(model.q_net), state_of(loaded.q_net))
    saved_optimizer, loaded_optimizer = model.policy.optimizer.state_dict(), loaded.policy.optimizer.state_dict()
    for key, state in saved_optimizer["state"].items():
        for name, value in state.items():
            assert th.equal(th.as_tensor(value), th.as_tensor(loaded_optimizer["state"][key][name]))
    observations = np.stack([env.observation_space.sample() for _ in range(32)])
    np.testing.assert_array_equal(
        model.predict(observations, deterministic=True)[0], loaded.predict(observations, deterministic=True)[0]
    )

    # A loaded model continues meta-training.
    resumed = MetaDQN.load(path, env=UavAoIEnv(num_devices=3, max_episode_steps=10))
    resumed.learn(total_timesteps=epoch_steps(resumed, 10), reset_num_timesteps=False)
    assert resumed.num_timesteps == 2 * epoch_steps(resumed, 10)
    assert resumed._meta_epochs == 2


def test_task_buffers_save_and_load(tmp_path: Path) -> None:
    model = chain_model(seed=0)
    model.learn(total_timesteps=1)
    model.save_task_buffers(tmp_path / "buffers.pkl")
    fresh = chain_model(seed=0)
    fresh.load_task_buffers(tmp_path / "buffers.pkl")
    assert fresh.task_buffers.keys() == model.task_buffers.keys()
    key = next(iter(model.task_buffers))
    np.testing.assert_array_equal(fresh.task_buffers[key].observations, model.task_buffers[key].observations)


def test_unhashable_tasks_get_their_own_buffers() -> None:
    model = MetaDQN("MlpPolicy", ChainGoalEnv(dict_tasks=True), seed=0, **{**TINY, "meta_batch_size": 4})
    model.learn(total_timesteps=1)
    assert len(model.task_buffers) == 4
    assert all(buffer.size() == 15 for buffer in model.task_buffers.values())


def test_adapt_starts_from_theta_with_a_fresh_buffer() -> None:
    model = chain_model(seed=0, inner_learning_rate=3e-3, exploration_initial_eps=0.3)
    model.learn(total_timesteps=1)
    test_env = ChainGoalEnv()

    fine_tune = model.make_adaptation_model(test_env)
    assert isinstance(fine_tune, DQN) and not isinstance(fine_tune, MetaDQN)
    assert_same_state(state_of(model.q_net), state_of(fine_tune.q_net))
    assert_same_state(state_of(model.q_net), state_of(fine_tune.q_net_target))
    assert fine_tune.replay_buffer is not None and fine_tune.replay_buffer.size() == 0
    assert fine_tune.learning_rate == 3e-3
    assert fine_tune.exploration_initial_eps == 0.3
    assert fine_tune.batch_size == model.batch_size

    baseline = model.make_baseline(ChainGoalEnv())
    assert any(not th.equal(v, state_of(baseline.q_net)[k]) for k, v in state_of(model.q_net).items())
    assert model.adaptation_kwargs() == model.adaptation_kwargs()
    assert baseline.learning_rate == fine_tune.learning_rate

    adapted = model.adapt(ChainGoalEnv(), n_episodes=3)
    assert adapted.num_timesteps == 15
    assert len(adapted.get_env().envs[0].get_episode_rewards()) == 3  # type: ignore[union-attr]
    adapted = model.adapt(ChainGoalEnv(), total_timesteps=7, learning_rate=1e-2)
    assert adapted.num_timesteps == 7 and adapted.learning_rate == 1e-2


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(), "exactly one of n_episodes and total_timesteps"),
        (dict(n_episodes=2, total_timesteps=10), "exactly one of n_episodes and total_timesteps"),
        (dict(n_episodes=0), "n_episodes"),
        (dict(total_timesteps=10, not_an_argument=1), "not_an_argument"),
        (dict(total_timesteps=10, initialization="pretrained"), "initialization"),
        (dict(total_timesteps=10, policy_kwargs=dict(net_arch=[4])), "policy_kwargs"),
    ],
)
def test_adapt_errors(kwargs: dict, match: str) -> None:
    model = chain_model()
    with pytest.raises(ValueError, match=match):
        model.adapt(ChainGoalEnv(), **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(meta_batch_size=0), "meta_batch_size"),
        (dict(meta_batch_size=5), "meta_batch_size"),  # the chain has 4 tasks
        (dict(support_episodes=0), "support_episodes"),
        (dict(query_episodes=0), "query_episodes"),
        (dict(query_episodes=-1, meta_algorithm="reptile"), "query_episodes"),
        (dict(inner_learning_rate=0.0), "inner_learning_rate"),
        (dict(inner_learning_rate=float("nan")), "inner_learning_rate"),
        (dict(learning_rate=-1e-3), "learning_rate"),
        (dict(meta_algorithm="maml"), "meta_algorithm"),
        (dict(inner_optimizer="rmsprop"), "inner_optimizer"),
        (dict(query_batch_size=0), "query_batch_size"),
    ],
)
def test_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        chain_model(**kwargs)


def test_bad_envs() -> None:
    with pytest.raises(ValueError, match="action_space must be Discrete"):
        MetaDQN("MlpPolicy", gym.make("Pendulum-v1"))
    with pytest.raises(ValueError, match="task protocol"):
        MetaDQN("MlpPolicy", gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="num_envs=2"):
        MetaDQN("MlpPolicy", make_vec_env(ChainGoalEnv, n_envs=2), **TINY)
    with pytest.raises(ValueError, match="meta_batch_size"):
        MetaDQN("MlpPolicy", UavAoIEnv(tasks="paper-train"), meta_batch_size=11)
    with pytest.raises(ValueError, match="VecNormalize"):
        MetaDQN("MlpPolicy", VecNormalize(DummyVecEnv([ChainGoalEnv])), **TINY)
    with pytest.raises(ValueError, match="replay_buffer_class"):
        chain_model(replay_buffer_class=DictReplayBuffer)


def test_reptile_without_query_episodes() -> None:
    model = chain_model(meta_algorithm="reptile", query_episodes=0, seed=0)
    model.learn(total_timesteps=1)
    assert model.num_timesteps == 2 * 2 * 5


def test_query_batch_size() -> None:
    model = chain_model(query_batch_size=3, seed=0)
    model.learn(total_timesteps=1)
    assert model._meta_epochs == 1


class _StopAfter(BaseCallback):
    def __init__(self, n_calls: int) -> None:
        super().__init__()
        self.limit = n_calls

    def _on_step(self) -> bool:
        return self.n_calls < self.limit


def test_callback_stops_training() -> None:
    model = chain_model(seed=0)
    theta = state_of(model.q_net)
    model.learn(total_timesteps=10_000, callback=_StopAfter(12))
    assert model.num_timesteps == 12
    assert model._meta_epochs == 0
    assert_same_state(theta, state_of(model.q_net))  # no meta-update for the unfinished epoch


def test_logger_keys_and_exploration(tmp_path: Path) -> None:
    model = MetaDQN("MlpPolicy", UavAoIEnv(num_devices=3, max_episode_steps=10), seed=0, exploration_fraction=0.5, **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(total_timesteps=4 * epoch_steps(model, 10), progress_bar=True)
    import pandas as pd

    log = pd.read_csv(tmp_path / "progress.csv")
    assert len(log) == 4
    for key in (
        "train/meta_loss",
        "train/support_loss",
        "train/meta_epochs",
        "train/learning_rate",
        "rollout/support_ep_rew_mean",
        "rollout/query_ep_rew_mean",
        "rollout/query_aoi",
        "rollout/query_power",
        "rollout/support_aoi",
        "rollout/support_power",
        "rollout/exploration_rate",
        "rollout/ep_rew_mean",
        "time/fps",
    ):
        assert key in log.columns, key
    assert list(log["train/meta_epochs"]) == [1, 2, 3, 4]
    assert log["rollout/exploration_rate"].is_monotonic_decreasing
    assert log["rollout/query_aoi"].between(1, 30).all()
