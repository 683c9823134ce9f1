"""Speed benchmarks: the wall time, throughput or memory of a stage, against its target.

* ``bench_simulate`` — simulating the embedded mill under its PI;
* ``bench_ingest`` — ingesting a historian Parquet log (rows/s, peak memory), replay sampling;
* ``bench_history`` — the history MDP's dataset: build time, size, sampling stacked batches;
* ``bench_replay`` — replay sampling: the TorchRL buffer against the index sampler it replaced;
* ``bench_losses`` — one training update of each loss, against TorchRL and d3rlpy, with the
  machine's GEMM roofline;
* ``bench_population`` — a sweep trained as one population against lone runs and d3rlpy;
* ``bench_train`` — the main job end to end: wall time and peak memory;
* ``bench_pnn`` — fitting the PNN and rolling out ``PNNEnv``;
* ``bench_offset_free`` — fitting the offset-free model and rolling out ``OffsetFreeEnv``;
* ``bench_model_based`` — model-based SQL and the residual on the MPC against model-free SQL;
* ``bench_mpc`` — one step of the learned MPC: eager, TorchScript, ONNX;
* ``bench_stands`` — the exported MPC's control step and SQL's update rate, per stand.
"""
