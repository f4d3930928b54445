# vapf-sweep examples/sweep_eval.yaml: the composite expert's obstacle gain and influence region on
# `paper` and `gap` (vapf-eval trials, a grid of 3 x 2 = 6 trials; seconds each).
name: eval_gains
program: eval
metric: formation_error_mean
mode: min
fixed:
  policy: composite
  scenario: [paper, gap]
  seeds: 0-3
search:
  env.k_o: {grid: [3, 5, 10]}
  env.delta0: {grid: [1.0, 1.5]}
