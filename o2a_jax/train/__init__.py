"""Training: state, step, sharding, optimizer, loss, metric writers and the loop.

Its configs, TrainConfig and ParallelConfig, are o2a_jax.run_config (below
o2a_jax.experiment, so that reading a config imports nothing of this package).

- `sharding`: the `data` x `fsdp` mesh, layouts, host -> global batches, the shard_map wrapper;
- `state`: TrainState, its layout, fresh / restored / --init-from first states;
- `step`: per-device gradients and the update, `make_train_step`;
- `setup`: `setup(cfg, mesh)`, the one place a step is built from a config;
- `optim`, `losses`: AdamW with the official groups and lr; the symmetry-aware ROC loss;
- `writers`, `loop`: metrics.jsonl / TensorBoard, and `train(cfg, workdir)`;
- `validation`: the loss on `data.validation`'s held-out pairs (evaluation mode, no update);
- the loop's parts: `device_prefetch` (placed batches ahead), `metric_window` (window metrics
  and the skip guard), `host_reads` (the one device -> host read), `stop_signals` (SIGTERM and
  time budget across processes), `step_cost` (the compiled step's FLOPs, memory and hardware
  FLOP utilisation).
"""
