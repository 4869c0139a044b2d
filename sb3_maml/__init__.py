"""sb3-maml: first-order MAML meta-training for Stable-Baselines3 DQN."""

from sb3_maml.metadqn import MetaDQN, learn_episodes
from sb3_maml.version import __version__

__all__ = ["MetaDQN", "__version__", "learn_episodes"]
