"""sb3-maml: first-order MAML meta-training for Stable-Baselines3 DQN."""

from sb3_maml.common.adaptation import learn_episodes, make_dqn
from sb3_maml.common.resume import ResumeCheckpointCallback, load_resume_checkpoint, save_resume_checkpoint
from sb3_maml.metadqn import MetaDQN
from sb3_maml.version import __version__

__all__ = [
    "MetaDQN",
    "ResumeCheckpointCallback",
    "__version__",
    "learn_episodes",
    "load_resume_checkpoint",
    "make_dqn",
    "save_resume_checkpoint",
]
