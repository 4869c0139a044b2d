"""MetaDQN as an SB3 user sees it: devices, input preprocessing, Monitor files, callback locals, loading, task checks."""

from __future__ import annotations

import io
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor, load_results

from sb3_maml import MetaDQN
from sb3_maml.common.lanes import StackedInnerOptimizer, StackedQNetworks
from tests.test_metadqn import TINY
from tests.toy_envs import ChainGoalEnv, ImageChainEnv
from uav_aoi_env import UavAoIEnv


# ---------------------------------------------------------------- devices
@pytest.mark.parametrize("kind", ["sgd", "adam"])
def test_lane_state_lives_on_the_parameters_device(kind: str) -> None:
    """Every tensor of the lanes follows the weights' device (``meta`` here stands in for CUDA)."""
    params = [th.zeros((3, 4, 2), device="meta"), th.zeros((3, 4), device="meta")]
    optimizer = StackedInnerOptimizer(params, kind, learning_rate=1e-3, max_grad_norm=1.0)
    grads = [th.ones_like(p) for p in params]
    optimizer.step(grads, th.tensor([True, False, True]))  # a mask on the CPU, as numpy masks become
    for state in (optimizer.steps, *optimizer.exp_avg, *optimizer.exp_avg_sq, *optimizer.params):
        assert state.device.type == "meta"
    optimizer.reset()
    assert optimizer.steps.device.type == "meta"


def test_target_copy_takes_a_cpu_mask() -> None:
    template = MetaDQN("MlpPolicy", ChainGoalEnv(), **TINY).q_net
    online = StackedQNetworks(template, 3, requires_grad=False)
    target = StackedQNetworks(template, 3, requires_grad=False)
    with th.no_grad():
        for param in online.params:
            param.fill_(1.0)
    target.copy_from_(online, th.tensor([True, False, True]))
    for param in target.params:
        assert th.all(param[0] == 1) and th.all(param[1] == 0) and th.all(param[2] == 1)


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("inner_optimizer", ["sgd", "adam"])
def test_batched_meta_training_on_cuda_matches_cpu(inner_optimizer: str) -> None:
    states = []
    for device in ("cpu", "cuda"):
        model = MetaDQN(
            "MlpPolicy",
            UavAoIEnv(num_devices=3, max_episode_steps=10),
            seed=0,
            device=device,
            batch_tasks=True,
            inner_optimizer=inner_optimizer,
            **TINY,
        )
        model.learn(total_timesteps=2 * 2 * 3 * 10)
        states.append({k: v.detach().cpu() for k, v in model.q_net.state_dict().items()})
    for key in states[0]:
        th.testing.assert_close(states[0][key], states[1][key], rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------- preprocessing
@pytest.mark.parametrize("batch_tasks", [True, False])
def test_task_networks_preprocess_like_the_q_net(batch_tasks: bool) -> None:
    """uint8 image observations with MlpPolicy: SB3 divides them by 255, and so must the paper loop's task networks."""
    env = ImageChainEnv()
    model = MetaDQN("MlpPolicy", env, seed=0, batch_tasks=batch_tasks, **{**TINY, "inner_loop": "paper"})
    model.task_q_nets.load_(model.q_net)
    observations = np.stack([env.observation_space.sample() for _ in range(5)])
    obs = th.as_tensor(observations)
    with th.no_grad():
        expected = model.q_net(obs)
        got = model.task_q_nets.forward(obs.unsqueeze(0).expand(model.task_q_nets.n_lanes, *obs.shape))
    for lane in range(model.task_q_nets.n_lanes):  # the same function, up to the rounding of a batched matmul
        th.testing.assert_close(got[lane], expected, rtol=1e-6, atol=1e-6)
    model.learn(total_timesteps=1)  # and meta-training runs on such observations
    assert model._meta_epochs == 1


# ---------------------------------------------------------------- Monitor
class _Passthrough(gym.Wrapper):
    """A user wrapper outside the Monitor."""


@pytest.mark.parametrize("inner_loop", ["paper", "adaptation"])
@pytest.mark.parametrize("outermost", [True, False])
def test_every_meta_training_episode_reaches_the_users_monitor(tmp_path: Path, outermost: bool, inner_loop: str) -> None:
    monitor = Monitor(UavAoIEnv(num_devices=3, max_episode_steps=10), str(tmp_path / "train"), info_keywords=("lam",))
    env = monitor if outermost else _Passthrough(monitor)
    model = MetaDQN("MlpPolicy", env, seed=0, **{**TINY, "inner_loop": inner_loop})
    model.learn(total_timesteps=2 * 2 * 3 * 10)
    episodes = 2 * 2 * 3  # meta-epochs x tasks x (support + query episodes)
    results = load_results(str(tmp_path))
    assert len(results) == episodes and results["l"].eq(10).all()
    assert len(monitor.get_episode_rewards()) == episodes and monitor.get_total_steps() == model.num_timesteps
    if inner_loop == "adaptation":  # no persistent task buffers: the episodes also reached SB3's episode buffer
        assert len(model.ep_info_buffer) == episodes and set(results["lam"]) <= {t.lam for t in UavAoIEnv(num_devices=3).tasks}
        np.testing.assert_allclose(sorted(results["r"]), sorted(info["r"] for info in model.ep_info_buffer), rtol=1e-6)
        return
    # The task column: each λ the meta-batches trained on, as often as its episodes.
    trained = [task.lam for task in model.task_buffers]
    assert set(results["lam"]) == set(trained)
    # Monitor's returns are exactly the rewards that reached the task buffers.
    stored = sum(float(buffer.rewards[: buffer.size()].sum()) for buffer in model.task_buffers.values())
    assert results["r"].sum() == pytest.approx(stored, rel=1e-5)
    np.testing.assert_allclose(sorted(results["r"]), sorted(monitor.get_episode_rewards()), rtol=1e-6)


# ---------------------------------------------------------------- callback locals
class _LocalsRecorder(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.steps: list[dict] = []

    def _on_step(self) -> bool:
        names = ("actions", "new_obs", "rewards", "dones", "infos")
        self.steps.append({name: self.locals[name] for name in names})
        return True


ARRAY_LOCALS = ("actions", "new_obs", "rewards", "dones")


def _signature(step: dict) -> tuple:
    arrays = [(type(step[name]), np.shape(step[name]), np.asarray(step[name]).dtype.kind) for name in ARRAY_LOCALS]
    return (*arrays, type(step["infos"]), len(step["infos"]))


@pytest.mark.parametrize("inner_loop", ["paper", "adaptation"])
def test_callback_locals_have_sb3_names_and_shapes(inner_loop: str) -> None:
    env = ChainGoalEnv(terminate_at_goal=True)
    meta, plain = _LocalsRecorder(), _LocalsRecorder()
    MetaDQN("MlpPolicy", env, seed=0, **{**TINY, "inner_loop": inner_loop}).learn(total_timesteps=1, callback=meta)
    DQN("MlpPolicy", ChainGoalEnv(terminate_at_goal=True), learning_starts=0, seed=0).learn(20, callback=plain)
    assert {_signature(step) for step in meta.steps} == {_signature(plain.steps[0])}
    ends = [step for step in meta.steps if step["dones"][0]]
    assert ends and all("terminal_observation" in step["infos"][0] for step in ends)
    assert all("TimeLimit.truncated" in step["infos"][0] for step in meta.steps)
    terminations = [step["infos"][0] for step in ends if not step["infos"][0]["TimeLimit.truncated"]]
    assert terminations  # the chain terminates on its goal cell: the terminal observation is that cell
    assert all(info["terminal_observation"][info["goal"]] == 1 for info in terminations)


# ---------------------------------------------------------------- loading
def test_loading_a_plain_dqn_zip_is_refused(tmp_path: Path) -> None:
    DQN("MlpPolicy", ChainGoalEnv(), policy_kwargs=dict(net_arch=[16])).save(tmp_path / "dqn")
    with pytest.raises(ValueError, match="not by MetaDQN"):
        MetaDQN.load(tmp_path / "dqn")  # SB3 adds the .zip suffix
    with pytest.raises(ValueError, match="not by MetaDQN"), open(tmp_path / "dqn.zip", "rb") as file:
        MetaDQN.load(io.BufferedReader(file))  # type: ignore[arg-type]


def test_a_metadqn_zip_loads_as_dqn_and_from_a_file_object(tmp_path: Path) -> None:
    env = ChainGoalEnv()
    model = MetaDQN("MlpPolicy", env, seed=0, **TINY)
    model.learn(total_timesteps=1)
    model.save(tmp_path / "meta.zip")
    observations = np.stack([env.observation_space.sample() for _ in range(16)])
    expected = model.predict(observations, deterministic=True)[0]
    as_dqn = DQN.load(tmp_path / "meta.zip")
    np.testing.assert_array_equal(as_dqn.predict(observations, deterministic=True)[0], expected)
    with open(tmp_path / "meta.zip", "rb") as file:
        from_file = MetaDQN.load(io.BufferedReader(file))  # type: ignore[arg-type]
    assert from_file.meta_batch_size == 2
    np.testing.assert_array_equal(from_file.predict(observations, deterministic=True)[0], expected)


# ---------------------------------------------------------------- tasks
def test_an_env_that_resamples_its_task_is_refused() -> None:
    model = MetaDQN("MlpPolicy", UavAoIEnv(num_devices=3, max_episode_steps=10, resample_tasks=True), seed=0, **TINY)
    with pytest.raises(ValueError, match="resample_tasks=True"):
        model.learn(total_timesteps=1)
