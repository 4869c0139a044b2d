"""
The two task families of the payoff study, each with its task splits, env builder and DQN settings.

``uav``: the paper's UAV age-of-information tasks (``uav_aoi_env``); a spec names ``devices`` and
``noise_dbm``. ``nav``: 2D point navigation to a hidden goal (``point_nav_env``). ``goals``: the
same navigation with the spread of the goals as a knob (a spec names ``goal_range``), the family
of the payoff map.

Splits: ``fit`` (training tasks the search meta-trains on), ``validation`` (held-out training tasks
the search scores on), ``train`` (``fit`` and ``validation``: what the measured arms train on) and
``test`` (never seen by the search or by any training run).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from paper_settings import DQN_SETTINGS
from point_nav_env import PointNavEnv, goal_tasks
from uav_aoi_env import UavAoIEnv, paper_tasks

SPLITS = ("fit", "validation", "train", "test")


class Family:
    """A task family: its tasks by split, its envs and the DQN arguments every run of it shares."""

    name = ""
    episode_steps = 100
    info_keywords: tuple[str, ...] = ()
    dqn_settings: dict[str, Any] = {}
    validation: tuple[int, ...] = ()  # indices into the training split

    def all_tasks(self, spec: dict[str, Any], split: str) -> list[Any]:
        raise NotImplementedError

    def make_env(self, spec: dict[str, Any], tasks: list[Any], resample: bool, observe_task: bool) -> gym.Env:
        raise NotImplementedError

    def labels(self, task: Any) -> dict[str, float]:
        raise NotImplementedError

    def tasks(self, spec: dict[str, Any], split: str) -> list[Any]:
        """The tasks of ``split`` (see the module docstring)."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}")
        if split == "test":
            return self.all_tasks(spec, "test")
        train = self.all_tasks(spec, "train")
        if split == "train":
            return train
        held_out = set(self.validation)
        return [task for i, task in enumerate(train) if (i in held_out) == (split == "validation")]


class UavFamily(Family):
    name = "uav"
    info_keywords = ("aoi", "power")
    dqn_settings = DQN_SETTINGS
    validation = (2, 5, 8)  # λ = 300, 600, 900, as the grid search of search_hyperparams.py

    def all_tasks(self, spec: dict[str, Any], split: str) -> list[Any]:
        return paper_tasks(spec["devices"], split)

    def make_env(self, spec: dict[str, Any], tasks: list[Any], resample: bool, observe_task: bool) -> gym.Env:
        return UavAoIEnv(
            num_devices=spec["devices"],
            tasks=tasks,
            noise_dbm=spec["noise_dbm"],
            resample_tasks=resample,
            observe_task=observe_task,
        )

    def labels(self, task: Any) -> dict[str, float]:
        return {"lam": task.lam}


class NavFamily(Family):
    name = "nav"
    info_keywords = ("distance",)
    # Ours: a small network and a faster learning rate than the UAV's, for a 2-input problem.
    dqn_settings = dict(
        policy="MlpPolicy",
        learning_rate=1e-3,
        buffer_size=20_000,
        learning_starts=100,
        batch_size=64,
        gamma=0.95,
        train_freq=1,
        gradient_steps=1,
        target_update_interval=500,
        exploration_fraction=0.3,
        exploration_initial_eps=1.0,
        exploration_final_eps=0.05,
        policy_kwargs=dict(net_arch=[64, 64]),
    )
    validation = tuple(range(32, 40))  # the last 8 of the 40 training goals

    def all_tasks(self, spec: dict[str, Any], split: str) -> list[Any]:
        return goal_tasks(split)

    def make_env(self, spec: dict[str, Any], tasks: list[Any], resample: bool, observe_task: bool) -> gym.Env:
        return PointNavEnv(tasks=tasks, resample_tasks=resample, observe_goal=observe_task)

    def labels(self, task: Any) -> dict[str, float]:
        return {"goal_x": task.goal[0], "goal_y": task.goal[1]}


class GoalFamily(NavFamily):
    """
    Point navigation with a diversity knob, the family of the payoff map (``meta_payoff.map``): a
    spec names ``goal_range``, the half-side of the square its goals are drawn from
    (``goal_tasks(split, goal_range=...)``: the same draws scaled, so that only the spread of the
    goals changes). Every diversity shares one arena, ``[-ARENA, ARENA]²``, which holds the farthest
    goals, so that the envs differ in their goals alone. Its DQN starts training after one minibatch
    of transitions (``learning_starts=64``): after 100, a learner adapting for one episode of 100
    steps would not train at all, and 1 shot would be 0 shots.
    """

    name = "goals"
    ARENA = 2.0
    dqn_settings = dict(NavFamily.dqn_settings, learning_starts=64)

    def all_tasks(self, spec: dict[str, Any], split: str) -> list[Any]:
        return goal_tasks(split, goal_range=spec["goal_range"])

    def make_env(self, spec: dict[str, Any], tasks: list[Any], resample: bool, observe_task: bool) -> gym.Env:
        return PointNavEnv(tasks=tasks, arena=self.ARENA, resample_tasks=resample, observe_goal=observe_task)


# The families of measure_payoff.py and search_meta.py; the map's family is run by map_payoff.py.
FAMILIES: dict[str, Family] = {family.name: family for family in (UavFamily(), NavFamily())}
ALL_FAMILIES: dict[str, Family] = {**FAMILIES, GoalFamily.name: GoalFamily()}


def family_of(spec: dict[str, Any]) -> Family:
    try:
        return ALL_FAMILIES[spec["family"]]
    except KeyError:
        raise ValueError(f"family must be one of {list(ALL_FAMILIES)}, got {spec.get('family')!r}") from None
