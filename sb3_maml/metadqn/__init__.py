from sb3_maml.metadqn.metadqn import MetaDQN, learn_episodes
from sb3_maml.metadqn.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["CnnPolicy", "MetaDQN", "MlpPolicy", "MultiInputPolicy", "learn_episodes"]
