"""Data: a mill's log to a dataset on disk and batches for training.

=============  ==============================================================================
``historian``  reading a mill's CSV / Parquet export (``HistorianSpec``, chunked reads)
``validate``   the validation of a log: findings, their policies, the report (a package)
``mdp``        the MDPs: transitions from a log, the history MDP's frames and their stacking
``ingest``     log files → validated, split, normalised dataset on disk
``dataset``    the dataset's layout on disk: split by coil, loading, integrity check
``build``      the dataset stage: build or find in the cache (the simulated mill or a log)
``replay``     the replay buffer (``TensorDictReplayBuffer`` over ``GatherStorage``)
``limits``     the log's operating limits stored with a policy
=============  ==============================================================================

May import: the ground floor and ``plant`` (the simulated mill as a data source); never
``models``, ``envs`` or above.
"""
