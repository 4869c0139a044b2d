"""2D point-robot navigation to a goal (Finn et al. 2017), with 5 discrete moves: the textbook meta-RL family.

Importing the package registers ``PointNav-v0`` with Gymnasium (idempotently), so
``gym.make("point_nav_env:PointNav-v0")`` works from a bare interpreter.
"""

from gymnasium.envs.registration import register, registry

from point_nav_env.env import MOVE_NAMES, MOVES, NavTask, PointNavEnv, goal_tasks

__version__ = "0.1.0"

ENV_ID = "PointNav-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="point_nav_env.env:PointNavEnv")

__all__ = ["ENV_ID", "MOVES", "MOVE_NAMES", "NavTask", "PointNavEnv", "goal_tasks"]
