from sb3_maml.metadqn.metadqn import MetaDQN
from sb3_maml.metadqn.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

# As stable_baselines3.dqn exports DQN and its three policies.
__all__ = ["CnnPolicy", "MetaDQN", "MlpPolicy", "MultiInputPolicy"]
