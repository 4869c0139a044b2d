"""
MetaDQN acts with SB3's DQN policies unchanged: the meta-learned object is the Q-network's weights.
There is no ``MultiInputPolicy``: MetaDQN's task networks take Box observations, not Dict ones.
"""

from stable_baselines3.dqn.policies import CnnPolicy, DQNPolicy, MlpPolicy

__all__ = ["CnnPolicy", "DQNPolicy", "MlpPolicy"]
