"""Tests of the non-learning baselines: their schedules, their moves and SB3's ``evaluate_policy``."""

import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from uav_aoi_env import BASELINES, MaxAgeFirstPolicy, RandomPolicy, RoundRobinPolicy, UavAoIEnv

HOVER = 4


def uav_cell(obs: np.ndarray) -> np.ndarray:
    return np.rint(obs[:2] * 10 - 0.5).astype(int)


def max_age_first_return_at_lambda_zero(num_devices: int, steps: int = 100) -> float:
    """Hand-computed return of max-age-first when the reward is minus the mean age (λ = 0)."""
    total = 0.0
    for k in range(1, num_devices + 1):
        # After k steps: k served devices have ages 1..k, the other D - k are all k + 1.
        total += (k * (k + 1) / 2 + (num_devices - k) * (k + 1)) / num_devices
    total += (steps - num_devices) * (num_devices + 1) / 2
    return -total


def test_hand_computed_return_helper():
    # 1.8 + 2.4 + 2.8 + 3 + 3 over the first 5 steps, then 95 steps at 3.
    assert max_age_first_return_at_lambda_zero(5) == pytest.approx(-298.0)


@pytest.mark.parametrize("num_devices", [5, 10])
def test_max_age_first_steady_state_aoi(num_devices):
    env = UavAoIEnv(num_devices=num_devices, tasks="paper-test")
    policy = MaxAgeFirstPolicy(env, seed=0)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        aois = []
        for _ in range(100):
            action, _ = policy.predict(obs)
            obs, _, _, _, info = env.step(action)
            aois.append(info["aoi"])
        assert aois[0] == pytest.approx((1 + 2 * (num_devices - 1)) / num_devices)
        # From step D on, the ages are a permutation of 1..D.
        assert all(aoi == (num_devices + 1) / 2 for aoi in aois[num_devices - 1 :])
        assert info["episode_mean_aoi"] == pytest.approx(-max_age_first_return_at_lambda_zero(num_devices) / 100)


def test_max_age_first_serves_the_oldest():
    env = UavAoIEnv(num_devices=5)
    policy = MaxAgeFirstPolicy(env, seed=0)
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        action, _ = policy.predict(obs)
        device = int(action) // 5
        assert obs[2 + device] == obs[2:].max()
        obs, *_ = env.step(action)


def test_max_age_first_breaks_ties_at_random():
    env = UavAoIEnv(num_devices=5)
    obs, _ = env.reset(seed=0)  # all ages equal
    first_choices = {int(MaxAgeFirstPolicy(env, seed=seed).predict(obs)[0]) // 5 for seed in range(20)}
    assert len(first_choices) > 1


@pytest.mark.parametrize("num_devices", [5, 10])
def test_max_age_first_flies_one_cell_toward_the_scheduled_device(num_devices):
    env = UavAoIEnv(num_devices=num_devices, tasks="paper-test")
    policy = MaxAgeFirstPolicy(env, seed=1)
    device_cells = np.floor(env.active_task.device_positions / 100.0).astype(int)
    obs, _ = env.reset(seed=2)
    hovers = 0
    for _ in range(100):
        action, _ = policy.predict(obs)
        device, move = divmod(int(action), 5)
        gap = device_cells[device] - uav_cell(obs)
        next_obs, *_ = env.step(action)
        new_gap = device_cells[device] - uav_cell(next_obs)
        if not gap.any():
            assert move == HOVER
            hovers += 1
        else:
            assert np.abs(new_gap).sum() == np.abs(gap).sum() - 1
            # Along the axis with the larger gap (x on ties).
            axis = 0 if abs(gap[0]) >= abs(gap[1]) else 1
            assert abs(new_gap[axis]) == abs(gap[axis]) - 1
        obs = next_obs
    assert hovers < 100


def test_max_age_first_hover_mode():
    env = UavAoIEnv(num_devices=5)
    policy = MaxAgeFirstPolicy(env, move="hover", seed=0)
    obs, _ = env.reset(seed=0)
    for _ in range(10):
        action, _ = policy.predict(obs)
        assert int(action) % 5 == HOVER
        obs, *_ = env.step(action)
    with pytest.raises(ValueError, match="move must be one of"):
        MaxAgeFirstPolicy(env, move="sideways")


@pytest.mark.parametrize("num_devices", [5, 10])
def test_round_robin_schedules_in_turn_and_restarts(num_devices):
    env = UavAoIEnv(num_devices=num_devices)
    policy = RoundRobinPolicy(env)
    obs, _ = env.reset(seed=0)
    devices = []
    for _ in range(2 * num_devices + 3):
        action, _ = policy.predict(obs)
        devices.append(int(action) // 5)
        assert int(action) % 5 == HOVER
        obs, *_ = env.step(action)
    assert devices == (list(range(num_devices)) * 3)[: 2 * num_devices + 3]
    obs, _ = env.reset(seed=1)
    action, _ = policy.predict(obs, episode_start=np.array([True]))
    assert int(action) // 5 == 0
    action, _ = policy.predict(obs, episode_start=np.array([False]))
    assert int(action) // 5 == 1


def test_round_robin_per_env_restarts():
    vec_env = DummyVecEnv([lambda: UavAoIEnv(num_devices=5) for _ in range(2)])
    policy = RoundRobinPolicy(vec_env)
    obs = vec_env.reset()
    for expected in range(3):
        actions, _ = policy.predict(obs, episode_start=np.array([expected == 0, expected == 0]))
        np.testing.assert_array_equal(actions // 5, [expected, expected])
    actions, _ = policy.predict(obs, episode_start=np.array([True, False]))
    np.testing.assert_array_equal(actions // 5, [0, 3])


def test_random_policy_is_seeded():
    env = UavAoIEnv(num_devices=5)
    obs, _ = env.reset(seed=0)

    def actions(seed):
        policy = RandomPolicy(env, seed=seed)
        return [int(policy.predict(obs)[0]) for _ in range(50)]

    assert actions(3) == actions(3)
    assert actions(3) != actions(4)
    assert all(0 <= a < 25 for a in actions(5))
    assert len(set(actions(5))) > 10


def test_predict_checks_the_observation_shape():
    env = UavAoIEnv(num_devices=5)
    with pytest.raises(ValueError, match="observation must have 7 entries"):
        RandomPolicy(env).predict(np.zeros(8, dtype=np.float32))


def test_baselines_need_a_uav_env():
    with pytest.raises(ValueError, match="env must"):
        RandomPolicy(object())


@pytest.mark.parametrize("name", sorted(BASELINES))
@pytest.mark.parametrize("num_devices", [5, 10])
def test_evaluate_policy_single_env(name, num_devices):
    env = Monitor(UavAoIEnv(num_devices=num_devices, tasks="paper-test"))
    policy = BASELINES[name](env, seed=0)
    env.reset(seed=0)
    mean_return, std_return = evaluate_policy(policy, env, n_eval_episodes=3)
    # Every step costs at least 1 (mean age) and at most A_max + λ * 5.053 mW at λ = 0.
    assert -100 * 30 <= mean_return <= -100
    assert np.isfinite(std_return)
    if name == "max-age-first":
        assert mean_return == pytest.approx(max_age_first_return_at_lambda_zero(num_devices))
        assert std_return == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_evaluate_policy_vec_env(name):
    vec_env = DummyVecEnv([lambda: Monitor(UavAoIEnv(num_devices=5, tasks="paper-test")) for _ in range(2)])
    pool = vec_env.get_attr("tasks")[0]
    vec_env.env_method("set_task", pool[3])  # λ = 300 on both envs
    vec_env.seed(0)
    policy = BASELINES[name](vec_env, seed=0)
    episode_aois = []

    def collect(locals_, _globals):
        if "episode_mean_aoi" in locals_["info"]:
            episode_aois.append(locals_["info"]["episode_mean_aoi"])

    returns, lengths = evaluate_policy(policy, vec_env, n_eval_episodes=4, return_episode_rewards=True, callback=collect)
    assert lengths == [100] * 4
    assert len(returns) == 4 and all(-3000 <= r <= -100 for r in returns)
    assert len(episode_aois) == 4
    if name == "max-age-first":
        # λ = 300 adds a power cost on top of the AoI-optimal age part, which stays at 298 / 100 per step.
        assert all(r < max_age_first_return_at_lambda_zero(5) for r in returns)
    if name == "random":
        assert all(aoi > 2.98 for aoi in episode_aois)
    else:
        # Round-robin from the first step serves the oldest device too, so both reach the optimum.
        assert episode_aois == pytest.approx([2.98] * 4)
