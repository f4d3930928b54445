# vapf-sweep examples/sweep_residual.yaml: a small residual-PPO sweep (vapf-train trials) over the
# residual scale and gate and the learning rate; 2 x 2 = 4 trials of 4096 timesteps, scored on
# held-out `paper` seeds every 2048 timesteps. Minutes on a laptop; the same file runs unchanged on
# a cluster (vapf-sweep examples/sweep_residual.yaml --address auto) where timesteps can grow.
name: residual
program: train
metric: formation_error_mean
mode: min
seed: 0                      # the random-search draws (learning_rate, residual_gate)
num_samples: 2               # random draws per grid point
cpus_per_trial: 1
scheduler:                   # ASHA: after grace_period timesteps the worse half of trials can stop
  type: asha
  grace_period: 2048
  reduction_factor: 2
fixed:
  scenario: paper
  timesteps: 4096
  num_envs: 4
  n_steps: 64
  batch_size: 256
  n_epochs: 2
  eval_freq: 2048
  eval_scenarios: [paper]
  eval_seeds: 1000-1001
  checkpoint_freq: 1024
  env: {reward_progress: 0, reward_collision: 100}
search:
  scale: {grid: [0.4, 0.8]}
  residual_gate: {uniform: [0.75, 2.0]}
  learning_rate: {loguniform: [1.0e-4, 1.0e-3]}
  seed: {randint: [0, 99]}
