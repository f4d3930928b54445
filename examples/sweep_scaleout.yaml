# The training sweep of docs/sweeps.md's scale-out figure: 4 vapf-train trials (2 scales x 2 seeds)
# of 4096 timesteps on 16 envs, no early stopping, so every run does the same work whatever the
# number of workers. bash examples/sweep_scaleout.sh runs it with 1 and 2 workers.
name: scaleout
program: train
fixed:
  scenario: paper
  timesteps: 4096
  num_envs: 16
  n_steps: 64
  batch_size: 1024
  n_epochs: 2
  eval_freq: 4096           # held-out evaluations at the start and the end (the trial's metrics)
  eval_scenarios: [paper]
  eval_seeds: 1000-1001
  checkpoint_freq: 0
search:
  scale: {grid: [0.4, 0.8]}
  seed: {grid: [0, 1]}
