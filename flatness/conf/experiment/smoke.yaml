# @package _global_
# End to end in well under a minute on 2 cores (tests): a small mill, a small model, a short
# training. `flatness-train experiment=smoke`.
defaults:
  - override /logger: csv

# the small simulated mill: flatness/conf/experiment_data/smoke_synthetic.yaml (data=synthetic only)
model:
  pnn:
    max_epochs: 5
  quality:
    horizons: [1, 10]
    max_windows: 500
algo:
  networks:
    hidden_sizes: [64, 64]
clone:   # the behaviour clone of a mill's own data (data=historian)
  networks:
    hidden_sizes: [64, 64]
train:
  steps: 600
  eval_every: 100
  checkpoint_every: 200
  log_every: 50
eval:
  episodes: 16
  final_episodes: 32
  steady_horizon: 140  # the smoke mill's coils are 200 samples (199 transitions)
  clone_steps: 300
  fqe_steps: 200       # mdp=history runs: FQE's second opinion, coarser
