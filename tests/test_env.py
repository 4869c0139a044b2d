"""Tests of ``UavAoIEnv``: physics against hand-computed values, dynamics, the Gymnasium and task APIs."""

import importlib
import math
import pickle
import subprocess
import sys
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import DummyVecEnv

import uav_aoi_env
from uav_aoi_env import ENV_ID, UavAoIEnv, UavTask, db_to_linear, dbm_to_watts, paper_tasks, transmit_power

NORTH, EAST, SOUTH, WEST, HOVER = range(5)
# (2^(M/BW) - 1) * sigma^2 / g0 at the defaults: 31 * 1e-13 W / 1e-3, in W/m^2.
POWER_FACTOR = 31 * 1e-13 / 1e-3
DEFAULT_PHYSICS = dict(altitude=100.0, reference_gain=1e-3, noise_power=1e-13, packet_size=5e6, bandwidth=1e6)


def action(device: int, move: int) -> int:
    return 5 * device + move


def start_cell(obs: np.ndarray, n_cells: int = 10) -> tuple[int, int]:
    """The UAV's cell (i, j) decoded from the first two observation entries, (i + 0.5) / n_cells."""
    i, j = np.rint(obs[:2] * n_cells - 0.5).astype(int)
    return int(i), int(j)


def two_device_env(**kwargs) -> UavAoIEnv:
    task = UavTask(lam=1000.0, device_positions=[[250.0, 350.0], [750.0, 650.0]], weights=[1.0, 3.0])
    return UavAoIEnv(num_devices=2, tasks=[task], **kwargs)


def fly_to_corner(env: UavAoIEnv, device: int = 0) -> None:
    """Put the UAV in cell (0, 0): 9 moves west and 9 south reach it from any cell of a 10 x 10 grid."""
    for move in [WEST] * 9 + [SOUTH] * 9:
        env.step(action(device, move))
    np.testing.assert_array_equal(env._position(), [50.0, 50.0])


# ---------------------------------------------------------------------------------------------- physics
def test_unit_conversions():
    assert dbm_to_watts(-100.0) == pytest.approx(1e-13, rel=1e-12)
    assert dbm_to_watts(-90.0) == pytest.approx(1e-12, rel=1e-12)
    assert dbm_to_watts(30.0) == pytest.approx(1.0, rel=1e-12)
    assert dbm_to_watts(0.0) == pytest.approx(1e-3, rel=1e-12)
    assert db_to_linear(-30.0) == pytest.approx(1e-3, rel=1e-12)
    assert db_to_linear(0.0) == pytest.approx(1.0, rel=1e-12)
    assert db_to_linear(10.0) == pytest.approx(10.0, rel=1e-12)


def test_transmit_power_hand_values():
    # Directly below the UAV: 31 * 1e-13 / 1e-3 * 100^2 = 31 µW.
    assert transmit_power(0.0, **DEFAULT_PHYSICS) == pytest.approx(31e-6, rel=1e-12)
    # Corner cell centre (50, 50) to a device at (950, 950): 3.1e-9 * (2 * 900^2 + 100^2) = 5.053 mW.
    distance = math.hypot(900.0, 900.0)
    assert transmit_power(distance, **DEFAULT_PHYSICS) == pytest.approx(5.053e-3, rel=1e-12)
    distances = np.array([0.0, 100.0, 300.0])
    np.testing.assert_allclose(
        transmit_power(distances, **DEFAULT_PHYSICS), POWER_FACTOR * (distances**2 + 100.0**2), rtol=1e-12
    )


def test_env_power_hand_values():
    task = UavTask(lam=0.0, device_positions=[[950.0, 950.0], [50.0, 50.0]])
    env = UavAoIEnv(num_devices=2, tasks=[task])
    env.reset(seed=0)
    assert env.noise_power == pytest.approx(1e-13, rel=1e-12)
    assert env.reference_gain == pytest.approx(1e-3, rel=1e-12)
    assert env.power_at((50.0, 50.0), 0) == pytest.approx(5.053e-3, rel=1e-12)
    assert env.power_at((50.0, 50.0), 1) == pytest.approx(31e-6, rel=1e-12)
    # The same numbers come out of a step with the UAV in cell (0, 0).
    fly_to_corner(env)
    *_, info = env.step(action(0, HOVER))
    assert info["power"] == pytest.approx(5.053e-3, rel=1e-12)
    *_, info = env.step(action(1, HOVER))
    assert info["power"] == pytest.approx(31e-6, rel=1e-12)


def test_minus_90_dbm_multiplies_power_by_ten():
    task = UavTask(lam=0.0, device_positions=[[950.0, 950.0], [50.0, 50.0]])
    quiet = UavAoIEnv(num_devices=2, tasks=[task], noise_dbm=-100.0)
    loud = UavAoIEnv(num_devices=2, tasks=[task], noise_dbm=-90.0)
    assert loud.noise_power == pytest.approx(1e-12, rel=1e-12)
    for env in (quiet, loud):
        env.reset(seed=3)
    for position in [(50.0, 50.0), (450.0, 750.0), (950.0, 950.0)]:
        for device in (0, 1):
            assert loud.power_at(position, device) == pytest.approx(10.0 * quiet.power_at(position, device), rel=1e-12)
    assert loud.power_at((50.0, 50.0), 0) == pytest.approx(5.053e-2, rel=1e-12)


def test_physics_keywords_change_power():
    task = UavTask(lam=0.0, device_positions=[[50.0, 50.0]])
    env = UavAoIEnv(num_devices=1, tasks=[task], altitude=200.0, bandwidth=2e6, packet_size=4e6, channel_gain_db=-20.0)
    env.reset(seed=0)
    # (2^(4e6/2e6) - 1) * 1e-13 / 1e-2 * 200^2 = 3 * 1e-11 * 4e4 = 1.2e-6 W.
    assert env.power_at((50.0, 50.0), 0) == pytest.approx(1.2e-6, rel=1e-12)


# ---------------------------------------------------------------------------------------------- dynamics
def test_aoi_evolution_and_cap():
    task = UavTask(lam=0.0, device_positions=[[50.0, 50.0], [150.0, 50.0], [250.0, 50.0]])
    env = UavAoIEnv(num_devices=3, tasks=[task], max_aoi=3)
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs[2:], [1 / 3, 1 / 3, 1 / 3], rtol=1e-6)
    assert info["aoi"] == 1.0
    # Always serve device 0: the others age 2, 3, then stay at the cap A_max = 3.
    expected_ages = [[1, 2, 2], [1, 3, 3], [1, 3, 3], [1, 3, 3]]
    for ages in expected_ages:
        obs, *_, info = env.step(action(0, HOVER))
        np.testing.assert_allclose(obs[2:], np.array(ages) / 3, rtol=1e-6)
        assert info["aoi"] == pytest.approx(np.mean(ages))
    # Serving device 2 resets only its age; device 0 ages by one.
    obs, *_ = env.step(action(2, HOVER))
    np.testing.assert_allclose(obs[2:], np.array([2, 3, 1]) / 3, rtol=1e-6)


@pytest.mark.parametrize(
    "move, axis, edge",
    [(NORTH, 1, 9), (EAST, 0, 9), (SOUTH, 1, 0), (WEST, 0, 0)],
)
def test_move_off_the_grid_leaves_uav_in_place(move, axis, edge):
    env = UavAoIEnv(num_devices=2, tasks=[UavTask(0.0, [[50.0, 50.0], [950.0, 950.0]])])
    env.reset(seed=1)
    for _ in range(10):  # ten moves reach the border from any cell
        env.step(action(0, move))
    cell = start_cell(env.unwrapped._observation())
    assert cell[axis] == edge
    obs, _, _, _, info = env.step(action(1, move))
    assert start_cell(obs) == cell
    np.testing.assert_array_equal(info["position"], (np.array(cell) + 0.5) * 100.0)
    # The device is still scheduled: its age is back to 1.
    assert obs[3] == pytest.approx(1 / 30)
    assert info["scheduled"] == 1


def test_moves_inside_the_grid():
    env = two_device_env()
    obs, _ = env.reset(seed=0)
    fly_to_corner(env)
    offsets = {NORTH: (0, 1), EAST: (1, 0), SOUTH: (0, -1), WEST: (-1, 0), HOVER: (0, 0)}
    cell = (0, 0)
    for move in [NORTH, EAST, EAST, NORTH, HOVER, SOUTH, WEST]:
        obs, *_ = env.step(action(0, move))
        cell = (cell[0] + offsets[move][0], cell[1] + offsets[move][1])
        assert start_cell(obs) == cell


def test_move_comes_before_transmission():
    # The device sits one cell north of the corner cell.
    env = UavAoIEnv(num_devices=2, tasks=[UavTask(0.0, [[50.0, 150.0], [950.0, 950.0]])])
    env.reset(seed=0)
    fly_to_corner(env, device=1)
    *_, info = env.step(action(0, NORTH))
    # From the new cell (0, 1) the device is straight below: 31 µW, not 3.1e-9 * (100^2 + 100^2) from (0, 0).
    assert info["power"] == pytest.approx(31e-6, rel=1e-12)
    np.testing.assert_array_equal(info["position"], [50.0, 150.0])


def test_reward_of_scripted_trajectory():
    env = two_device_env()
    # Pick a seed whose start cell is at least one cell from the east and north borders.
    for seed in range(100):
        obs, _ = env.reset(seed=seed)
        i, j = start_cell(obs)
        if i < 9 and j < 9:
            break
    devices = np.array([[250.0, 350.0], [750.0, 650.0]])

    def power(cell, device):
        dx, dy = (np.array(cell) + 0.5) * 100.0 - devices[device]
        return 31 * 1e-13 / 1e-3 * (dx**2 + dy**2 + 100.0**2)

    # (device, move, cell after the move, ages after the update)
    script = [
        (0, NORTH, (i, j + 1), (1, 2)),
        (1, EAST, (i + 1, j + 1), (2, 1)),
        (1, HOVER, (i + 1, j + 1), (3, 1)),
        (0, WEST, (i, j + 1), (1, 2)),
    ]
    rewards = []
    for device, move, cell, ages in script:
        obs, reward, terminated, truncated, info = env.step(action(device, move))
        assert start_cell(obs) == cell
        # r = -(1/D) * sum_k w_k * A_k - λ * P_d with w = (1, 3), λ = 1000.
        expected = -(1.0 * ages[0] + 3.0 * ages[1]) / 2 - 1000.0 * power(cell, device)
        assert reward == pytest.approx(expected, rel=1e-12)
        assert info["power"] == pytest.approx(power(cell, device), rel=1e-12)
        rewards.append(reward)
    assert not terminated and not truncated
    # The AoI part alone is -(3.5 + 2.5 + 3 + 3.5).
    aoi_part = -(3.5 + 2.5 + 3.0 + 3.5)
    power_part = -1000.0 * sum(power(cell, device) for device, _, cell, _ in script)
    assert sum(rewards) == pytest.approx(aoi_part + power_part, rel=1e-12)


def test_lambda_zero_reward_is_minus_mean_age():
    env = UavAoIEnv(num_devices=5, tasks="paper-test")
    assert env.get_task().lam == 0.0
    env.reset(seed=0)
    _, reward, *_, info = env.step(action(2, EAST))
    assert reward == pytest.approx(-(1 + 4 * 2) / 5)
    assert info["aoi"] == pytest.approx(9 / 5)


# ---------------------------------------------------------------------------------------------- spaces and episodes
@pytest.mark.parametrize("num_devices", [5, 10])
def test_observation_layout_and_scaling(num_devices):
    env = UavAoIEnv(num_devices=num_devices)
    assert env.observation_space == gym.spaces.Box(0.0, 1.0, (2 + num_devices,), np.float32)
    assert env.action_space == gym.spaces.Discrete(5 * num_devices)
    obs, info = env.reset(seed=4)
    assert obs.dtype == np.float32 and obs.shape == (2 + num_devices,)
    rng = np.random.default_rng(0)
    ages = np.ones(num_devices)
    for _ in range(40):
        a = int(rng.integers(5 * num_devices))
        obs, *_, info = env.step(a)
        ages = np.minimum(ages + 1, 30)
        ages[a // 5] = 1
        assert obs in env.observation_space
        np.testing.assert_allclose(obs[:2], info["position"] / 1000.0, rtol=1e-6)
        np.testing.assert_allclose(obs[2:], ages / 30, rtol=1e-6)
        # The position is a cell centre.
        np.testing.assert_allclose(info["position"] % 100.0, [50.0, 50.0])


def test_the_task_aware_observation_appends_lambda_and_the_layout():
    positions = np.array([[50.0, 150.0], [950.0, 450.0]])
    tasks = [UavTask(lam=300.0, device_positions=positions), UavTask(lam=1500.0, device_positions=positions[::-1])]
    env = UavAoIEnv(num_devices=2, tasks=tasks, observe_task=True)
    assert env.observation_space.shape == (2 + 2 + 1 + 4,)
    assert env.observation_space.high[4] == np.inf and env.observation_space.high[5:].tolist() == [1.0] * 4
    obs, _ = env.reset(seed=0)
    assert obs[4:].tolist() == pytest.approx([0.3, 0.05, 0.15, 0.95, 0.45])
    env.set_task(tasks[1])
    obs, *_ = env.step(0)
    assert obs[4] == pytest.approx(0.3)  # the episode's task, until the next reset
    obs, _ = env.reset()
    assert obs[4:].tolist() == pytest.approx([1.5, 0.95, 0.45, 0.05, 0.15]) and obs in env.observation_space
    # Everything else is the plain observation.
    plain = UavAoIEnv(num_devices=2, tasks=tasks)
    plain_obs, _ = plain.reset(seed=0)
    aware_obs, _ = UavAoIEnv(num_devices=2, tasks=tasks, observe_task=True).reset(seed=0)
    assert aware_obs[:4].tolist() == plain_obs.tolist()
    with pytest.raises(ValueError, match="lam_scale"):
        UavAoIEnv(observe_task=True, lam_scale=0.0)


def test_observation_is_a_copy():
    env = UavAoIEnv()
    obs, _ = env.reset(seed=0)
    obs[:] = 0.0
    next_obs, *_ = env.step(0)
    assert next_obs[0] > 0.0


@pytest.mark.parametrize("max_episode_steps", [100, 7])
def test_truncation_and_episode_means(max_episode_steps):
    kwargs = {} if max_episode_steps == 100 else {"max_episode_steps": max_episode_steps}
    env = UavAoIEnv(num_devices=5, **kwargs)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    aois, powers = [], []
    for step in range(1, max_episode_steps + 1):
        _, _, terminated, truncated, info = env.step(int(rng.integers(25)))
        aois.append(info["aoi"])
        powers.append(info["power"])
        assert terminated is False
        assert truncated is (step == max_episode_steps)
        if step < max_episode_steps:
            assert "episode_mean_aoi" not in info
    assert info["episode_mean_aoi"] == pytest.approx(np.mean(aois), rel=1e-12)
    assert info["episode_mean_power"] == pytest.approx(np.mean(powers), rel=1e-12)


def test_info_keys():
    env = UavAoIEnv(num_devices=5)
    obs, info = env.reset(seed=0)
    assert info["aoi"] == 1.0
    np.testing.assert_allclose(info["position"], obs[:2] * 1000.0, rtol=1e-6)
    for a in [0, 7, 13, 24, 21]:
        obs, _, _, _, info = env.step(a)
        assert {"aoi", "power", "scheduled", "position"} <= set(info)
        assert info["scheduled"] == a // 5
        assert info["aoi"] == pytest.approx(float(np.mean(obs[2:] * 30)), rel=1e-6)
        assert info["power"] == pytest.approx(env.power_at(info["position"], a // 5), rel=1e-12)
        # Watts: between 31 µW (below) and the corner-to-corner 5.053 mW.
        assert 31e-6 * (1 - 1e-12) <= info["power"] <= 5.053e-3 * (1 + 1e-12)
        assert info["lam"] == env.get_task().lam


# ---------------------------------------------------------------------------------------------- seeding and pickling
def rollout(env: UavAoIEnv, seed: int, steps: int = 30) -> list[Any]:
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    trajectory: list[Any] = [obs]
    for _ in range(steps):
        obs, reward, _, _, info = env.step(env.action_space.sample())
        trajectory.append((obs, reward, info["power"], tuple(info["position"])))
    return trajectory


def flatten(trajectory: list) -> np.ndarray:
    parts = [trajectory[0]] + [
        np.concatenate([obs, [reward, power], position]) for obs, reward, power, position in trajectory[1:]
    ]
    return np.concatenate(parts)


def test_same_seed_same_trajectory():
    first = flatten(rollout(UavAoIEnv(num_devices=5), seed=7))
    second = flatten(rollout(UavAoIEnv(num_devices=5), seed=7))
    np.testing.assert_array_equal(first, second)


def test_different_seeds_differ():
    env = UavAoIEnv(num_devices=5)
    starts = {start_cell(env.reset(seed=seed)[0]) for seed in range(10)}
    assert len(starts) > 1
    assert not np.array_equal(flatten(rollout(env, seed=1)), flatten(rollout(env, seed=2)))


def test_pickle_round_trip_mid_episode():
    env = UavAoIEnv(num_devices=5, tasks="paper-test")
    env.set_task(env.tasks[3])
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(15):
        env.step(int(rng.integers(25)))
    clone = pickle.loads(pickle.dumps(env))
    assert clone.get_task() == env.get_task()
    assert clone.active_task.device_positions.flags.writeable is False
    for _ in range(100):
        a = int(rng.integers(25))
        out, out_clone = env.step(a), clone.step(a)
        np.testing.assert_array_equal(out[0], out_clone[0])
        assert out[1:4] == out_clone[1:4]
    # Resets draw from the same generator state too.
    np.testing.assert_array_equal(env.reset()[0], clone.reset()[0])


# ---------------------------------------------------------------------------------------------- task protocol
def test_sample_tasks_distinct_and_seeded():
    env = UavAoIEnv(num_devices=5, tasks="paper-train")
    env.reset(seed=5)
    tasks = env.sample_tasks(6)
    assert len(tasks) == 6 and len(set(tasks)) == 6
    assert all(task in env.tasks for task in tasks)
    assert len(set(env.sample_tasks(10))) == 10
    other = UavAoIEnv(num_devices=5, tasks="paper-train")
    other.reset(seed=5)
    assert other.sample_tasks(6) == tasks
    # Another seed gives another draw (checked over several draws, any single one may coincide).
    other.reset(seed=6)
    draws = [other.sample_tasks(6) for _ in range(3)]
    env.reset(seed=5)
    assert draws != [env.sample_tasks(6) for _ in range(3)]


def test_sample_tasks_bad_n():
    env = UavAoIEnv(num_devices=5, tasks="paper-train")
    with pytest.raises(ValueError, match="n must be at most the pool size 10"):
        env.sample_tasks(11)
    with pytest.raises(ValueError, match="n must be"):
        env.sample_tasks(0)


def test_sample_tasks_does_not_shift_episode_randomness():
    env, other = UavAoIEnv(), UavAoIEnv()
    env.reset(seed=3)
    other.reset(seed=3)
    env.sample_tasks(5)
    np.testing.assert_array_equal(env.reset()[0], other.reset()[0])


def test_set_task_takes_effect_at_next_reset():
    env = UavAoIEnv(num_devices=5, tasks="paper-test")
    first, chosen = env.tasks[0], env.tasks[3]
    assert env.get_task() == first
    env.reset(seed=0)
    env.set_task(chosen)
    assert env.get_task() == chosen
    assert env.active_task == first
    *_, info = env.step(action(1, HOVER))
    assert info["lam"] == first.lam
    assert info["power"] == pytest.approx(env.power_at(info["position"], 1, task=first), rel=1e-12)
    _, info = env.reset(seed=0)
    assert env.active_task == chosen
    assert info["lam"] == chosen.lam == 300.0
    *_, info = env.step(action(1, HOVER))
    assert info["power"] == pytest.approx(env.power_at(info["position"], 1, task=chosen), rel=1e-12)


def test_set_task_outside_the_pool_and_bad_tasks():
    env = UavAoIEnv(num_devices=2, tasks=[UavTask(100.0, [[50.0, 50.0], [150.0, 50.0]])])
    new_task = UavTask(7.0, [[950.0, 950.0], [850.0, 950.0]])
    env.set_task(new_task)
    env.reset(seed=0)
    assert env.active_task == new_task
    with pytest.raises(ValueError, match="task must be a UavTask"):
        env.set_task("paper-test")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="device_positions"):
        env.set_task(UavTask(1.0, [[50.0, 50.0]]))
    with pytest.raises(ValueError, match="device_positions"):
        env.set_task(UavTask(1.0, [[50.0, 50.0], [50.0, 1050.0]]))


def test_task_protocol_through_dummy_vec_env():
    vec_env = DummyVecEnv([lambda: gym.make(f"uav_aoi_env:{ENV_ID}", num_devices=5, tasks="paper-test") for _ in range(2)])
    vec_env.seed(0)
    vec_env.reset()
    pool = paper_tasks(5, "test")
    samples = vec_env.env_method("sample_tasks", 4)
    assert all(len(set(tasks)) == 4 and all(task in pool for task in tasks) for tasks in samples)
    # Seeded resets make the per-env task generators differ (seed, seed + 1) but stay reproducible.
    vec_env.seed(0)
    vec_env.reset()
    assert vec_env.env_method("sample_tasks", 4) == samples
    assert vec_env.env_method("get_task") == [pool[0], pool[0]]
    vec_env.env_method("set_task", pool[5], indices=[1])
    assert vec_env.env_method("get_task") == [pool[0], pool[5]]
    assert [task.lam for task in vec_env.get_attr("active_task")] == [0.0, 0.0]
    vec_env.reset()
    assert [task.lam for task in vec_env.get_attr("active_task")] == [0.0, 500.0]


def test_resample_tasks_draws_from_the_pool():
    env = UavAoIEnv(num_devices=5, tasks="paper-train", resample_tasks=True)
    env.reset(seed=0)
    drawn = [env.active_task]
    for _ in range(40):
        env.reset()
        drawn.append(env.active_task)
    assert all(task in env.tasks for task in drawn)
    assert len(set(drawn)) >= 5
    assert env.get_task() == env.active_task
    # Reproducible under the seed.
    other = UavAoIEnv(num_devices=5, tasks="paper-train", resample_tasks=True)
    other.reset(seed=0)
    again = [other.active_task]
    for _ in range(40):
        other.reset()
        again.append(other.active_task)
    assert again == drawn


def test_fixed_task_without_resampling():
    env = UavAoIEnv(num_devices=5, tasks="paper-train")
    for seed in range(5):
        env.reset(seed=seed)
        assert env.active_task == env.tasks[0]


# ---------------------------------------------------------------------------------------------- registration and checkers
def test_gym_make_from_a_bare_interpreter(tmp_path):
    code = (
        "import gymnasium as gym\n"
        "env = gym.make('uav_aoi_env:UavAoI-v0', num_devices=10)\n"
        "obs, info = env.reset(seed=0)\n"
        "obs, reward, terminated, truncated, info = env.step(env.action_space.sample())\n"
        "print(env.action_space.n, obs.shape[0], type(env.unwrapped).__name__)\n"
    )
    result = subprocess.run([sys.executable, "-I", "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["50", "12", "UavAoIEnv"]


def test_registration_is_idempotent():
    spec = gym.spec(ENV_ID)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(uav_aoi_env)
        importlib.reload(uav_aoi_env)
    assert gym.spec(ENV_ID) is spec
    assert spec.entry_point == "uav_aoi_env.env:UavAoIEnv"
    assert sum(env_id == ENV_ID for env_id in gym.registry) == 1
    env = gym.make(ENV_ID, num_devices=5)
    assert isinstance(env.unwrapped, UavAoIEnv)


@pytest.mark.parametrize("num_devices", [5, 10])
def test_sb3_check_env(num_devices):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(UavAoIEnv(num_devices=num_devices), warn=True)


@pytest.mark.parametrize("num_devices", [5, 10])
def test_gymnasium_check_env(num_devices):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(f"uav_aoi_env:{ENV_ID}", num_devices=num_devices)
        gym_check_env(env.unwrapped)


# ---------------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("num_devices", [0, -3, 2.5, True])
def test_bad_num_devices(num_devices):
    with pytest.raises(ValueError, match="num_devices"):
        UavAoIEnv(num_devices=num_devices)


def test_too_many_devices_for_a_paper_split():
    with pytest.raises(ValueError, match="num_devices must be at most n_cells\\*\\*2 = 100"):
        UavAoIEnv(num_devices=101)
    with pytest.raises(ValueError, match="num_devices must be at most n_cells\\*\\*2 = 4"):
        UavAoIEnv(num_devices=5, n_cells=2, tasks="paper-test")
    with pytest.raises(ValueError, match="num_devices"):
        paper_tasks(101, "train")


def test_too_few_distinct_layouts_for_a_paper_split():
    # One cell admits one layout, but the training split needs 10 distinct ones (this used to loop forever).
    with pytest.raises(ValueError, match=r"num_devices=1 .* admit only 1 distinct layouts"):
        UavAoIEnv(num_devices=1, n_cells=1)
    with pytest.raises(ValueError, match="'test' split needs 21"):
        paper_tasks(1, "test", n_cells=4)
    assert len(paper_tasks(1, "train", n_cells=4)) == 10


@pytest.mark.parametrize("lam", [-1.0, float("nan"), float("inf"), -float("inf"), "high"])
def test_bad_lambda(lam):
    with pytest.raises(ValueError, match="lam must be a finite number >= 0"):
        UavTask(lam=lam, device_positions=[[50.0, 50.0]])


@pytest.mark.parametrize("position", [[1001.0, 50.0], [50.0, -0.5], [-10.0, 2000.0]])
def test_device_outside_the_grid(position):
    task = UavTask(1.0, [[50.0, 50.0], position])
    with pytest.raises(ValueError, match="device_positions must lie inside the grid"):
        UavAoIEnv(num_devices=2, tasks=[task])


@pytest.mark.parametrize("position", [[float("nan"), 50.0], [50.0, float("inf")]])
def test_non_finite_device_position(position):
    with pytest.raises(ValueError, match="device_positions must be finite"):
        UavTask(1.0, [[50.0, 50.0], position])


def test_positions_shape():
    task = UavTask(1.0, [[50.0, 50.0], [150.0, 50.0], [250.0, 50.0]])
    with pytest.raises(ValueError, match="device_positions must have shape \\(num_devices, 2\\) = \\(2, 2\\)"):
        UavAoIEnv(num_devices=2, tasks=[task])
    with pytest.raises(ValueError, match="device_positions must have shape"):
        UavTask(1.0, [50.0, 50.0])
    with pytest.raises(ValueError, match="device_positions must have shape"):
        UavTask(1.0, [[50.0, 50.0, 1.0]])
    with pytest.raises(ValueError, match="weights must have shape"):
        UavTask(1.0, [[50.0, 50.0]], weights=[1.0, 1.0])


def test_bad_tasks_argument():
    with pytest.raises(ValueError, match="split must be one of"):
        paper_tasks(5, "validation")
    # The message lists every accepted split name, the paper-prefixed ones and their aliases.
    accepted = r"\['paper-train', 'paper-test', 'train', 'test'\], got 'paper-validation'"
    with pytest.raises(ValueError, match=accepted):
        UavAoIEnv(tasks="paper-validation")
    with pytest.raises(ValueError, match="tasks must be a list of UavTask or one of"):
        UavAoIEnv(tasks="Train")
    with pytest.raises(ValueError, match="tasks must hold at least one task"):
        UavAoIEnv(tasks=[])
    with pytest.raises(ValueError, match="tasks must hold UavTask instances"):
        UavAoIEnv(num_devices=1, tasks=[(1.0, [[50.0, 50.0]])])  # type: ignore[list-item]


@pytest.mark.parametrize("split", ["train", "test"])
def test_split_aliases_name_the_paper_splits(split):
    """``tasks="train"`` / ``"test"`` (the names of ``paper_tasks`` and ``PointNavEnv``) are the paper splits."""
    expected = paper_tasks(10, split)
    for name in (split, f"paper-{split}"):
        pool = UavAoIEnv(num_devices=10, tasks=name).tasks
        assert [task.lam for task in pool] == [task.lam for task in expected]
        assert all(np.array_equal(a.device_positions, b.device_positions) for a, b in zip(pool, expected, strict=True))
    made = gym.make(f"uav_aoi_env:{ENV_ID}", num_devices=10, tasks=split).unwrapped
    assert [task.lam for task in made.tasks] == [task.lam for task in expected]


@pytest.mark.parametrize(
    "name", ["grid_size", "altitude", "bandwidth", "packet_size", "n_cells", "max_aoi", "max_episode_steps"]
)
@pytest.mark.parametrize("value", [0, -1])
def test_non_positive_physics_constants(name, value):
    with pytest.raises(ValueError, match=name):
        UavAoIEnv(**{name: value})


@pytest.mark.parametrize("name", ["grid_size", "altitude", "bandwidth", "packet_size"])
def test_non_finite_physics_constants(name):
    with pytest.raises(ValueError, match=name):
        UavAoIEnv(**{name: float("inf")})


@pytest.mark.parametrize("name", ["noise_dbm", "channel_gain_db"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf"), "loud"])
def test_non_finite_decibels(name, value):
    with pytest.raises(ValueError, match=name):
        UavAoIEnv(**{name: value})


@pytest.mark.parametrize("bad_action", [-1, 25, 1000, 2.0, "3", None, np.array([1, 2])])
def test_action_outside_the_action_space(bad_action):
    env = UavAoIEnv(num_devices=5)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be an integer in \\[0, 25\\)"):
        env.step(bad_action)


def test_numpy_actions_are_accepted():
    env = UavAoIEnv(num_devices=5)
    env.reset(seed=0)
    for a in [np.int64(3), np.array(24), np.array([7])]:
        *_, info = env.step(a)
        assert info["scheduled"] == int(np.asarray(a).reshape(())) // 5
