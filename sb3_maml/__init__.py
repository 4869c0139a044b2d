"""sb3-maml: first-order MAML meta-training for Stable-Baselines3 DQN."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sb3_maml.version import __version__

if TYPE_CHECKING:
    from sb3_maml.common.adaptation import learn_episodes, make_dqn
    from sb3_maml.common.resume import ResumeCheckpointCallback, load_resume_checkpoint, save_resume_checkpoint
    from sb3_maml.metadqn import MetaDQN

# Imported on first use (PEP 562), so that ``import sb3_maml.common.lanes`` (or any other part) loads
# only what it needs: ``sb3_maml.common`` stands alone, without the algorithm built on it.
_EXPORTS = {
    "MetaDQN": "sb3_maml.metadqn",
    "ResumeCheckpointCallback": "sb3_maml.common.resume",
    "learn_episodes": "sb3_maml.common.adaptation",
    "load_resume_checkpoint": "sb3_maml.common.resume",
    "make_dqn": "sb3_maml.common.adaptation",
    "save_resume_checkpoint": "sb3_maml.common.resume",
}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'sb3_maml' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


__all__ = [
    "MetaDQN",
    "ResumeCheckpointCallback",
    "__version__",
    "learn_episodes",
    "load_resume_checkpoint",
    "make_dqn",
    "save_resume_checkpoint",
]
