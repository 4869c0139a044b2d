"""
The paper's DQN settings (section IV and table II), with ours where it is silent: the one source the
example scripts share. ``examples/hyperparams/dqn.yml`` and ``metadqn.yml`` carry the same values for
RL Zoo, and ``tests/test_zoo.py`` checks that they agree.

Given by the paper: two hidden layers of 256 ReLU units, Adam, a replay buffer of 100 000
transitions, γ = 0.99, α = β = 1e-4, meta-batches of 6 tasks. Ours: the minibatch of 64, one
gradient step per environment step, learning starts after 100 transitions, a target update every
1000 steps, ε decaying linearly from 1 to 0.05 over the first 10% of a run.
"""

from __future__ import annotations

from typing import Any

ALPHA = 1e-4  # adaptation learning rate α (table II); also the inner learning rate of meta-training
BETA = 1e-4  # meta learning rate β (table II)
META_BATCH_SIZE = 6

# Plain DQN arguments; every adaptation (and the multi-task baseline) uses exactly these.
DQN_SETTINGS: dict[str, Any] = dict(
    policy="MlpPolicy",
    learning_rate=ALPHA,
    buffer_size=100_000,
    learning_starts=100,
    batch_size=64,
    gamma=0.99,
    train_freq=1,
    gradient_steps=1,
    target_update_interval=1000,
    exploration_fraction=0.1,
    exploration_initial_eps=1.0,
    exploration_final_eps=0.05,
    policy_kwargs=dict(net_arch=[256, 256]),  # ReLU and Adam are SB3's defaults
)
