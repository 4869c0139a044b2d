"""The 2D point-navigation family: moves, rewards and the task protocol, with values computed by hand."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import point_nav_env
from point_nav_env import ENV_ID, MOVE_NAMES, NavTask, PointNavEnv, goal_tasks


def test_moves_rewards_and_truncation_by_hand() -> None:
    env = PointNavEnv(tasks=[NavTask((0.3, 0.4))], max_episode_steps=3)
    obs, info = env.reset(seed=0)
    assert obs.tolist() == [0.0, 0.0] and info["distance"] == pytest.approx(0.5)
    obs, reward, terminated, truncated, info = env.step(MOVE_NAMES.index("+x"))
    assert obs == pytest.approx([0.1, 0.0]) and reward == pytest.approx(-math.sqrt(0.2**2 + 0.4**2))
    assert not terminated and not truncated and info["goal"] == (0.3, 0.4)
    obs, reward, *_ = env.step(MOVE_NAMES.index("+y"))
    assert obs == pytest.approx([0.1, 0.1]) and reward == pytest.approx(-math.sqrt(0.2**2 + 0.3**2))
    obs, reward, terminated, truncated, info = env.step(MOVE_NAMES.index("stay"))
    assert obs == pytest.approx([0.1, 0.1]) and truncated and not terminated
    assert info["final_distance"] == pytest.approx(math.sqrt(0.13))


def test_the_arena_clips_moves() -> None:
    env = PointNavEnv(tasks=[NavTask((0.0, 0.0))], arena=0.15)
    env.reset(seed=0)
    for _ in range(3):
        obs, reward, *_ = env.step(MOVE_NAMES.index("-y"))
    assert obs == pytest.approx([0.0, -0.15]) and reward == pytest.approx(-0.15)


def test_goal_splits_are_fixed_disjoint_and_inside_the_square() -> None:
    train, test = goal_tasks("train"), goal_tasks("test")
    assert len(train) == 40 and len(test) == 10
    assert not {task.goal for task in train} & {task.goal for task in test}
    assert all(max(abs(x), abs(y)) <= 0.5 for task in [*train, *test] for x, y in [task.goal])
    assert goal_tasks("train") == train and goal_tasks("test", n=3) == test[:3]
    assert goal_tasks("train", goal_range=1.0)[0].goal == pytest.approx(np.array(train[0].goal) * 2)


def test_task_protocol_and_resampling() -> None:
    env = PointNavEnv(tasks="train")
    env.reset(seed=3)
    tasks = env.sample_tasks(5)
    assert len(set(tasks)) == 5 and all(task in env.tasks for task in tasks)
    env.reset(seed=3)
    assert env.sample_tasks(5) == tasks  # reset(seed) reseeds the task generator
    env.set_task(tasks[2])
    assert env.get_task() == tasks[2] and env.active_task == env.tasks[0]
    _, info = env.reset()
    assert env.active_task == tasks[2] and info["goal"] == tasks[2].goal
    multi = PointNavEnv(tasks="train", resample_tasks=True)
    goals = {multi.reset(seed=seed)[1]["goal"] for seed in range(10)}
    assert len(goals) > 5


def test_the_task_aware_variant_observes_the_goal() -> None:
    env = PointNavEnv(tasks=[NavTask((-0.2, 0.45))], observe_goal=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.shape == (4,)
    assert obs == pytest.approx([0.0, 0.0, -0.2, 0.45])
    obs, *_ = env.step(MOVE_NAMES.index("-x"))
    assert obs == pytest.approx([-0.1, 0.0, -0.2, 0.45])


def test_gymnasium_conformance_and_registration() -> None:
    check_env(PointNavEnv(), skip_render_check=True)
    env = gym.make(f"point_nav_env:{ENV_ID}", tasks="test")
    assert env.unwrapped.tasks == goal_tasks("test")
    assert point_nav_env.__version__


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(step_size=0), "step_size must be a finite number > 0, got 0"),
        (dict(arena=float("nan")), "arena must be a finite number > 0"),
        (dict(max_episode_steps=0), "max_episode_steps must be an integer >= 1, got 0"),
        (dict(tasks=[]), "tasks must hold at least one NavTask"),
        (dict(tasks=[NavTask((2.0, 0.0))]), r"goal must lie in the arena"),
        (dict(tasks=[(0.1, 0.1)]), "a task must be a NavTask"),
        (dict(tasks="validation"), "split must be one of"),
    ],
)
def test_bad_arguments_are_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PointNavEnv(**kwargs)


def test_bad_tasks_actions_and_counts_are_refused() -> None:
    with pytest.raises(ValueError, match="goal must be a pair of finite numbers"):
        NavTask((0.1, float("inf")))
    with pytest.raises(ValueError, match=r"n must be an integer in \[1, 10\]"):
        goal_tasks("test", n=11)
    env = PointNavEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be an integer in \[0, 4\], got 5"):
        env.step(5)
    with pytest.raises(ValueError, match=r"n must be an integer in \[1, 40\]"):
        env.sample_tasks(41)
