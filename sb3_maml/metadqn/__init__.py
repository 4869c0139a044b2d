from sb3_maml.metadqn.metadqn import MetaDQN
from sb3_maml.metadqn.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["CnnPolicy", "MetaDQN", "MlpPolicy", "MultiInputPolicy"]
