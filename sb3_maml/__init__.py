"""sb3-maml: first-order MAML meta-training for Stable-Baselines3 DQN."""

from sb3_maml.version import __version__

__all__ = ["__version__"]
