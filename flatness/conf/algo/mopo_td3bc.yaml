# TD3+BC trained on the log and on short rollouts of the run's learned model (MOPO-style, see
# flatness/objectives/model_based.py): the model's reward minus penalty x its disagreement.
# The model is the run's evaluation model: model=pnn (any mdp) or model=offset_free (mdp=history).
defaults:
  - td3bc
  - _self_

name: mopo_td3bc
loss:   # TD3+BC as SQLLoss computes it (2 critics, the actor on the first), whose
        # behaviour cloning reads the "logged" flag: only the log's actions are cloned
  _target_: flatness.objectives.SQLLoss
  actor_q_aggregation: first
model_based:
  rollout_length: 5     # [steps] per model rollout
  penalty: 1.0          # reward - penalty * model disagreement [I]
  real_ratio: 0.5       # share of each batch from the log
  rollout_starts: 1024  # logged train states per refresh (never a val or test coil)
  refresh_every: 250    # [updates] between refreshes, each with the current actor
  retain: 10            # refreshes the model replay buffer holds
  noise: 0.1            # exploration noise on the scaled action in rollouts
