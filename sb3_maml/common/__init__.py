from sb3_maml.common.adaptation import learn_episodes, make_dqn
from sb3_maml.common.meta_update import fomaml_meta_gradient, reptile_meta_gradient

__all__ = ["fomaml_meta_gradient", "learn_episodes", "make_dqn", "reptile_meta_gradient"]
