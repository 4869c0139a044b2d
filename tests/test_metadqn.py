"""MetaDQN: tiny-budget runs, the exact meta-update, adaptation, save/load, determinism and errors."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from torch.nn import functional as F

from sb3_maml import MetaDQN
from sb3_maml.common import fomaml_meta_gradient, reptile_meta_gradient
from tests.toy_envs import ChainGoalEnv
from uav_aoi_env import UavAoIEnv

# The paper's loop (algorithm 3): the exact references below write it out; test_adaptation_loop.py
# covers the default adaptation loop.
TINY = dict(
    inner_loop="paper",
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


def _mlp(params: list[th.Tensor], obs: th.Tensor) -> th.Tensor:
    w1, b1, w2, b2 = params
    return F.relu(obs @ w1.T + b1) @ w2.T + b2


def _td_loss(params: list[th.Tensor], target: list[th.Tensor], transitions: list[tuple], gamma: float) -> th.Tensor:
    """SB3's DQN loss on ``(obs, action, reward, next_obs, terminated)`` tuples: Huber, targets masked at terminations."""
    obs = th.as_tensor(np.stack([t[0] for t in transitions]))
    actions = th.as_tensor([t[1] for t in transitions]).reshape(-1, 1)
    rewards = th.as_tensor([t[2] for t in transitions], dtype=th.float32).reshape(-1, 1)
    next_obs = th.as_tensor(np.stack([t[3] for t in transitions]))
    terminated = th.as_tensor([float(t[4]) for t in transitions]).reshape(-1, 1)
    with th.no_grad():
        next_q = _mlp(target, next_obs).max(dim=1).values.reshape(-1, 1)
        y = rewards + (1 - terminated) * gamma * next_q
    q = _mlp(params, obs).gather(1, actions)
    return F.smooth_l1_loss(q, y)


class _ReferenceMetaDQN:
    """
    The paper's algorithm 3 written out plainly, one task after the other, with torch's own optimizers
    and ``clip_grad_norm_``: its own envs, its own replay lists (persistent per task), its own query data.
    It shares with MetaDQN only the documented random streams (θ's initial weights, the tasks the env
    samples, one seed per task of a meta-epoch).
    """

    def __init__(self, model: MetaDQN, config: dict) -> None:
        self.config = config
        self.theta = [p.detach().clone().requires_grad_(True) for p in model.q_net.parameters()]
        self.meta_optimizer = th.optim.Adam(self.theta, lr=config["learning_rate"])
        self.meta_rng = np.random.default_rng(config["seed"])
        self.buffers: dict[int, list[tuple]] = {}
        self.clipped = 0  # inner or meta steps whose gradient norm was clipped
        self.target_updates = 0

    def _act(self, rng: np.random.Generator, params: list[th.Tensor], obs: np.ndarray, buffer: list) -> int:
        cfg = self.config
        if len(buffer) < cfg["learning_starts"] or rng.random() < cfg["exploration_initial_eps"]:
            return int(rng.integers(3))
        with th.no_grad():
            return int(_mlp(params, th.as_tensor(obs)).argmax())

    def _clip(self, params: list[th.Tensor]) -> None:
        norm = th.nn.utils.clip_grad_norm_(params, self.config["max_grad_norm"])
        self.clipped += int(norm > self.config["max_grad_norm"])

    def _task(self, task: int, seed: int) -> tuple[list[th.Tensor], list[tuple]]:
        cfg = self.config
        rng = np.random.default_rng(seed)
        env = ChainGoalEnv(terminate_at_goal=True)
        env.set_task(task)
        obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
        buffer = self.buffers.setdefault(task, [])
        params = [t.detach().clone().requires_grad_(True) for t in self.theta]
        target = [t.detach().clone() for t in self.theta]
        optimizer_class = th.optim.SGD if cfg["inner_optimizer"] == "sgd" else th.optim.Adam
        inner = optimizer_class(params, lr=cfg["inner_learning_rate"])
        query: list[tuple] = []
        for phase, n_episodes in (("support", cfg["support_episodes"]), ("query", cfg["query_episodes"])):
            steps = episodes = 0
            while episodes < n_episodes:
                action = self._act(rng, params, obs, buffer)
                next_obs, reward, terminated, truncated, _ = env.step(action)
                transition = (obs, action, reward, next_obs, terminated)
                buffer.append(transition)
                if phase == "query":
                    query.append(transition)
                steps += 1
                if terminated or truncated:
                    episodes += 1
                    obs, _ = env.reset()
                else:
                    obs = next_obs
                if phase == "query":
                    continue
                if steps % cfg["target_update_interval"] == 0:
                    target = [t.detach().clone() for t in params]
                    self.target_updates += 1
                if steps % cfg["train_freq"] == 0 and len(buffer) > cfg["learning_starts"]:
                    for _ in range(cfg["gradient_steps"]):
                        batch = [buffer[i] for i in rng.integers(0, len(buffer), size=cfg["batch_size"])]
                        inner.zero_grad()
                        _td_loss(params, target, batch, cfg["gamma"]).backward()
                        self._clip(params)
                        inner.step()
        return params, query

    def meta_epoch(self, tasks: list[int]) -> None:
        cfg = self.config
        self.meta_rng.integers(2**31 - 1)  # the seed of the env's reset before the tasks are drawn
        seeds = self.meta_rng.integers(2**31 - 1, size=len(tasks))
        gradients = []
        for task, seed in zip(tasks, seeds, strict=True):
            adapted, query = self._task(task, int(seed))
            if cfg["meta_algorithm"] == "fomaml":
                # Eq. loss_each_task: the TD targets of the query loss come from θ_i' itself.
                loss = _td_loss(adapted, [p.detach() for p in adapted], query, cfg["gamma"])
                gradients.append(th.autograd.grad(loss, adapted))
            else:
                gradients.append([t.detach() - p.detach() for t, p in zip(self.theta, adapted, strict=True)])
        self.meta_optimizer.zero_grad()
        for theta, *task_grads in zip(self.theta, *gradients, strict=True):
            theta.grad = th.stack(task_grads).mean(dim=0)
        if cfg["meta_algorithm"] == "fomaml":
            self._clip(self.theta)
        self.meta_optimizer.step()


@pytest.mark.parametrize("batch_tasks", [True, False])
@pytest.mark.parametrize("meta_algorithm", ["fomaml", "reptile"])
@pytest.mark.parametrize("inner_optimizer", ["sgd", "adam"])
def test_meta_update_matches_reference(meta_algorithm: str, inner_optimizer: str, batch_tasks: bool) -> None:
    """Two meta-epochs on persistent buffers, terminating episodes, clipping, target updates and Adam meta-steps."""
    config = dict(
        inner_loop="paper",
        seed=3,
        meta_batch_size=2,
        support_episodes=3,
        query_episodes=2,
        meta_algorithm=meta_algorithm,
        inner_optimizer=inner_optimizer,
        inner_learning_rate=0.05,
        learning_rate=0.02,
        gamma=0.9,
        learning_starts=4,
        batch_size=6,
        train_freq=2,
        gradient_steps=2,
        target_update_interval=3,
        max_grad_norm=0.3,
        exploration_initial_eps=0.5,
        exploration_final_eps=0.5,
    )
    env = ChainGoalEnv(terminate_at_goal=True)
    model = MetaDQN("MlpPolicy", env, batch_tasks=batch_tasks, policy_kwargs=dict(net_arch=[8]), **config)
    reference = _ReferenceMetaDQN(model, config)
    model.learn(total_timesteps=1)
    model.learn(total_timesteps=1, reset_num_timesteps=False)  # a second meta-epoch on the persistent buffers
    assert model._meta_epochs == 2
    assert len(env.sampled) == 2 + 2 * 2  # the construction check drew one meta-batch first
    for epoch in range(2):
        reference.meta_epoch(env.sampled[2 + 2 * epoch : 4 + 2 * epoch])
    # The test covers what it claims: clipped gradients, target updates inside the support phase, terminations.
    assert reference.clipped > 0 and reference.target_updates > 0
    assert any(t[4] for buffer in reference.buffers.values() for t in buffer)
    for task, buffer in reference.buffers.items():
        stored = model.task_buffers[task]
        assert stored.size() == len(buffer)
        np.testing.assert_array_equal(stored.actions[: len(buffer), 0, 0], [t[1] for t in buffer])
    for got, want in zip(model.q_net.parameters(), reference.theta, strict=True):
        th.testing.assert_close(got.detach(), want.detach(), rtol=1e-5, atol=1e-6)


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
    for excluded in ("task_buffers", "task_q_nets", "task_q_nets_target", "lane_optimizer", "_lane_envs"):
        assert excluded not in data, excluded
    assert data["meta_batch_size"] == 3 and data["meta_algorithm"] == "reptile" and data["inner_optimizer"] == "sgd"

    loaded = MetaDQN.load(path)  # no env needed to predict
    assert loaded.env is None
    for name in ("meta_batch_size", "support_episodes", "query_episodes", "inner_learning_rate", "meta_algorithm"):
        assert getattr(loaded, name) == getattr(model, name)
    assert loaded.inner_optimizer == model.inner_optimizer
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
    kwargs = model.adaptation_kwargs()
    assert kwargs["learning_rate"] == 3e-3 and kwargs["policy"] is model.policy_class
    assert kwargs["train_freq"] == (1, "step") and kwargs["policy_kwargs"] == model.policy_kwargs
    for name in ("buffer_size", "learning_starts", "batch_size", "gamma", "target_update_interval", "seed"):
        assert kwargs[name] == getattr(model, name), name
    assert model.adaptation_kwargs(batch_size=4)["batch_size"] == 4
    # The baseline arm is built from the same arguments: only its initial weights differ.
    for name in ("learning_rate", "batch_size", "gamma", "exploration_initial_eps", "target_update_interval", "tau"):
        assert getattr(baseline, name) == getattr(fine_tune, name), name
    assert baseline.policy_kwargs == fine_tune.policy_kwargs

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
        (dict(inner_learning_rate=-1e-3), "inner_learning_rate"),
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
    # What SB3's DQN refuses, MetaDQN refuses as SB3 does: given as an env and given as an id alike.
    for env in (gym.make("Pendulum-v1"), "Pendulum-v1"):
        with pytest.raises(AssertionError, match=r"only supports .*Discrete.* as action spaces"):
            MetaDQN("MlpPolicy", env)
    with pytest.raises(AssertionError, match="DictReplayBuffer must be used with Dict obs space only"):
        chain_model(replay_buffer_class=DictReplayBuffer)
    with pytest.raises(ValueError, match="task protocol"):
        MetaDQN("MlpPolicy", gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="meta_batch_size"):
        MetaDQN("MlpPolicy", UavAoIEnv(tasks="paper-train"), meta_batch_size=11)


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
