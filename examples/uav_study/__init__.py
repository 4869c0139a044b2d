"""The paper's UAV study, run by ``reproduce_paper.py`` and ``search_hyperparams.py`` with ``sb3_maml.experiments``."""
