from sb3_maml.metadqn.metadqn import MetaDQN
from sb3_maml.metadqn.policies import CnnPolicy, MlpPolicy

# No MultiInputPolicy: MetaDQN refuses Dict observations (its task networks are stacked Box-input Q-networks).
__all__ = ["CnnPolicy", "MetaDQN", "MlpPolicy"]
