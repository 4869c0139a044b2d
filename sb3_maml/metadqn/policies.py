"""MetaDQN acts with SB3's DQN policies unchanged: the meta-learned object is the Q-network's weights."""

from stable_baselines3.dqn.policies import CnnPolicy, DQNPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["CnnPolicy", "DQNPolicy", "MlpPolicy", "MultiInputPolicy"]
