"""UAV age-of-information environment of Sarathchandra et al. (2025), with the paper's task sets.

Importing the package registers ``UavAoI-v0`` with Gymnasium (idempotently), so
``gym.make("uav_aoi_env:UavAoI-v0", num_devices=10)`` works from a bare interpreter.
"""

from gymnasium.envs.registration import register, registry

from uav_aoi_env.baselines import BASELINES, MaxAgeFirstPolicy, RandomPolicy, RoundRobinPolicy
from uav_aoi_env.env import MOVE_NAMES, MOVES, UavAoIEnv
from uav_aoi_env.physics import db_to_linear, dbm_to_watts, transmit_power
from uav_aoi_env.tasks import PAPER_LAMBDAS, UavTask, paper_tasks, sample_layout

__version__ = "0.1.0"

ENV_ID = "UavAoI-v0"
# The same env with 10 devices, so that RL Zoo hyperparameter files (keyed by env id) can hold both set-ups.
ENV_ID_10_DEVICES = "UavAoI10-v0"

# No max_episode_steps here: the env truncates itself after its own ``max_episode_steps``,
# so a TimeLimit wrapper would only cut episodes that a user made longer.
if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="uav_aoi_env.env:UavAoIEnv")
if ENV_ID_10_DEVICES not in registry:
    register(id=ENV_ID_10_DEVICES, entry_point="uav_aoi_env.env:UavAoIEnv", kwargs={"num_devices": 10})

__all__ = [
    "BASELINES",
    "ENV_ID",
    "ENV_ID_10_DEVICES",
    "MOVES",
    "MOVE_NAMES",
    "PAPER_LAMBDAS",
    "MaxAgeFirstPolicy",
    "RandomPolicy",
    "RoundRobinPolicy",
    "UavAoIEnv",
    "UavTask",
    "db_to_linear",
    "dbm_to_watts",
    "paper_tasks",
    "sample_layout",
    "transmit_power",
]
