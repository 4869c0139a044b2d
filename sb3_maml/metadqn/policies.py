"""
MetaDQN acts with SB3's DQN policies unchanged: the meta-learned object is the Q-network's weights.
These are ``stable_baselines3.dqn``'s own classes, exported here as SB3 exports them for ``DQN``.
"""

from stable_baselines3.dqn.policies import CnnPolicy, DQNPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["CnnPolicy", "DQNPolicy", "MlpPolicy", "MultiInputPolicy"]
