# MetaDQN at the paper's settings (Sarathchandra et al., section IV and table II): a Q-network with two
# hidden layers of 256 ReLU units, Adam, a replay buffer of 100 000 transitions, gamma = 0.99,
# alpha = beta = 1e-4, meta-batches of 6 of the 10 training tasks, 50 shots (support episodes) per task.
# The paper does not give the batch size, the target update interval, the exploration schedule or the
# number of query episodes: those below are ours. One gradient step per environment step.
# One meta-epoch = 6 tasks x (50 + 5) episodes x 100 steps = 33 000 steps; 500 meta-epochs = 16.5 M.
# Pass -n to train for fewer steps.
UavAoI-v0: &paper
  n_timesteps: !!float 1.65e7
  policy: 'MlpPolicy'
  env_kwargs:
    num_devices: 5
    tasks: paper-train
  policy_kwargs: "dict(net_arch=[256, 256], activation_fn=nn.ReLU, optimizer_class=th.optim.Adam)"
  learning_rate: !!float 1e-4
  inner_learning_rate: !!float 1e-4
  inner_optimizer: sgd
  meta_algorithm: fomaml
  inner_loop: paper
  meta_batch_size: 6
  support_episodes: 50
  query_episodes: 5
  buffer_size: 100000
  learning_starts: 100
  batch_size: 64
  gamma: 0.99
  train_freq: 1
  gradient_steps: 1
  target_update_interval: 1000
  exploration_fraction: 0.1
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.05

UavAoI10-v0:
  <<: *paper
  env_kwargs:
    num_devices: 10
    tasks: paper-train

# 2D point navigation to a hidden goal (point_nav_env, Finn et al. 2017): meta-training on the 40
# training goals, with the DQN settings of the navigation family in examples/meta_payoff/families.py
# (a 64-64 network, alpha = beta = 1e-3), 5 support episodes and 1 query episode per task. One
# meta-epoch = 6 tasks x (5 + 1) episodes x 100 steps = 3 600 steps; 72 000 steps = 20 meta-epochs,
# the budget of the payoff study (examples/measure_payoff.py).
PointNav-v0:
  n_timesteps: 72000
  policy: 'MlpPolicy'
  env_kwargs:
    tasks: train
  policy_kwargs: "dict(net_arch=[64, 64])"
  learning_rate: !!float 1e-3
  inner_learning_rate: !!float 1e-3
  meta_algorithm: fomaml
  inner_loop: adaptation
  meta_batch_size: 6
  support_episodes: 5
  query_episodes: 1
  info_keywords: [distance]
  buffer_size: 20000
  learning_starts: 100
  batch_size: 64
  gamma: 0.95
  train_freq: 1
  gradient_steps: 1
  target_update_interval: 500
  exploration_fraction: 0.3
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.05
