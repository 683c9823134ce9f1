# Local parallel sweeps with Hydra's joblib launcher (processes). n_jobs: parallel runs;
# each run uses torch's threads, so on 2 cores 2 jobs of 1 thread is a fair start:
#   flatness-train -m experiment=paper_fig3b hydra/launcher=local
defaults:
  - joblib

n_jobs: 2
backend: loky
