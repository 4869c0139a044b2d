"""
Stable-Baselines3's own test suite, rewritten for MetaDQN: every test of SB3 2.9.x (its ``tests/`` folder) that takes
``DQN`` as an algorithm class, run with ``model_class`` over ``[DQN, MetaDQN]``, so that the file shows MetaDQN is a
drop-in for DQN. The tests are our own rewrites, with budgets no larger than SB3's, grouped by the SB3 file they come from;
each docstring names the SB3 test it rewrites. A few SB3 tests that SB3 runs with other algorithms only are rewritten
too where what they check is DQN's as well (their docstrings say "adapted", and from what).

MetaDQN meets SB3's envs through ``OneTaskFamily``, a task family of exactly one task (the env as it is), with
``meta_batch_size=1, support_episodes=1, query_episodes=1``; DQN gets the same wrapped envs, so both see the same
thing. These differences are by design (docs/modules/metadqn.md), and the assertions they touch say so
(``if model_class is MetaDQN``, with a comment naming the difference) and assert MetaDQN's documented behaviour:

* ``learn(n)`` runs whole meta-epochs, so it may go past ``n`` steps: ``num_timesteps >= n`` where SB3 asserts ``==``;
* the target network is θ after each meta-update (set to θ, its buffers included);
* no shared replay buffer: with the default ``inner_loop="adaptation"`` each task's learner has its own, new every
  meta-epoch, so ``replay_buffer`` is None, ``save_replay_buffer``/``load_replay_buffer`` raise ``ValueError`` and
  ``CheckpointCallback(save_replay_buffer=True)`` writes the model alone (as for SB3's PPO); the buffer SB3 would
  build is the adapted learner's (``model.adapt(env, ...).replay_buffer``); with ``inner_loop="paper"`` the
  replay buffer is the dict of per-task buffers (``task_buffers``), which save/load round-trip;
* no ``MetaDQN.train`` (no shared buffer to take TD steps on: θ is trained by the meta-updates of ``learn``), and
  with ``gradient_steps=0`` the meta-update still moves θ;
* task performance is the adapted learner's: ``learn`` meta-trains θ, and the policy that solves a task is
  ``model.adapt(env, total_timesteps=<SB3's budget>)``, a plain SB3 DQN from θ;
* the query phase must fit the buffer: ``buffer_size`` must hold the transitions of a task's query episodes;
* lower fps on 1-step episodes: each meta-epoch builds a fresh DQN learner per task.

Budgets are cut to what a test needs, so that the file runs in about a minute and a half on one core: replay buffers
that hold the steps a test takes (a larger one gives the same run, but a HerReplayBuffer takes seconds to allocate,
once per meta-epoch for MetaDQN), one evaluation episode where evaluation only has to run, fewer steps where SB3's
only have to go past ``learning_starts``; the tests of learned performance keep SB3's budgets.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import tempfile
import time
import warnings
from collections import OrderedDict
from copy import deepcopy
from typing import Any
from unittest import mock

import gymnasium as gym
import numpy as np
import pytest
import stable_baselines3
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN, HerReplayBuffer
from stable_baselines3.common.buffers import DictReplayBuffer, NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    EveryNTimesteps,
    LogEveryNTimesteps,
    StopTrainingOnMaxEpisodes,
    StopTrainingOnNoModelImprovement,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import BitFlippingEnv, FakeImageEnv, IdentityEnv, SimpleMultiObsEnv
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.sb2_compat.rmsprop_tf_like import RMSpropTFLike
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    SubprocVecEnv,
    VecEnv,
    VecFrameStack,
    VecNormalize,
    VecTransposeImage,
    is_vecenv_wrapped,
)
from torch import nn

from sb3_maml import MetaDQN

# SB3 2.9 added the warning about n_steps with a custom replay buffer class and n-step Dict checks; 2.8 (setup.cfg's
# lower bound) has neither, for DQN and MetaDQN alike.
SB3_BEFORE_2_9 = tuple(int(part) for part in stable_baselines3.__version__.split(".")[:2]) < (2, 9)
needs_sb3_2_9 = pytest.mark.skipif(SB3_BEFORE_2_9, reason="SB3 2.9 behaviour (the n_steps checks it added)")

pytestmark = pytest.mark.timeout(120)

MODEL_CLASSES = [DQN, MetaDQN]
# Where SB3 evaluates only to see evaluation run (no threshold), one episode runs it; SB3's 5 take seconds on images.
SMOKE_EVAL_EPISODES = 1
with_model_class = pytest.mark.parametrize("model_class", MODEL_CLASSES, ids=lambda cls: cls.__name__)
META_KWARGS = dict(meta_batch_size=1, support_episodes=1, query_episodes=1)
# SB3's SubprocVecEnv tests start their workers with the platform's default method; fork (where there is one) spares
# each worker the imports of torch and SB3, seconds on a small machine. The workers run envs only, never torch.
SUBPROCESS_KWARGS = dict(start_method="fork") if "fork" in mp.get_all_start_methods() else {}


# ====================================================================== helpers
class OneTaskFamily(gym.Wrapper):
    """SB3's env as a task family of exactly one task: MetaDQN's task protocol, for ``meta_batch_size=1``."""

    TASK = "the env as it is"

    def sample_tasks(self, n: int) -> list[str]:
        if n != 1:
            raise ValueError(f"this family has a single task: {n} distinct tasks cannot be sampled")
        return [self.TASK]

    def set_task(self, task: Any) -> None:
        if task != self.TASK:
            raise ValueError(f"unknown task {task!r}")

    def get_task(self) -> str:
        return self.TASK

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        # Forward only the arguments given: some of SB3's test envs take no ``options``.
        return self.env.reset(**kwargs)


def make_model(model_class: type[DQN], policy: Any, env: Any, **kwargs: Any) -> DQN:
    """``model_class(policy, env, **kwargs)``, with MetaDQN's meta arguments for MetaDQN only."""
    if model_class is MetaDQN:
        kwargs = {**META_KWARGS, **kwargs}
    return model_class(policy, env, **kwargs)


def cartpole() -> OneTaskFamily:
    return OneTaskFamily(gym.make("CartPole-v1"))


def one_task_vec_env(make_env: Any, n_envs: int = 1) -> DummyVecEnv:
    """A DummyVecEnv of ``n_envs`` envs ``make_env()``, each a one-task family."""
    return DummyVecEnv([lambda: OneTaskFamily(make_env()) for _ in range(n_envs)])


def assert_num_timesteps(model: DQN, expected: int) -> None:
    """SB3: ``learn`` stops after exactly the steps asked for."""
    if isinstance(model, MetaDQN):
        assert model.num_timesteps >= expected  # by design: learn runs whole meta-epochs
    else:
        assert model.num_timesteps == expected


def sample_observations(env: VecEnv, n: int = 10) -> np.ndarray:
    env.reset()
    return np.concatenate([env.step([env.action_space.sample()])[0] for _ in range(n)], axis=0)


def params_match(params: Any, other_params: Any) -> None:
    for param, other in zip(params, other_params, strict=True):
        assert th.allclose(param, other)


def params_differ(params: Any, other_params: Any) -> None:
    for param, other in zip(params, other_params, strict=True):
        assert not th.allclose(param, other)


def randomize_state_dict(state_dict: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    return {name: th.rand_like(value) for name, value in state_dict.items()}


# ====================================================================== test_save_load.py
def _check_set_parameters_errors(model: DQN, original: dict[str, Any]) -> None:
    invalid = deepcopy(original)
    invalid["I_should_not_be_a_valid_object"] = "and_I_am_an_invalid_tensor"
    for exact_match in (True, False):
        with pytest.raises(ValueError):
            model.set_parameters(invalid, exact_match=exact_match)
    with pytest.raises(ValueError):  # an object missing
        model.set_parameters(dict(list(original.items())[:-1]), exact_match=True)
    with pytest.raises(RuntimeError):  # a tensor missing in a state dict: PyTorch's strict load_state_dict
        model.set_parameters({name: dict(list(state.items())[:-1]) for name, state in original.items()}, exact_match=True)


def _set_random_parameters_but_the_last(model: DQN, original: dict[str, Any]) -> dict[str, Any]:
    """Randomize every parameter but the last of each state dict (optimizers untouched); return the new ones."""
    random_params = {
        name: state if "optim" in name else OrderedDict((key, th.rand_like(value)) for key, value in list(state.items())[:-1])
        for name, state in original.items()
    }
    model.set_parameters(random_params, exact_match=False)
    new_params = model.get_parameters()
    for name, state in original.items():
        if "optim" in name:
            continue
        last_key = list(state)[-1]
        for key, value in state.items():
            changed = not th.allclose(value, new_params[name][key])
            assert changed is (key != last_key), key
    return new_params


@with_model_class
def test_save_load(tmp_path, model_class):
    """test_save_load.py::test_save_load: save and load on every device, get_parameters/set_parameters and their errors."""
    env = one_task_vec_env(lambda: IdentityEnv(10))
    model = make_model(model_class, "MlpPolicy", env, policy_kwargs=dict(net_arch=[16]), verbose=1, learning_rate=1e-3)
    model.learn(total_timesteps=128)
    observations = sample_observations(env)
    original = deepcopy(model.get_parameters())
    _check_set_parameters_errors(model, original)
    params = _set_random_parameters_but_the_last(model, original)
    selected_actions, _ = model.predict(observations, deterministic=True)
    model.save(tmp_path / "test_save.zip")
    del model

    for device in ["auto", "cpu", "cuda"]:
        model = model_class.load(str(tmp_path / "test_save.zip"), env=env, device=device)
        assert model.device.type == get_device(device).type
        assert model.policy.device.type == get_device(device).type
        new_params = model.get_parameters()
        for name in new_params:
            if "optim" in name:
                continue
            for key in params[name]:
                assert new_params[name][key].device.type == get_device(device).type
                assert th.allclose(params[name][key].to("cpu"), new_params[name][key].to("cpu"))
        new_selected_actions, _ = model.predict(observations, deterministic=True)
        assert np.allclose(selected_actions, new_selected_actions, 1e-4)
        model.learn(total_timesteps=128)
        del model

    # Loading, then saving a model whose policy was compiled (GH#2137).
    model = model_class.load(tmp_path / "test_save.zip")
    # The eager backend wraps the policy as any backend does (what GH#2137 is about) without importing inductor (seconds).
    model.policy = th.compile(model.policy, backend="eager")
    model.save(tmp_path / "test_save.zip")
    model_class.load(tmp_path / "test_save.zip")


@with_model_class
def test_set_env(tmp_path, model_class):
    """test_save_load.py::test_set_env: set_env, force_reset, the number of envs, num_timesteps across learn and load."""
    env = one_task_vec_env(lambda: IdentityEnv(10))
    env2 = one_task_vec_env(lambda: IdentityEnv(10))
    env3 = OneTaskFamily(IdentityEnv(10))
    env4 = one_task_vec_env(lambda: IdentityEnv(10), n_envs=2)

    model = make_model(model_class, "MlpPolicy", env, policy_kwargs=dict(net_arch=[16]), learning_starts=50, train_freq=4)
    model.learn(total_timesteps=64)
    model.set_env(env2, force_reset=True)
    assert model._last_obs is None  # the last observation was discarded
    model.learn(total_timesteps=64, reset_num_timesteps=True)
    assert_num_timesteps(model, 64)
    model.set_env(env3)  # wrapped on the fly
    model.learn(total_timesteps=64)
    with pytest.raises(AssertionError):  # the number of envs must stay the same
        model.set_env(env4)

    # The same env without reset: num_timesteps goes on (SB3: 2 * 64).
    model.set_env(model.get_env(), force_reset=False)
    assert model._last_obs is not None
    steps = model.num_timesteps
    model.learn(total_timesteps=64, reset_num_timesteps=False)
    assert_num_timesteps(model, steps + 64)

    current_env = model.get_env()
    model.save(tmp_path / "test_save.zip")
    saved_steps = model.num_timesteps
    del model
    # Loaded with the env in its state: no reset needed, num_timesteps kept (SB3: 3 * 64).
    model = model_class.load(tmp_path / "test_save.zip", env=current_env, force_reset=False)
    assert model._last_obs is not None
    model.learn(total_timesteps=64, reset_num_timesteps=False)
    assert_num_timesteps(model, saved_steps + 64)
    del model
    # Loaded with another env: reset, but num_timesteps kept (SB3: 3 * 64).
    model = model_class.load(tmp_path / "test_save.zip", env=env3, force_reset=True)
    assert model._last_obs is None
    model.learn(total_timesteps=64, reset_num_timesteps=False)
    assert_num_timesteps(model, saved_steps + 64)
    del model
    # Loaded with a different number of envs.
    model = model_class.load(tmp_path / "test_save.zip", env=env4)
    model.learn(total_timesteps=64)


@with_model_class
def test_exclude_include_saved_params(tmp_path, model_class):
    """test_save_load.py::test_exclude_include_saved_params: save's exclude and include, load's custom_objects."""
    env = one_task_vec_env(lambda: IdentityEnv(10))
    model = make_model(model_class, "MlpPolicy", env, policy_kwargs=dict(net_arch=[16]), verbose=2)
    model.save(tmp_path / "test_save", exclude=["verbose"])
    del model
    model = model_class.load(str(tmp_path / "test_save.zip"))
    assert model.verbose != 2  # verbose was not saved

    model.verbose = 2
    model.save(tmp_path / "test_save", exclude=["verbose"], include=["verbose"])
    del model
    custom_objects = dict(learning_rate=2e-5, dummy=1.0)
    model = model_class.load(str(tmp_path / "test_save.zip"), custom_objects=custom_objects, print_system_info=True)
    assert model.verbose == 2
    assert model.learning_rate == custom_objects["learning_rate"]
    assert not hasattr(model, "dummy")  # only attributes the model has are replaced


def _replay_buffer_round_trip(model: DQN, path: Any) -> None:
    """SB3's round trip of a DQN's buffer: save_replay_buffer, load_replay_buffer on each device, the contents, extend."""
    # Our addition: the buffer holds what learn collected (an empty one would make the round trip below vacuous).
    assert model.replay_buffer.size() > 0
    old_replay_buffer = deepcopy(model.replay_buffer)
    model.save_replay_buffer(path)
    model.replay_buffer = None
    for device in ["cpu", "cuda"]:
        model.device = th.device(device)  # the loaded buffer follows the model's device
        model.load_replay_buffer(path)
        assert model.replay_buffer.device.type == model.device.type

    for name in ("observations", "actions", "rewards", "dones", "timeouts"):
        assert np.allclose(getattr(old_replay_buffer, name), getattr(model.replay_buffer, name)), name
    infos = [[{"TimeLimit.truncated": truncated}] for truncated in old_replay_buffer.timeouts]
    model.replay_buffer.extend(
        old_replay_buffer.observations,
        old_replay_buffer.observations,
        old_replay_buffer.actions,
        old_replay_buffer.rewards,
        old_replay_buffer.dones,
        infos,
    )


def _assert_no_shared_replay_buffer(model: MetaDQN, path: Any) -> None:
    """MetaDQN with inner_loop="adaptation": no replay buffer of its own, so none to save or load, and no file written."""
    assert model.replay_buffer is None
    with pytest.raises(ValueError, match="keeps no replay buffer"):
        model.save_replay_buffer(path)
    if isinstance(path, (str, os.PathLike)):
        assert not os.path.exists(path)
    with pytest.raises(ValueError, match="keeps no replay buffer"):
        model.load_replay_buffer(path)


def _assert_task_buffers_equal(buffers: dict[Any, ReplayBuffer], other: dict[Any, ReplayBuffer]) -> None:
    assert buffers.keys() == other.keys()
    for key, buffer in buffers.items():
        assert type(other[key]) is type(buffer)
        assert (other[key].pos, other[key].full) == (buffer.pos, buffer.full)
        for name in ("observations", "actions", "rewards", "dones"):
            assert np.array_equal(getattr(buffer, name), getattr(other[key], name)), name


@with_model_class
def test_save_load_replay_buffer(tmp_path, model_class):
    """test_save_load.py::test_save_load_replay_buffer: save_replay_buffer/load_replay_buffer, the buffer's device, extend."""
    path = tmp_path / "logs/replay_buffer.pkl"
    path.parent.mkdir(exist_ok=True, parents=True)
    model = make_model(
        model_class,
        "MlpPolicy",
        OneTaskFamily(IdentityEnv(10)),
        buffer_size=1000,
        policy_kwargs=dict(net_arch=[64]),
        learning_starts=100,
    )
    model.learn(150)
    if model_class is MetaDQN:
        # By design: no shared replay buffer (each task's learner has its own, new every meta-epoch); the buffer
        # SB3 round-trips is the adapted learner's, a plain DQN's. (inner_loop="paper" needs Box observations.)
        _assert_no_shared_replay_buffer(model, path)
        _replay_buffer_round_trip(model.adapt(model.get_env(), n_episodes=1), path)
    else:
        _replay_buffer_round_trip(model, path)


@with_model_class
@pytest.mark.parametrize("optimize_memory_usage", [False, True])
def test_warn_buffer(recwarn, model_class, optimize_memory_usage):
    """test_save_load.py::test_warn_buffer: the memory-efficient buffer warns when learn starts afresh, and only then."""
    warnings.filterwarnings(action="ignore", category=DeprecationWarning)
    model = make_model(
        model_class,
        "MlpPolicy",
        OneTaskFamily(IdentityEnv(10)),
        buffer_size=100,
        optimize_memory_usage=optimize_memory_usage,
        replay_buffer_kwargs={"handle_timeout_termination": not optimize_memory_usage},
        policy_kwargs=dict(net_arch=[64]),
        learning_starts=10,
    )
    model.learn(50)
    model.learn(50, reset_num_timesteps=False)
    assert len(recwarn) == 0
    model.learn(50)
    if model_class is MetaDQN:
        # By design: no shared replay buffer, so a fresh learn has no last trajectory to truncate; SB3's warning is
        # the adapted learner's, a plain DQN with the model's buffer settings.
        assert len(recwarn) == 0
        model = model.adapt(model.get_env(), total_timesteps=50)
        model.learn(50, reset_num_timesteps=False)
        assert len(recwarn) == 0
        model.learn(50)
    if optimize_memory_usage:
        assert len(recwarn) == 1
        warning = recwarn.pop(UserWarning)
        assert "The last trajectory in the replay buffer will be truncated" in str(warning.message)
    else:
        assert len(recwarn) == 0


def _policy_test_env(policy_str: str) -> tuple[DummyVecEnv, dict[str, Any]]:
    """The env and DQN arguments of SB3's policy and q_net save/load tests."""
    if policy_str == "MlpPolicy":
        return one_task_vec_env(lambda: IdentityEnv(10)), dict(policy_kwargs=dict(net_arch=[16]))
    image_env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=2, discrete=True)
    return DummyVecEnv([lambda: OneTaskFamily(image_env)]), dict(buffer_size=250, learning_starts=100)


@with_model_class
@pytest.mark.parametrize("policy_str", ["MlpPolicy", "CnnPolicy"])
def test_save_load_policy(tmp_path, model_class, policy_str):
    """test_save_load.py::test_save_load_policy (use_sde=False: SB3 skips gSDE for DQN): the policy alone saved and loaded."""
    env, kwargs = _policy_test_env(policy_str)
    if policy_str == "MlpPolicy":
        kwargs["learning_rate"] = 1e-3
    else:
        kwargs.update(policy_kwargs=dict(features_extractor_kwargs=dict(features_dim=16)), train_freq=2)
    model = make_model(model_class, policy_str, env, verbose=1, **kwargs)
    model.learn(total_timesteps=128)
    observations = sample_observations(env)

    policy = model.policy
    params = deepcopy(policy.state_dict())
    policy.load_state_dict(randomize_state_dict(params))
    new_params = policy.state_dict()
    for key in params:
        assert not th.allclose(params[key], new_params[key])
    params = new_params
    selected_actions, _ = policy.predict(observations, deterministic=True)
    policy.save(tmp_path / "policy.pkl")
    policy_class = policy.__class__
    del policy

    policy = policy_class.load(tmp_path / "policy.pkl")
    for key, value in policy.state_dict().items():
        assert th.allclose(params[key], value)
    new_selected_actions, _ = policy.predict(observations, deterministic=True)
    assert np.allclose(selected_actions, new_selected_actions, 1e-4)


@with_model_class
@pytest.mark.parametrize("policy_str", ["MlpPolicy", "CnnPolicy"])
def test_save_load_q_net(tmp_path, model_class, policy_str):
    """test_save_load.py::test_save_load_q_net: the Q-network alone saved and loaded."""
    env, kwargs = _policy_test_env(policy_str)
    if policy_str == "CnnPolicy":
        kwargs["policy_kwargs"] = dict(features_extractor_kwargs=dict(features_dim=32))
    model = make_model(model_class, policy_str, env, verbose=1, **kwargs)
    model.learn(total_timesteps=150)
    observations = sample_observations(env)

    q_net = model.q_net
    params = deepcopy(q_net.state_dict())
    q_net.load_state_dict(randomize_state_dict(params))
    new_params = q_net.state_dict()
    for key in params:
        assert not th.allclose(params[key], new_params[key])
    params = new_params
    selected_actions, _ = q_net.predict(observations, deterministic=True)
    q_net.save(tmp_path / "q_net.pkl")
    q_net_class = q_net.__class__
    del q_net

    q_net = q_net_class.load(tmp_path / "q_net.pkl")
    for key, value in q_net.state_dict().items():
        assert th.allclose(params[key], value)
    new_selected_actions, _ = q_net.predict(observations, deterministic=True)
    assert np.allclose(selected_actions, new_selected_actions, 1e-4)


@pytest.mark.filterwarnings("error")
@with_model_class
def test_no_resource_warning(tmp_path, model_class):
    """
    Adapted from test_save_load.py::test_no_resource_warning (PPO and SAC there): save and load through a path, a str and
    an open file object, which stays open; the same for the replay buffer; no warning at all.
    """
    model = make_model(model_class, "MlpPolicy", cartpole(), buffer_size=200, device="cpu")
    model.save(tmp_path / "model")
    model_class.load(tmp_path / "model", device="cpu")
    model.save(str(tmp_path / "model"))
    model_class.load(str(tmp_path / "model"), device="cpu")
    with tempfile.TemporaryFile() as fp:
        model.save(fp)
        model_class.load(fp, device="cpu")
        assert not fp.closed

    if model_class is MetaDQN:
        # By design: no shared replay buffer with inner_loop="adaptation", so none to save or load through any of
        # them; with inner_loop="paper" the per-task buffers are the replay buffer, and they round-trip.
        _assert_no_shared_replay_buffer(model, tmp_path / "replay")
        _assert_no_shared_replay_buffer(model, str(tmp_path / "replay"))
        with tempfile.TemporaryFile() as fp:
            _assert_no_shared_replay_buffer(model, fp)
            assert not fp.closed
        model = make_model(model_class, "MlpPolicy", cartpole(), buffer_size=200, device="cpu", inner_loop="paper")
        model.learn(10)
        assert model.replay_buffer is model.task_buffers
        assert sum(buffer.size() for buffer in model.task_buffers.values()) >= 10  # what learn collected
    saved = deepcopy(model.replay_buffer)
    model.save_replay_buffer(tmp_path / "replay")
    model.load_replay_buffer(tmp_path / "replay")
    model.save_replay_buffer(str(tmp_path / "replay"))
    model.load_replay_buffer(str(tmp_path / "replay"))
    with tempfile.TemporaryFile() as fp:
        model.save_replay_buffer(fp)
        fp.seek(0)
        model.load_replay_buffer(fp)
        assert not fp.closed
    if model_class is MetaDQN:
        _assert_task_buffers_equal(saved, model.task_buffers)  # our addition: the round trip keeps every task's buffer


@with_model_class
def test_dqn_target_update_interval(tmp_path, model_class):
    """test_save_load.py::test_dqn_target_update_interval: target_update_interval survives save and load (GH#1373)."""
    env = make_vec_env("CartPole-v1", n_envs=2, wrapper_class=OneTaskFamily)
    model = make_model(model_class, "MlpPolicy", env, verbose=1, target_update_interval=100)
    model.save(tmp_path / "dqn_cartpole")
    del model
    model = model_class.load(tmp_path / "dqn_cartpole")
    assert model.target_update_interval == 100


@with_model_class
def test_save_load_no_target_params(tmp_path, model_class):
    """test_save_load.py::test_save_load_no_target_params: a zip with the target net in its optimizer (SB3 < 2.4) loads."""
    model = make_model(model_class, "MlpPolicy", cartpole(), buffer_size=10000, learning_starts=4)
    env = model.get_env()
    model.policy.optimizer = th.optim.Adam(model.policy.parameters(), lr=0.001)  # includes the target net's params
    model.save(tmp_path / "test_save")
    with pytest.warns(UserWarning):
        model_class.load(str(tmp_path / "test_save.zip"), env=env).learn(20)


@with_model_class
def test_load_without_env(tmp_path, model_class):
    """
    SB3's load without an env (as test_exclude_include_saved_params and test_dqn_target_update_interval load): no env,
    predict works, learn asks for an env (off_policy_algorithm.py's assertion).
    """
    env = one_task_vec_env(lambda: IdentityEnv(10))
    make_model(model_class, "MlpPolicy", env, policy_kwargs=dict(net_arch=[16])).save(tmp_path / "model")
    model = model_class.load(tmp_path / "model")
    assert model.get_env() is None
    actions, _ = model.predict(sample_observations(env, n=3), deterministic=True)
    assert actions.shape == (3,)
    with pytest.raises(AssertionError, match="You must set the environment"):
        model.learn(10)


# ====================================================================== test_callbacks.py
@with_model_class
def test_callbacks(tmp_path, model_class):
    """
    test_callbacks.py::test_callbacks: CheckpointCallback, EvalCallback with StopTrainingOnRewardThreshold and
    StopTrainingOnNoModelImprovement, EveryNTimesteps, LogEveryNTimesteps, StopTrainingOnMaxEpisodes in a CallbackList;
    the callbacks' locals and counters; a list of callbacks with the progress bar (ProgressBarCallback); a plain function.
    """
    log_folder = tmp_path / "logs/callbacks/"
    model = make_model(
        model_class, "MlpPolicy", cartpole(), policy_kwargs=dict(net_arch=[8]), train_freq=8, learning_starts=80
    )

    checkpoint_callback = CheckpointCallback(save_freq=512, save_path=log_folder)
    eval_callback = EvalCallback(
        gym.make("CartPole-v1"),
        callback_on_new_best=StopTrainingOnRewardThreshold(reward_threshold=-1200, verbose=1),
        callback_after_eval=StopTrainingOnNoModelImprovement(max_no_improvement_evals=2, min_evals=1, verbose=1),
        best_model_save_path=log_folder,
        log_path=log_folder,
        eval_freq=32,
        warn=False,
    )
    checkpoint_on_event = CheckpointCallback(save_freq=1, save_path=log_folder, name_prefix="event")
    event_callback = EveryNTimesteps(n_steps=128, callback=checkpoint_on_event)
    log_callback = LogEveryNTimesteps(n_steps=64)
    max_episodes_callback = StopTrainingOnMaxEpisodes(max_episodes=100, verbose=1)
    callback = CallbackList([checkpoint_callback, eval_callback, event_callback, log_callback, max_episodes_callback])
    model.learn(128, callback=callback)

    assert model.env.observation_space.contains(callback.locals["new_obs"][0])
    assert checkpoint_callback.locals["new_obs"] is callback.locals["new_obs"]
    assert event_callback.locals["new_obs"] is callback.locals["new_obs"]
    assert checkpoint_on_event.locals["new_obs"] is callback.locals["new_obs"]
    assert event_callback.num_timesteps == model.num_timesteps
    assert event_callback.n_calls == model.num_timesteps

    model.learn(128, callback=None)
    model.learn(128, callback=[checkpoint_callback, eval_callback], progress_bar=True)
    model.learn(128, callback=lambda _locals, _globals: True)


class AlwaysFailCallback(BaseCallback):
    def __init__(self, callback_false_value: Any) -> None:
        super().__init__()
        self.callback_false_value = callback_false_value

    def _on_step(self) -> Any:
        return self.callback_false_value


@with_model_class
@pytest.mark.parametrize(
    "callback_false_value", [False, np.bool_(0), th.tensor(0, dtype=th.bool)], ids=["bool", "numpy", "torch"]
)
def test_callbacks_can_cancel_runs(model_class, callback_false_value):
    """Adapted from test_callbacks.py::test_callbacks_can_cancel_runs (A2C and SAC there, SAC's settings here)."""
    model = make_model(
        model_class,
        "MlpPolicy",
        cartpole(),
        learning_starts=1,
        buffer_size=1,
        batch_size=1,
        policy_kwargs=dict(net_arch=[2]),
    )
    callback = AlwaysFailCallback(callback_false_value)
    model.learn(10, callback=callback)
    assert callback.n_calls == 1


@with_model_class
def test_eval_success_logging(tmp_path, model_class):
    """test_callbacks.py::test_eval_success_logging: EvalCallback's success rate with DQN + HER on BitFlippingEnv."""
    eval_env = DummyVecEnv([lambda: BitFlippingEnv(n_bits=2)] * 2)
    eval_callback = EvalCallback(eval_env, eval_freq=250, log_path=tmp_path, warn=False)
    model = make_model(
        model_class,
        "MultiInputPolicy",
        OneTaskFamily(BitFlippingEnv(n_bits=2)),
        replay_buffer_class=HerReplayBuffer,
        learning_starts=100,
        buffer_size=1000,  # SB3's default (1e6) holds the 500 steps as well, but takes seconds to allocate
        seed=0,
    )
    if model_class is MetaDQN:
        # By design: learn meta-trains θ (a few meta-epochs here); the policy that succeeds is the adapted learner,
        # a plain SB3 DQN from θ, trained with SB3's budget, which the EvalCallback evaluates.
        model.learn(20)
        model.adapt(model.get_env(), total_timesteps=500, callback=eval_callback)
    else:
        model.learn(500, callback=eval_callback)
    assert len(eval_callback._is_success_buffer) > 0
    assert np.mean(eval_callback._is_success_buffer) > 0.5


@with_model_class
def test_eval_callback_logs_are_written_with_the_correct_timestep(tmp_path, model_class):
    """test_callbacks.py::test_eval_callback_logs_are_written_with_the_correct_timestep: TensorBoard steps of eval/."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = make_model(
        model_class, "MlpPolicy", cartpole(), policy_kwargs=dict(net_arch=[32]), tensorboard_log=tmp_path, verbose=1, seed=1
    )
    eval_freq = 101
    model.learn(500, callback=EvalCallback(gym.make("CartPole-v1"), eval_freq=eval_freq, warn=False))
    # Each algorithm logs under its own name, as SB3's do (learn's tb_log_name): DQN_1, MetaDQN_1.
    accumulator = EventAccumulator(str(tmp_path / f"{model_class.__name__}_1"))
    accumulator.Reload()
    events = accumulator.scalars.Items("eval/mean_reward")
    assert events
    for event in events:
        assert event.step % eval_freq == 0


@with_model_class
def test_checkpoint_additional_info(tmp_path, model_class):
    """test_callbacks.py::test_checkpoint_additional_info: CheckpointCallback with save_replay_buffer and save_vecnormalize."""
    dummy_vec_env = one_task_vec_env(lambda: gym.make("CartPole-v1"))
    env = VecNormalize(dummy_vec_env)
    checkpoint_dir = tmp_path / "checkpoints"
    checkpoint_callback = CheckpointCallback(
        save_freq=200, save_path=checkpoint_dir, save_replay_buffer=True, save_vecnormalize=True, verbose=2
    )
    model = make_model(model_class, "MlpPolicy", env, learning_starts=100, buffer_size=500, seed=0)
    model.learn(200, callback=checkpoint_callback)

    assert os.path.exists(checkpoint_dir / "rl_model_200_steps.zip")
    assert os.path.exists(checkpoint_dir / "rl_model_vecnormalize_200_steps.pkl")
    model = model_class.load(checkpoint_dir / "rl_model_200_steps.zip")
    if model_class is MetaDQN:
        # By design: no shared replay buffer (inner_loop="adaptation"), so the checkpoint is the model alone, as SB3
        # writes it for PPO. (inner_loop="paper" runs on a bare DummyVecEnv only, not through VecNormalize.)
        assert not os.path.exists(checkpoint_dir / "rl_model_replay_buffer_200_steps.pkl")
        assert sorted(os.listdir(checkpoint_dir)) == ["rl_model_200_steps.zip", "rl_model_vecnormalize_200_steps.pkl"]
        _assert_no_shared_replay_buffer(model, checkpoint_dir / "rl_model_replay_buffer_200_steps.pkl")
    else:
        assert os.path.exists(checkpoint_dir / "rl_model_replay_buffer_200_steps.pkl")
        model.load_replay_buffer(checkpoint_dir / "rl_model_replay_buffer_200_steps.pkl")
    VecNormalize.load(checkpoint_dir / "rl_model_vecnormalize_200_steps.pkl", dummy_vec_env)


# ====================================================================== test_cnn.py
def _cnn_kwargs(features_dim: int, **kwargs: Any) -> dict[str, Any]:
    return dict(policy_kwargs=dict(features_extractor_kwargs=dict(features_dim=features_dim)), **kwargs)


@with_model_class
def test_cnn(tmp_path, model_class):
    """
    test_cnn.py::test_cnn (share_features_extractor=False: SB3 returns early for DQN with True): CnnPolicy on a
    channel-last image env, transposed by VecTransposeImage; stochastic and deterministic predict; save and load.
    """
    env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=1, discrete=True)
    model = make_model(model_class, "CnnPolicy", OneTaskFamily(env), **_cnn_kwargs(32, buffer_size=250, seed=1, train_freq=8))
    model.learn(250)
    assert is_vecenv_wrapped(model.get_env(), VecTransposeImage)  # channel last: wrapped

    obs, _ = env.reset()
    model.exploration_rate = 0.9
    for _ in range(10):
        model.predict(obs, deterministic=False)  # channel-last input
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "cnn_model.zip")
    del model
    model = model_class.load(tmp_path / "cnn_model.zip")
    assert np.allclose(action, model.predict(obs, deterministic=True)[0])


@with_model_class
def test_features_extractor_target_net(model_class):
    """
    test_cnn.py::test_features_extractor_target_net (share_features_extractor=False: SB3 skips DQN with True): the target
    network starts equal to the Q-network, train() with tau=0 leaves it, a Polyak update in _on_step() moves it.
    """
    env = OneTaskFamily(FakeImageEnv(screen_height=36, screen_width=36, n_channels=1, discrete=True))
    kwargs = _cnn_kwargs(8, buffer_size=100, learning_starts=50, learning_rate=1e-3, target_update_interval=10, seed=0)
    model = make_model(model_class, "CnnPolicy", env, **kwargs)
    params_match(model.q_net.parameters(), model.q_net_target.parameters())
    model.learn(100)
    if model_class is MetaDQN:
        params_match(model.q_net.parameters(), model.q_net_target.parameters())  # by design: target = θ after a meta-update
    else:
        params_differ(model.q_net.parameters(), model.q_net_target.parameters())

    # Some random data, no gradient step yet (10 < learning_starts).
    model = make_model(model_class, "CnnPolicy", env, **kwargs).learn(10)
    if model_class is MetaDQN:
        # By design: no MetaDQN.train (no shared buffer to take TD steps on; θ is trained by the meta-updates of
        # learn). SB3's checks of train and _on_step then hold for the adapted learner, a plain DQN from θ.
        with pytest.raises(ValueError, match="does not exist"):
            model.train(gradient_steps=1)
        model = model.adapt(model.get_env(), total_timesteps=10, learning_rate=kwargs["learning_rate"])
    original_param = deepcopy(list(model.q_net.parameters()))
    original_target_param = deepcopy(list(model.q_net_target.parameters()))
    model.tau = 0.0  # no copy to the target
    model.train(gradient_steps=1)
    params_match(original_target_param, model.q_net_target.parameters())
    params_differ(original_param, model.q_net.parameters())

    original_param = deepcopy(list(model.q_net.parameters()))
    model.lr_schedule = lambda _: 0.0  # no learning
    model.tau = 0.01
    model.target_update_interval = 1  # DQN's target update is in _on_step(), not train()
    model._on_step()
    model.train(gradient_steps=1)
    params_differ(original_target_param, model.q_net_target.parameters())
    params_match(original_param, model.q_net.parameters())


@with_model_class
def test_channel_first_env(tmp_path, model_class):
    """Adapted from test_cnn.py::test_channel_first_env (A2C there): a channel-first image env is not transposed."""
    env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=1, discrete=True, channel_first=True)
    model = make_model(model_class, "CnnPolicy", OneTaskFamily(env), **_cnn_kwargs(32, buffer_size=250, train_freq=8))
    model.learn(250)
    assert not is_vecenv_wrapped(model.get_env(), VecTransposeImage)

    obs, _ = env.reset()
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "cnn_model.zip")
    del model
    model = model_class.load(tmp_path / "cnn_model.zip")
    assert np.allclose(action, model.predict(obs, deterministic=True)[0])


@with_model_class
@pytest.mark.parametrize("normalize_images", [True, False])
def test_image_like_input(model_class, normalize_images):
    """
    test_cnn.py::test_image_like_input: image-like float input (a VecNormalize'd image) works with
    normalize_images=False, and is refused (AssertionError) with normalize_images=True.
    """
    env = FakeImageEnv(screen_height=36, screen_width=36, n_channels=1, channel_first=True, discrete=True)
    vec_env = VecNormalize(DummyVecEnv([lambda: OneTaskFamily(env)]))
    kwargs = dict(
        policy_kwargs=dict(normalize_images=normalize_images, features_extractor_kwargs=dict(features_dim=32)),
        seed=1,
        buffer_size=250,
    )
    if normalize_images:
        with pytest.raises(AssertionError):
            make_model(model_class, "CnnPolicy", vec_env, **kwargs).learn(128)
    else:
        make_model(model_class, "CnnPolicy", vec_env, **kwargs).learn(128)


# ====================================================================== test_custom_policy.py
@with_model_class
@pytest.mark.parametrize("optimizer_kwargs", [None, dict(weight_decay=0.0)], ids=["no-kwargs", "weight_decay"])
def test_custom_optimizer(model_class, optimizer_kwargs):
    """test_custom_policy.py::test_custom_optimizer: optimizer_class=AdamW with and without optimizer_kwargs."""
    policy_kwargs = dict(optimizer_class=th.optim.AdamW, optimizer_kwargs=optimizer_kwargs, net_arch=[16])
    model = make_model(model_class, "MlpPolicy", cartpole(), policy_kwargs=policy_kwargs, learning_starts=100, train_freq=2)
    model.learn(256)
    assert isinstance(model.policy.optimizer, th.optim.AdamW)  # our addition: the optimizer asked for is the one used


@with_model_class
def test_dqn_custom_policy(model_class):
    """test_custom_policy.py::test_dqn_custom_policy: optimizer_class=RMSpropTFLike."""
    policy_kwargs = dict(optimizer_class=RMSpropTFLike, net_arch=[16])
    model = make_model(model_class, "MlpPolicy", cartpole(), policy_kwargs=policy_kwargs, learning_starts=100).learn(256)
    assert isinstance(model.policy.optimizer, RMSpropTFLike)  # our addition


@with_model_class
@pytest.mark.parametrize(
    "net_arch,activation_fn",
    [([], nn.ReLU), ([4], nn.ReLU), ([4, 4], nn.ReLU), ([4, 4], nn.Tanh)],
    ids=["[]-ReLU", "[4]-ReLU", "[4,4]-ReLU", "[4,4]-Tanh"],
)
def test_custom_net_arch(model_class, net_arch, activation_fn):
    """
    Adapted from test_custom_policy.py::test_custom_offpolicy (SAC and TD3 there, net_arch only): net_arch and
    activation_fn build the Q-network's layers.
    """
    policy_kwargs = dict(net_arch=net_arch, activation_fn=activation_fn)
    model = make_model(model_class, "MlpPolicy", cartpole(), policy_kwargs=policy_kwargs, learning_starts=100, train_freq=2)
    model.learn(128)
    for q_net in (model.q_net, model.q_net_target):
        layers = list(q_net.q_net)
        assert [layer.out_features for layer in layers if isinstance(layer, nn.Linear)] == [*net_arch, 2]
        assert sum(isinstance(layer, activation_fn) for layer in layers) == len(net_arch)


# ====================================================================== test_deterministic.py
@with_model_class
def test_deterministic_training_common(model_class):
    """test_deterministic.py::test_deterministic_training_common: two runs with the same seed act and earn alike."""
    results: list[list[Any]] = [[], []]
    rewards: list[list[Any]] = [[], []]
    kwargs = dict(policy_kwargs=dict(net_arch=[64]), learning_starts=100, target_update_interval=100)
    for run in range(2):
        model = make_model(model_class, "MlpPolicy", cartpole(), seed=0, **kwargs)
        model.learn(200)  # SB3's 500: 200 steps take TD steps (after learning_starts) and update the target as well
        env = model.get_env()
        obs = env.reset()
        for _ in range(100):
            action, _ = model.predict(obs, deterministic=False)
            obs, reward, _, _ = env.step(action)
            results[run].append(action)
            rewards[run].append(reward)
    assert sum(results[0]) == sum(results[1]), results
    assert sum(rewards[0]) == sum(rewards[1]), rewards


# ====================================================================== test_dict_env.py
class DummyDictEnv(gym.Env):
    """
    SB3's DummyDictEnv of test_dict_env.py with DQN's Discrete(3) actions: random Dict observations (an image, channel
    first or last, a vector and a Discrete; optionally a nested Dict; or the vector only), reward 0, no end of its own.
    """

    metadata = {"render_modes": ["human"]}

    def __init__(self, channel_last: bool = False, nested_dict_obs: bool = False, vec_only: bool = False) -> None:
        super().__init__()
        self.action_space = spaces.Discrete(3)
        vector = spaces.Box(low=-1, high=1, shape=(2,), dtype=np.float32)
        if vec_only:
            self.observation_space = spaces.Dict({"vec": vector})
        else:
            image_shape = (36, 36, 1) if channel_last else (1, 36, 36)
            self.observation_space = spaces.Dict(
                {
                    "img": spaces.Box(low=0, high=255, shape=image_shape, dtype=np.uint8),
                    "vec": vector,
                    "discrete": spaces.Discrete(4),
                }
            )
        if nested_dict_obs:
            self.observation_space.spaces["nested-dict"] = spaces.Dict({"nested-dict-discrete": spaces.Discrete(4)})

    def seed(self, seed: int | None = None) -> None:
        if seed is not None:
            self.observation_space.seed(seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        self.seed(seed)
        return self.observation_space.sample(), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        return self.observation_space.sample(), 0.0, False, False, {}


def _dict_kwargs(buffer_size: int, features: int, **kwargs: Any) -> dict[str, Any]:
    policy_kwargs = dict(net_arch=[features], features_extractor_kwargs=dict(cnn_output_dim=features))
    return dict(buffer_size=buffer_size, policy_kwargs=policy_kwargs, **kwargs)


@with_model_class
def test_consistency(model_class):
    """test_dict_env.py::test_consistency: a Dict of one vector (MultiInputPolicy) acts as the flat vector (MlpPolicy)."""
    dict_env = DummyDictEnv(vec_only=True)
    dict_env.seed(10)
    dict_env = gym.wrappers.TimeLimit(dict_env, 100)
    flat_env = gym.wrappers.FlattenObservation(dict_env)
    obs, _ = dict_env.reset()
    kwargs = dict(buffer_size=100, train_freq=8, gradient_steps=1, learning_starts=0, policy_kwargs=dict(net_arch=[8, 8]))

    dict_model = make_model(model_class, "MultiInputPolicy", OneTaskFamily(dict_env), gamma=0.5, seed=1, **kwargs)
    action_before_learning_1, _ = dict_model.predict(obs, deterministic=True)
    dict_model.learn(total_timesteps=128)
    normal_model = make_model(model_class, "MlpPolicy", OneTaskFamily(flat_env), gamma=0.5, seed=1, **kwargs)
    action_before_learning_2, _ = normal_model.predict(obs["vec"], deterministic=True)
    normal_model.learn(total_timesteps=128)

    action_1, _ = dict_model.predict(obs, deterministic=True)
    action_2, _ = normal_model.predict(obs["vec"], deterministic=True)
    assert np.allclose(action_before_learning_1, action_before_learning_2)
    assert np.allclose(action_1, action_2)


@with_model_class
@pytest.mark.parametrize("channel_last", [False, True])
def test_dict_spaces(model_class, channel_last):
    """test_dict_env.py::test_dict_spaces: mixed Dict observations (image + vector + discrete) with MultiInputPolicy."""
    env = gym.wrappers.TimeLimit(DummyDictEnv(channel_last=channel_last), 100)
    kwargs = _dict_kwargs(250, 16, train_freq=8, gradient_steps=1, learning_starts=0)
    model = make_model(model_class, "MultiInputPolicy", OneTaskFamily(env), gamma=0.5, seed=1, **kwargs)
    model.learn(total_timesteps=128)
    evaluate_policy(model, env, n_eval_episodes=SMOKE_EVAL_EPISODES, warn=False)


@with_model_class
def test_dict_multiprocessing(model_class):
    """test_dict_env.py::test_multiprocessing: Dict observations from a SubprocVecEnv of 2 envs."""

    def make_env() -> gym.Env:
        return OneTaskFamily(gym.wrappers.TimeLimit(DummyDictEnv(), 50))

    env = make_vec_env(make_env, n_envs=2, vec_env_cls=SubprocVecEnv, vec_env_kwargs=SUBPROCESS_KWARGS)
    try:
        model = make_model(model_class, "MultiInputPolicy", env, gamma=0.5, seed=1, **_dict_kwargs(500, 16, train_freq=5))
        model.learn(total_timesteps=128)
    finally:
        env.close()


@with_model_class
@pytest.mark.parametrize("channel_last", [False, True])
def test_dict_vec_framestack(model_class, channel_last):
    """test_dict_env.py::test_dict_vec_framestack: Dict observations through VecFrameStack, per-key channel order."""
    channels_order = {"vec": None, "img": "last" if channel_last else "first"}
    env = DummyVecEnv(
        [lambda: OneTaskFamily(SimpleMultiObsEnv(random_start=True, discrete_actions=True, channel_last=channel_last))]
    )
    env = VecFrameStack(env, n_stack=3, channels_order=channels_order)
    kwargs = _dict_kwargs(64, 8, train_freq=8, gradient_steps=1, learning_starts=0)
    model = make_model(model_class, "MultiInputPolicy", env, gamma=0.5, seed=1, **kwargs)
    if model_class is MetaDQN:
        # buffer_size=64 holds less than a query episode of SimpleMultiObsEnv (101 steps): the query keeps its
        # transitions apart, so the support's buffer alone is bounded by it, as a DQN's is.
        theta = deepcopy(model.q_net.state_dict())
    model.learn(total_timesteps=128)
    assert_num_timesteps(model, 128)  # our addition
    if model_class is MetaDQN:
        assert model._n_updates >= 1  # meta-updates applied to θ
        assert any(not th.equal(value, model.q_net.state_dict()[name]) for name, value in theta.items())
    evaluate_policy(model, env, n_eval_episodes=SMOKE_EVAL_EPISODES, warn=False)


@with_model_class
def test_dict_vec_normalize(model_class):
    """test_dict_env.py::test_vec_normalize: Dict observations through VecNormalize of one key, DQN's default policy_kwargs."""
    env = DummyVecEnv([lambda: OneTaskFamily(gym.wrappers.TimeLimit(DummyDictEnv(), 100))])
    env = VecNormalize(env, norm_obs_keys=["vec"])
    kwargs = dict(buffer_size=100, train_freq=8, gradient_steps=1, learning_starts=0)
    model = make_model(model_class, "MultiInputPolicy", env, gamma=0.5, seed=1, **kwargs)
    model.learn(total_timesteps=128)
    evaluate_policy(model, env, n_eval_episodes=SMOKE_EVAL_EPISODES, warn=False)


@with_model_class
def test_dict_nested(model_class):
    """Adapted from test_dict_env.py::test_dict_nested (PPO there): nested Dict observations raise NotImplementedError."""
    with pytest.raises(NotImplementedError):
        make_model(model_class, "MultiInputPolicy", OneTaskFamily(DummyDictEnv(nested_dict_obs=True)), buffer_size=100)


# ====================================================================== test_her.py
def _bit_flipping(n_bits: int = 4, image_obs_space: bool = False) -> BitFlippingEnv:
    return BitFlippingEnv(n_bits=n_bits, continuous=False, image_obs_space=image_obs_space)


@with_model_class
@pytest.mark.parametrize("image_obs_space", [True, False])
def test_her(model_class, image_obs_space):
    """test_her.py::test_her: HerReplayBuffer (future goals, copy_info_dict) on BitFlippingEnv, vector or image obs."""
    env = make_vec_env(lambda: _bit_flipping(image_obs_space=image_obs_space), 1, wrapper_class=OneTaskFamily)
    model = make_model(
        model_class,
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=2, goal_selection_strategy="future", copy_info_dict=True),
        train_freq=4,
        gradient_steps=1,
        policy_kwargs=dict(net_arch=[64]),
        learning_starts=100,
        buffer_size=200,  # SB3's 2e4: any size that holds the 150 steps gives the same run
    )
    # MetaDQN: SB3's 150 steps would be some 20 meta-epochs of two episodes of at most 4 steps, none past
    # learning_starts, each running the same code: a few of them run it.
    model.learn(total_timesteps=150 if model_class is DQN else 24)
    evaluate_policy(model, Monitor(_bit_flipping(image_obs_space=image_obs_space)))


@with_model_class
@pytest.mark.parametrize("image_obs_space", [True, False])
def test_her_multiprocessing(model_class, image_obs_space):
    """test_her.py::test_multiprocessing: HerReplayBuffer with a SubprocVecEnv of 2 envs."""
    env = make_vec_env(
        lambda: _bit_flipping(image_obs_space=image_obs_space),
        n_envs=2,
        vec_env_cls=SubprocVecEnv,
        vec_env_kwargs=SUBPROCESS_KWARGS,
        wrapper_class=OneTaskFamily,
    )
    try:
        # buffer_size: SB3's 2e4; any size that holds the 150 steps gives the same run.
        model = make_model(
            model_class, "MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer, buffer_size=400, train_freq=4
        )
        model.learn(total_timesteps=150 if model_class is DQN else 24)  # MetaDQN: a few meta-epochs, as in test_her
    finally:
        env.close()


@with_model_class
def test_her_save_load(tmp_path, model_class):
    """test_her.py::test_save_load (use_sde=False: SB3 skips gSDE for DQN): HER models saved and loaded with 2 envs."""
    n_envs = 2
    env = make_vec_env(_bit_flipping, n_envs, wrapper_class=OneTaskFamily)
    model = make_model(
        model_class,
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=2, goal_selection_strategy="future"),
        verbose=0,
        tau=0.05,
        batch_size=128,
        learning_rate=0.001,
        policy_kwargs=dict(net_arch=[64]),
        buffer_size=400,  # SB3's 1e5: any size that holds the steps (150 per learn) gives the same run
        gamma=0.98,
        gradient_steps=n_envs,
        train_freq=4,
        learning_starts=100,
    )
    model.learn(total_timesteps=150)
    env.reset()
    observations = env.step(np.array([env.action_space.sample() for _ in range(n_envs)]))[0]

    params = deepcopy(model.policy.state_dict())
    model.policy.load_state_dict(randomize_state_dict(params))
    new_params = model.policy.state_dict()
    for key in params:
        assert not th.allclose(params[key], new_params[key])
    params = new_params
    selected_actions, _ = model.predict(observations, deterministic=True)
    model.save(tmp_path / "test_save.zip")
    del model

    custom_objects = dict(learning_rate=2e-5, dummy=1.0)
    model_ = model_class.load(str(tmp_path / "test_save.zip"), env=env, custom_objects=custom_objects, verbose=2)
    assert model_.verbose == 2
    assert model_.learning_rate == custom_objects["learning_rate"]
    assert not hasattr(model_, "dummy")

    model = model_class.load(str(tmp_path / "test_save.zip"), env=env)
    for key, value in model.policy.state_dict().items():
        assert th.allclose(params[key], value)
    new_selected_actions, _ = model.predict(observations, deterministic=True)
    assert np.allclose(selected_actions, new_selected_actions, 1e-4)
    model.learn(total_timesteps=150)

    model = model_class.load(str(tmp_path / "test_save.zip"), env=env, verbose=3, learning_rate=2.0)
    assert model.learning_rate == 2.0
    assert model.verbose == 3


@with_model_class
def test_performance_her(model_class):
    """test_her.py::test_performance_her (n_bits=10): DQN + HER solves BitFlippingEnv, over 90% training success."""
    n_envs = 2
    env = make_vec_env(lambda: _bit_flipping(n_bits=10), n_envs, wrapper_class=OneTaskFamily)
    model = make_model(
        model_class,
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=5, goal_selection_strategy="future"),
        verbose=1,
        learning_rate=2e-3,
        train_freq=1,
        gradient_steps=n_envs,
        learning_starts=20,
        exploration_final_eps=0.02,
        target_update_interval=100,
        seed=0,
        batch_size=32,
        buffer_size=2000,  # SB3's 1e5: any size that holds the 1500 steps gives the same run
        stats_window_size=50,
    )
    if model_class is MetaDQN:
        # By design: learn meta-trains θ (two meta-epochs of 40 steps here); the policy that solves the task is the
        # adapted learner, a plain SB3 DQN from θ, trained with SB3's budget and learning rate. At this budget the
        # threshold depends on the start, for DQN as well: DQN reaches 0.98 from seed 0 (0.62, 0.24, 0.72 from seeds 1
        # to 3), the adapted learner 0.90, 0.98, 0.82 from θ after 1, 2, 3 meta-epochs.
        model.learn(total_timesteps=80, log_interval=50)
        model = model.adapt(env, total_timesteps=1500, learning_rate=2e-3)
    else:
        model.learn(total_timesteps=1500, log_interval=50)
    assert np.mean(model.ep_success_buffer) > 0.90


# ====================================================================== test_identity.py
@with_model_class
def test_discrete_identity(model_class):
    """
    test_identity.py::test_discrete with IdentityEnv (Discrete observations); SB3 returns early for DQN on its
    MultiDiscrete and MultiBinary identity envs, whose actions are not DQN's.
    """
    env = IdentityEnv(4)
    vec_env = DummyVecEnv([lambda: OneTaskFamily(env)])
    model = make_model(model_class, "MlpPolicy", vec_env, gamma=0.4, learning_rate=0.002, seed=3, learning_starts=0)
    solver = model
    if model_class is MetaDQN:
        # By design: learn meta-trains θ (one meta-epoch here); the policy that solves the task is the adapted
        # learner, a plain SB3 DQN from θ, trained with SB3's budget and learning rate.
        model.learn(100)
        solver = model.adapt(vec_env, total_timesteps=1200, learning_rate=0.002)
    else:
        model.learn(1200)
    evaluate_policy(solver, vec_env, n_eval_episodes=20, reward_threshold=90, warn=False)
    obs, _ = env.reset()
    assert np.shape(model.predict(obs)[0]) == np.shape(obs)


# ====================================================================== test_n_step_replay.py
@with_model_class
def test_n_step_run(model_class):
    """test_n_step_replay.py::test_run: n_steps=3 builds an NStepReplayBuffer with the model's gamma; 2 envs."""
    env = make_vec_env("CartPole-v1", n_envs=2, wrapper_class=OneTaskFamily)
    gamma = 0.989
    model = make_model(
        model_class,
        "MlpPolicy",
        env,
        train_freq=4,
        n_steps=3,
        policy_kwargs=dict(net_arch=[64]),
        learning_starts=100,
        buffer_size=int(2e4),
        gamma=gamma,
    )
    buffer_model = model
    if model_class is MetaDQN:
        # By design: no shared replay buffer; the n-step buffer SB3 builds is the adapted learner's (a plain DQN).
        assert model.replay_buffer is None
        buffer_model = model.adapt(env, n_episodes=1)
    assert isinstance(buffer_model.replay_buffer, NStepReplayBuffer)
    assert buffer_model.replay_buffer.n_steps == 3
    assert buffer_model.replay_buffer.gamma == gamma
    model.learn(total_timesteps=150)


@needs_sb3_2_9
@with_model_class
@pytest.mark.parametrize("replay_buffer_class", [ReplayBuffer, NStepReplayBuffer])
def test_n_steps_warns_with_custom_replay_buffer_class(model_class, replay_buffer_class):
    """Adapted from test_n_step_replay.py::test_n_steps_warns_with_custom_replay_buffer_class (SAC there)."""
    with pytest.warns(UserWarning, match="n_steps=3"):
        model = make_model(
            model_class, "MlpPolicy", cartpole(), n_steps=3, buffer_size=200, replay_buffer_class=replay_buffer_class
        )
    if model_class is MetaDQN:
        # By design: no shared replay buffer; the buffer of the user's class is the adapted learner's (a plain DQN).
        assert model.replay_buffer is None
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*n_steps=3", category=UserWarning)  # SB3's, again, for it
            model = model.adapt(model.get_env(), n_episodes=1)
    assert type(model.replay_buffer) is replay_buffer_class  # the user's class, untouched by n_steps


@needs_sb3_2_9
@with_model_class
@pytest.mark.parametrize("replay_buffer_class", [None, DictReplayBuffer, HerReplayBuffer])
def test_n_steps_with_dict_obs(model_class, replay_buffer_class):
    """Adapted from test_n_step_replay.py::test_n_steps_with_dict_obs (SAC there): no n-step returns for Dict observations."""
    env = OneTaskFamily(_bit_flipping())
    if replay_buffer_class is None:
        with pytest.raises(AssertionError, match="Dict observation spaces"):
            make_model(model_class, "MultiInputPolicy", env, n_steps=3, buffer_size=200)
    else:
        with pytest.warns(UserWarning, match="n_steps=3"):
            make_model(
                model_class, "MultiInputPolicy", env, n_steps=3, buffer_size=200, replay_buffer_class=replay_buffer_class
            )


@with_model_class
def test_n_steps_custom_class_no_warnings(model_class):
    """Adapted from test_n_step_replay.py::test_n_steps_custom_class_no_warnings (SAC there)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = make_model(
            model_class,
            "MlpPolicy",
            cartpole(),
            buffer_size=200,
            replay_buffer_class=NStepReplayBuffer,
            replay_buffer_kwargs={"n_steps": 4, "gamma": 0.95},  # not NStepReplayBuffer's defaults (3, 0.99)
        )
        if model_class is MetaDQN:
            # By design: no shared replay buffer; the user's buffer is the adapted learner's (a plain DQN).
            assert model.replay_buffer is None
            model = model.adapt(model.get_env(), n_episodes=1)
        assert isinstance(model.replay_buffer, NStepReplayBuffer)
        assert model.replay_buffer.n_steps == 4
        assert model.replay_buffer.gamma == 0.95
        make_model(model_class, "MlpPolicy", cartpole(), buffer_size=200, replay_buffer_class=ReplayBuffer)


# ====================================================================== test_predict.py
@with_model_class
def test_auto_wrap(model_class):
    """test_predict.py::test_auto_wrap: a gym.Env is wrapped into a VecEnv."""
    model = make_model(model_class, "MlpPolicy", cartpole())
    assert isinstance(model.get_env(), VecEnv)  # our addition: what the wrapping gives
    model.learn(100)


@with_model_class
@pytest.mark.parametrize("device", ["cpu", "cuda", "auto"])
def test_predict(model_class, device):
    """
    test_predict.py::test_predict on CartPole-v1 (SB3 returns early for DQN on Pendulum-v1): the device, predict on one
    and on vectorized observations, and ε-greedy predict (deterministic=False) with exploration_rate=1.
    """
    if device == "cuda" and not th.cuda.is_available():
        pytest.skip("CUDA not available")
    model = make_model(model_class, "MlpPolicy", cartpole(), device=device)
    assert get_device(device).type == model.policy.device.type

    env = gym.make("CartPole-v1")
    vec_env = DummyVecEnv([lambda: gym.make("CartPole-v1"), lambda: gym.make("CartPole-v1")])
    obs, _ = env.reset()
    vec_env_obs = vec_env.reset()
    for exploration_rate, deterministic in ((None, True), (1.0, False)):
        if exploration_rate is not None:
            model.exploration_rate = exploration_rate
        action, _ = model.predict(obs, deterministic=deterministic)
        assert isinstance(action, np.ndarray)
        assert action.shape == env.action_space.shape
        assert env.action_space.contains(action)
        action, _ = model.predict(vec_env_obs, deterministic=deterministic)
        assert isinstance(action, np.ndarray)
        assert action.shape[0] == vec_env_obs.shape[0]


@with_model_class
def test_dqn_epsilon_greedy(model_class):
    """test_predict.py::test_dqn_epsilon_greedy: ε-greedy predict on Discrete observations."""
    env = IdentityEnv(2)
    model = make_model(model_class, "MlpPolicy", OneTaskFamily(env))
    model.exploration_rate = 1.0
    obs, _ = env.reset()
    action, _ = model.predict(obs, deterministic=False)
    assert env.action_space.contains(action)


@with_model_class
def test_mixing_gym_vecenv_api(model_class):
    """Adapted from test_predict.py::test_mixing_gym_vecenv_api (PPO there): predict on reset()'s (obs, info) tuple."""
    env = cartpole()
    model = make_model(model_class, "MlpPolicy", env, buffer_size=100)
    wrong_obs = env.reset()
    with pytest.raises(ValueError, match=r"mixing Gym API"):
        model.predict(wrong_obs)


# ====================================================================== test_run.py
@with_model_class
def test_dqn(model_class):
    """test_run.py::test_dqn: a simple run."""
    model = make_model(
        model_class,
        "MlpPolicy",
        cartpole(),
        policy_kwargs=dict(net_arch=[64, 64]),
        learning_starts=100,
        buffer_size=500,
        learning_rate=3e-4,
        verbose=1,
    )
    model.learn(total_timesteps=200)


@with_model_class
def test_offpolicy_multi_env(model_class):
    """test_run.py::test_offpolicy_multi_env: 2 envs with time limits; gradient_steps=-1 trains once per transition."""

    def make_env() -> gym.Env:
        return gym.wrappers.TimeLimit(gym.make("CartPole-v1"), 50)  # the timeout handling runs

    env = make_vec_env(make_env, n_envs=2, wrapper_class=OneTaskFamily)
    kwargs = dict(policy_kwargs=dict(net_arch=[64]), buffer_size=10000, verbose=0)
    model = make_model(model_class, "MlpPolicy", env, learning_starts=100, train_freq=5, **kwargs)
    model.learn(total_timesteps=150)

    train_freq = 3
    model = make_model(model_class, "MlpPolicy", env, learning_starts=0, train_freq=train_freq, gradient_steps=-1, **kwargs)
    model.learn(total_timesteps=train_freq)
    n_updates = model.logger.name_to_value["train/n_updates"]
    if model_class is MetaDQN:
        assert n_updates >= train_freq * env.num_envs  # by design: learn runs whole meta-epochs, more transitions
    else:
        assert n_updates == train_freq * env.num_envs


@with_model_class
def test_warn_dqn_multi_env(model_class):
    """test_run.py::test_warn_dqn_multi_env: more envs than target_update_interval warns."""
    with pytest.warns(UserWarning, match=r"The number of environments used is greater"):
        make_model(
            model_class,
            "MlpPolicy",
            make_vec_env("CartPole-v1", n_envs=2, wrapper_class=OneTaskFamily),
            buffer_size=100,
            target_update_interval=1,
        )


@with_model_class
@pytest.mark.parametrize("train_freq", [4, (4, "step"), (1, "episode")], ids=["4", "4-step", "1-episode"])
def test_train_freq(tmp_path, model_class, train_freq):
    """Adapted from test_run.py::test_train_freq (SAC there): train_freq as steps or (n, unit), kept by save and load."""
    model = make_model(
        model_class,
        "MlpPolicy",
        cartpole(),
        policy_kwargs=dict(net_arch=[64, 64]),
        learning_starts=100,
        buffer_size=10000,
        verbose=1,
        train_freq=train_freq,
    )
    model.learn(total_timesteps=150)
    model.save(tmp_path / "test_save.zip")
    env = model.get_env()
    model = model_class.load(tmp_path / "test_save.zip", env=env)
    model.learn(total_timesteps=150)
    model = model_class.load(tmp_path / "test_save.zip", train_freq=train_freq, env=env)
    model.learn(total_timesteps=150)


@with_model_class
@pytest.mark.parametrize("train_freq", ["4", ("1", "episode"), "non_sense", (1, "close")], ids=str)
def test_train_freq_fail(model_class, train_freq):
    """Adapted from test_run.py::test_train_freq_fail (SAC there): a malformed train_freq raises ValueError."""
    with pytest.raises(ValueError):
        model = make_model(
            model_class, "MlpPolicy", cartpole(), learning_starts=100, buffer_size=10000, verbose=1, train_freq=train_freq
        )
        model.learn(total_timesteps=250)


# ====================================================================== test_spaces.py
BOX_SPACE_FLOAT32 = spaces.Box(low=-1, high=1, shape=(2,), dtype=np.float32)
BOX_SPACE_FLOAT64 = spaces.Box(low=-1, high=1, shape=(2,), dtype=np.float64)


class SpacesEnv(gym.Env):
    """SB3's DummyEnv of test_spaces.py: random observations of the given space, reward 0, no end of its own."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        super().__init__()
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        if seed is not None:
            super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        return self.observation_space.sample(), 0.0, False, False, {}


@with_model_class
@pytest.mark.parametrize(
    "observation_space",
    [spaces.MultiDiscrete([4, 3]), spaces.MultiBinary(8), spaces.MultiBinary((3, 2))],
    ids=["MultiDiscrete", "MultiBinary", "MultiBinary-2d"],
)
def test_identity_spaces(model_class, observation_space):
    """test_spaces.py::test_identity_spaces: MultiDiscrete and MultiBinary observations (DQN's actions: Discrete(4))."""
    env = gym.wrappers.TimeLimit(SpacesEnv(deepcopy(observation_space), spaces.Discrete(4)), max_episode_steps=100)
    model = make_model(model_class, "MlpPolicy", OneTaskFamily(env), gamma=0.5, seed=1, policy_kwargs=dict(net_arch=[64]))
    model.learn(total_timesteps=200)  # SB3's 500: 200 steps go past learning_starts (100) and train as well
    evaluate_policy(model, env, n_eval_episodes=SMOKE_EVAL_EPISODES, warn=False)


ACTION_SPACE_ENVS = {
    "Pendulum-v1": lambda: gym.make("Pendulum-v1"),
    "CartPole-v1": lambda: gym.make("CartPole-v1"),
    "MultidimensionalAction": lambda: SpacesEnv(BOX_SPACE_FLOAT32, spaces.Box(low=-1, high=1, shape=(2, 2), dtype=np.float32)),
}


@with_model_class
@pytest.mark.parametrize("env_name", list(ACTION_SPACE_ENVS))
def test_action_spaces(model_class, env_name):
    """test_spaces.py::test_action_spaces: Discrete actions only; any other action space raises AssertionError."""
    env = OneTaskFamily(ACTION_SPACE_ENVS[env_name]())
    if env_name == "CartPole-v1":
        make_model(model_class, "MlpPolicy", env)
    else:
        with pytest.raises(AssertionError):
            make_model(model_class, "MlpPolicy", env)


@with_model_class
def test_discrete_obs_space(model_class):
    """test_spaces.py::test_discrete_obs_space: Taxi's Discrete observations, 2 envs (Taxi-v4 where v3 is deprecated)."""
    env_id = "Taxi-v3" if "Taxi-v3" in gym.registry else "Taxi-v4"
    env = make_vec_env(env_id, n_envs=2, seed=0, wrapper_class=OneTaskFamily)
    make_model(model_class, "MlpPolicy", env, buffer_size=1000, learning_starts=100).learn(256)


@with_model_class
@pytest.mark.parametrize(
    "observation_space",
    [
        BOX_SPACE_FLOAT32,
        BOX_SPACE_FLOAT64,
        spaces.Dict({"a": BOX_SPACE_FLOAT32, "b": BOX_SPACE_FLOAT32}),
        spaces.Dict({"a": BOX_SPACE_FLOAT32, "b": BOX_SPACE_FLOAT64}),
    ],
    ids=["Box32", "Box64", "Dict32", "Dict32-64"],
)
def test_float64_observation_space(model_class, observation_space):
    """
    Adapted from test_spaces.py::test_float64_action_space (SAC, TD3, PPO, DDPG, A2C there, whose Box actions DQN lacks):
    float32 and float64 Box observations, alone or in a Dict; predict's action has the action space's dtype.
    """
    env = gym.wrappers.TimeLimit(SpacesEnv(deepcopy(observation_space), spaces.Discrete(2)), max_episode_steps=200)
    policy = "MultiInputPolicy" if isinstance(observation_space, spaces.Dict) else "MlpPolicy"
    model = make_model(model_class, policy, OneTaskFamily(env), learning_starts=60, policy_kwargs=dict(net_arch=[12]))
    model.learn(64)
    initial_obs, _ = env.reset()
    action, _ = model.predict(initial_obs, deterministic=False)
    assert action.dtype == env.action_space.dtype


# ====================================================================== test_train_eval_mode.py
class FlattenBatchNormDropoutExtractor(BaseFeaturesExtractor):
    """SB3's features extractor of test_train_eval_mode.py: flatten, then batch normalization and dropout."""

    def __init__(self, observation_space: gym.Space) -> None:
        super().__init__(observation_space, get_flattened_obs_dim(observation_space))
        self.flatten = nn.Flatten()
        self.batch_norm = nn.BatchNorm1d(self._features_dim)
        self.dropout = nn.Dropout(0.5)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.dropout(self.batch_norm(self.flatten(observations)))


BATCH_NORM_KWARGS = dict(policy_kwargs=dict(net_arch=[16, 16], features_extractor_class=FlattenBatchNormDropoutExtractor))


def dqn_batch_norm_stats(model: DQN) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """The batch norm's bias and running mean of the Q-network, then of the target network."""
    online = model.policy.q_net.features_extractor.batch_norm
    target = model.policy.q_net_target.features_extractor.batch_norm
    return online.bias.clone(), online.running_mean.clone(), target.bias.clone(), target.running_mean.clone()


@with_model_class
def test_dqn_train_with_batch_norm(model_class):
    """
    test_train_eval_mode.py::test_dqn_train_with_batch_norm: training moves the batch norm's weights and statistics;
    with tau=0 the target's weights stay, but its running statistics are copied.
    """
    model = make_model(
        model_class,
        "MlpPolicy",
        cartpole(),
        learning_starts=0,
        seed=1,
        tau=0.0,
        target_update_interval=100,
        **BATCH_NORM_KWARGS,
    )
    bias_before, running_mean_before, target_bias_before, target_running_mean_before = dqn_batch_norm_stats(model)
    model.learn(total_timesteps=200)
    model.target_update_interval = 1  # force the copy of the statistics
    model._on_step()
    bias_after, running_mean_after, target_bias_after, target_running_mean_after = dqn_batch_norm_stats(model)

    assert not th.isclose(bias_before, bias_after).all()
    assert not th.isclose(running_mean_before, running_mean_after).all()
    if model_class is MetaDQN:
        assert th.isclose(bias_after, target_bias_after).all()  # by design: target = θ after a meta-update
    else:
        assert th.isclose(bias_before, target_bias_after).all()  # no weight update of the target
        assert th.isclose(target_bias_before, target_bias_after).all()
    assert th.isclose(running_mean_before, target_running_mean_before).all()
    assert th.isclose(running_mean_after, target_running_mean_after).all()  # copied even with tau=0


@with_model_class
def test_offpolicy_collect_rollout_batch_norm(model_class):
    """test_train_eval_mode.py::test_offpolicy_collect_rollout_batch_norm: collecting (gradient_steps=0) leaves batch norm."""
    model = make_model(
        model_class, "MlpPolicy", cartpole(), learning_starts=10, seed=1, gradient_steps=0, train_freq=1, **BATCH_NORM_KWARGS
    )
    before = dqn_batch_norm_stats(model)
    model.learn(total_timesteps=100)
    if model_class is MetaDQN:
        # By design: gradient_steps=0 stops the inner TD steps, but the meta-update (FOMAML's query gradient) still
        # moves θ; the target network copies θ with its buffers, so its batch norm's running statistics are θ's.
        online = model.policy.q_net.features_extractor.batch_norm
        target = model.policy.q_net_target.features_extractor.batch_norm
        for name, value in online.state_dict().items():
            assert th.equal(value, target.state_dict()[name]), name
        assert all(th.isfinite(param).all() for param in model.policy.parameters())
    else:
        for param_before, param_after in zip(before, dqn_batch_norm_stats(model), strict=True):
            assert th.isclose(param_before, param_after).all()


@with_model_class
def test_predict_with_dropout_batch_norm(model_class):
    """test_train_eval_mode.py::test_predict_with_dropout_batch_norm on CartPole-v1: predict is in eval mode, repeatable."""
    model = make_model(model_class, "MlpPolicy", cartpole(), verbose=1, seed=1, learning_starts=0, **BATCH_NORM_KWARGS)
    before = dqn_batch_norm_stats(model)
    observation = model.get_env().reset()
    first_prediction, _ = model.predict(observation, deterministic=True)
    for _ in range(5):
        prediction, _ = model.predict(observation, deterministic=True)
        np.testing.assert_allclose(first_prediction, prediction)
    for param_before, param_after in zip(before, dqn_batch_norm_stats(model), strict=True):
        assert th.isclose(param_before, param_after).all()


# ====================================================================== test_utils.py
@with_model_class
def test_is_vectorized_observation(model_class):
    """test_utils.py::test_is_vectorized_observation: the policy tells single from vectorized observations, per space."""
    policy = make_model(model_class, "MlpPolicy", cartpole(), buffer_size=100).policy

    box_space = spaces.Box(-1, 1, shape=(2,))
    box_obs = np.ones((1, *box_space.shape))
    policy.observation_space = box_space
    assert policy.is_vectorized_observation(box_obs)
    assert not policy.is_vectorized_observation(np.ones(box_space.shape))

    discrete_space = spaces.Discrete(2)
    policy.observation_space = discrete_space
    assert not policy.is_vectorized_observation(np.ones((), dtype=np.int8))

    policy.observation_space = spaces.Dict({"box": box_space, "discrete": discrete_space})
    assert policy.is_vectorized_observation({"box": box_obs, "discrete": np.ones((3,), dtype=np.int8)})
    assert not policy.is_vectorized_observation({"box": np.ones(box_space.shape), "discrete": np.ones((), dtype=np.int8)})

    # Image spaces are channel first (SB3 transposes them), the observation may come channel last.
    image_space = spaces.Box(low=0, high=255, shape=(3, 32, 32), dtype=np.uint8)
    image_channel_first = image_space.sample()
    image_channel_last = np.transpose(image_channel_first, (1, 2, 0))
    policy.observation_space = image_space
    assert not policy.is_vectorized_observation(image_channel_first)
    assert not policy.is_vectorized_observation(image_channel_last)
    assert policy.is_vectorized_observation(image_channel_first[np.newaxis])
    assert policy.is_vectorized_observation(image_channel_last[np.newaxis])


# ====================================================================== test_logger.py
class TimeDelayEnv(gym.Env):
    """SB3's env for FPS logging: every step sleeps ``delay`` seconds and ends the episode."""

    def __init__(self, delay: float = 0.01) -> None:
        super().__init__()
        self.delay = delay
        self.observation_space = spaces.Box(low=-20.0, high=20.0, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        time.sleep(self.delay)
        return self.observation_space.sample(), 0.0, True, False, {}


class InMemoryLogger(Logger):
    """A logger that keeps its key/value pairs in memory and writes nothing."""

    def __init__(self) -> None:
        super().__init__("", [])

    def dump(self, step: int = 0) -> None:
        pass


@with_model_class
def test_fps_logger(model_class):
    """test_logger.py::test_fps_logger: time/fps is right, and its count restarts at each learn."""
    logger = InMemoryLogger()
    max_fps = 1000
    model = make_model(model_class, "MlpPolicy", OneTaskFamily(TimeDelayEnv(1 / max_fps)), verbose=1)
    model.set_logger(logger)
    # By design: MetaDQN builds a fresh DQN learner per task per meta-epoch, so on 1-step episodes its fps is lower.
    min_fps = 10 if model_class is MetaDQN else max_fps / 10
    model.learn(100, log_interval=1)
    assert min_fps <= logger.name_to_value["time/fps"] <= max_fps
    model.learn(100, log_interval=1)
    assert min_fps <= logger.name_to_value["time/fps"] <= max_fps
    model.num_timesteps = 20_000  # the FPS count must restart at each learn
    model.learn(100, log_interval=1, reset_num_timesteps=False)
    assert min_fps <= logger.name_to_value["time/fps"] <= max_fps


@with_model_class
def test_fps_no_div_zero(model_class):
    """test_logger.py::test_fps_no_div_zero: a clock that stands still divides nothing by zero."""
    with mock.patch("time.time", lambda: 42.0), mock.patch("time.time_ns", lambda: 42.0):
        model = make_model(model_class, "MlpPolicy", cartpole())
        model.learn(total_timesteps=100)


@with_model_class
@pytest.mark.parametrize("stats_window_size", [1, 42])
def test_ep_buffers_stats_window_size(model_class, stats_window_size):
    """test_logger.py::test_ep_buffers_stats_window_size: stats_window_size sizes the episode info and success buffers."""
    model = make_model(model_class, "MlpPolicy", cartpole(), stats_window_size=stats_window_size)
    model.learn(total_timesteps=10)
    assert model.ep_info_buffer.maxlen == stats_window_size
    assert model.ep_success_buffer.maxlen == stats_window_size


# ====================================================================== test_vec_normalize.py
@with_model_class
def test_offpolicy_normalization(model_class):
    """
    Adapted from test_vec_normalize.py::test_offpolicy_normalization (SAC and TD3 on Pendulum there, CartPole here):
    get_vec_normalize_env follows set_env; learning through VecNormalize.
    """
    clip = dict(clip_obs=10.0, clip_reward=10.0)
    env = VecNormalize(one_task_vec_env(lambda: gym.make("CartPole-v1")), norm_obs=True, norm_reward=True, **clip)
    eval_env = VecNormalize(
        one_task_vec_env(lambda: gym.make("CartPole-v1")), training=False, norm_obs=True, norm_reward=False, **clip
    )
    model = make_model(model_class, "MlpPolicy", env, verbose=1, learning_starts=100, policy_kwargs=dict(net_arch=[64]))
    assert model.get_vec_normalize_env() is env
    model.set_env(eval_env)
    assert model.get_vec_normalize_env() is eval_env
    model.learn(total_timesteps=10)
    model.set_env(env)
    model.learn(total_timesteps=150)
    assert isinstance(model.get_vec_normalize_env(), VecNormalize)
