# The PNN dynamics ensemble, the learned evaluation environment (paper Eq. 10; PETS style).
# Meaning of every entry: flatness.models.pnn.PNNParams and flatness.models.dynamics.
# model.quality.* (either model): the open-loop predictions on the test coils against
# persistence and a linear model, flatness.models.dynamics.QualitySettings.
defaults:
  - /schema/model@_here_
  - _self_

name: pnn
pnn:
  ensemble_size: 7        # E members, each on its own bootstrap resample
  num_elites: 5           # K best on the validation coils, used for prediction
  hidden_sizes: [64, 64]
  activation: relu
  lr: 1.0e-3
  weight_decay: 5.0e-3    # L2 on the weights
  batch_size: 256
  max_epochs: 100
  patience: 5             # early stopping on the validation NLL
  seed: 0                # independent of the training seed: one model per dataset
