"""flatness: offline reinforcement learning for strip flatness control in cold rolling.

The package is built in floors, each importing only the floors below it (the picture and the
rule: ``docs/architecture.md``; checked by ``tests/test_architecture.py``):

======================  =========================================================
``cli``                 the commands: Hydra, config files and the command line
``report``, ``export``  figures and Markdown of runs; a policy for deployment
``training``            settings, the loop, agents, the main job, populations, ``policy.pt``
``evaluation``          protocols, yardsticks, the evaluator, the zoo's ranking
``objectives``          the losses (``SQLLoss``, FQE, model rollouts) and their updater
``models``, ``envs``    networks, evaluation models, the learned MPC; TorchRL environments
``data``                historian logs, validation, the MDPs, datasets, the replay buffer
``plant``               the simulated stand, the factory PI, the oracle
``stand``, ``schema``,   the stand's description (its signals and who owns them), what a
``params``, ``cache``,   signal is, checked parameters, caches, the run directory
``runs``
======================  =========================================================
"""
