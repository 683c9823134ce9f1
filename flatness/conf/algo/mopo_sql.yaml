# SQL trained on the log and on short rollouts of the run's learned model (MOPO-style, see
# flatness/objectives/model_based.py): the model's reward minus penalty x its disagreement.
# The model is the run's evaluation model: model=pnn (any mdp) or model=offset_free (mdp=history).
defaults:
  - sql
  - _self_

name: mopo_sql
# algo.model_based.*: rollout length, penalty, the log's share of each batch, rollout starts
# (train coils only), refreshes and how many the model buffer keeps, exploration noise: the
# defaults of flatness.objectives.model_based.ModelBasedParams
model_based: {}
