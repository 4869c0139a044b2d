# Plain SB3 DQN on the same env ids and the same network and DQN settings as metadqn.yml: the
# multi-task baseline, which draws a new training task at every reset (resample_tasks).
# The step budget equals MetaDQN's 500 meta-epochs; pass -n to train for fewer steps.
UavAoI-v0: &paper
  n_timesteps: !!float 1.65e7
  policy: 'MlpPolicy'
  env_kwargs:
    num_devices: 5
    tasks: paper-train
    resample_tasks: true
  policy_kwargs: "dict(net_arch=[256, 256], activation_fn=nn.ReLU, optimizer_class=th.optim.Adam)"
  learning_rate: !!float 1e-4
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
    resample_tasks: true

# 2D point navigation (point_nav_env): the multi-task baseline on the 40 training goals, a new goal
# at every reset, with the same network and DQN settings as metadqn.yml's PointNav-v0 entry and its
# step budget.
PointNav-v0:
  n_timesteps: 72000
  policy: 'MlpPolicy'
  env_kwargs:
    tasks: train
    resample_tasks: true
  policy_kwargs: "dict(net_arch=[64, 64])"
  learning_rate: !!float 1e-3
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
