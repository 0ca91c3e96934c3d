"""The training loop: `train(cfg, workdir)` runs one experiment end to end.

Mesh -> input -> `setup` (model, optimizer, layouts, step) -> first state -> compile once ->
steps, with metrics every `log_every`, checkpoints every `checkpoint_every`, a clean stop on
SIGTERM or a spent time budget (saving the current step), and `TrainingDiverged` after
`max_consecutive_skips` non-finite updates in a row. The work-dir layout: o2a_jax.experiment.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import numpy as np
from jax.experimental import multihost_utils

from o2a_jax.checkpoint import Checkpointer, run_tree
from o2a_jax.config import to_dict
from o2a_jax.data.loader import PairLoader, loader_from_config
from o2a_jax.data.source_factory import open_source
from o2a_jax.experiment import ExperimentConfig, WorkDir
from o2a_jax.train import sharding
from o2a_jax.train.setup import setup
from o2a_jax.train.state import initial_state
from o2a_jax.train.step import compile_step
from o2a_jax.train.writers import MetricWriter

log = logging.getLogger(__name__)


class TrainingDiverged(RuntimeError):
    """Too many consecutive non-finite updates: the run stops."""


def make_loader(cfg: ExperimentConfig, source=None) -> PairLoader:
    """This process's loader of host-local batches (global_batch_size / process_count pairs).

    `source` (random-access pairs) defaults to the one `cfg.data` names.
    """
    return loader_from_config(
        cfg.data,
        open_source(cfg.data) if source is None else source,
        global_batch_size=cfg.train.global_batch_size,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
    )


def setup_compilation_cache(directory: str | Path) -> None:
    """Enable JAX's persistent compilation cache in `directory` (every compile is cached)."""
    jax.config.update("jax_compilation_cache_dir", str(Path(directory).absolute()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


class _Preemption:
    """SIGTERM flag; with several processes, a process stops when any process got the signal."""

    def __init__(self):
        self.requested = False
        self._previous = signal.signal(signal.SIGTERM, self._handle)

    def _handle(self, signum, frame):
        del signum, frame
        self.requested = True

    def any_requested(self) -> bool:
        return _agree(self.requested)

    def restore(self) -> None:
        signal.signal(signal.SIGTERM, self._previous)


def _host_metrics(metrics: dict) -> dict[str, float]:
    return {k: float(v) for k, v in jax.device_get(metrics).items()}


def train(
    cfg: ExperimentConfig,
    workdir: str | Path,
    *,
    resume: bool = False,
    resume_from: str | None = None,
    init_from: str | None = None,
    profile_steps: int | None = None,
    source=None,
    model: nn.Module | None = None,
) -> dict[str, Any]:
    """Train `cfg` in `workdir`; returns a summary dict (final step, last metrics, timings).

    Writes `config.json` (resolved config), `checkpoints/`, `metrics.jsonl`, `tb/` and, with
    profiling, `profile/`. `source` replaces the configured pair source and `model` the
    configured One2Any (same call signature; tests and benchmarks).
    Raises TrainingDiverged after `max_consecutive_skips` consecutive non-finite updates.
    """
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    files = WorkDir(workdir)
    setup_compilation_cache(cfg.train.compile_cache_dir or files.compile_cache)

    # mesh
    mesh = sharding.make_mesh(shape=cfg.parallel.resolve(jax.device_count()))
    cfg.train.check_devices(mesh.size)
    log.info("mesh: %s over %d processes", dict(mesh.shape), jax.process_count())

    # input (an epoch-based length resolves from the source's size)
    source = open_source(cfg.data) if source is None else source
    if cfg.train.epochs:
        cfg = dataclasses.replace(cfg, train=cfg.train.for_dataset(len(source)))
        log.info(
            "length: %d epochs of %d pairs at batch %d = %d steps, decay over %d steps",
            cfg.train.epochs,
            len(source),
            cfg.train.global_batch_size,
            cfg.train.steps,
            cfg.train.decay_steps,
        )
    tc = cfg.train
    loader = make_loader(cfg, source)
    config_dict = to_dict(cfg)
    if jax.process_index() == 0:
        files.config.write_text(json.dumps(config_dict, indent=2) + "\n")

    # model, optimizer, layouts, step; then the first state
    built = setup(cfg, mesh, model)
    checkpointer = Checkpointer(
        files.checkpoints, max_to_keep=tc.max_to_keep, async_save=tc.async_checkpoint
    )
    state, rng, data_state, origin = initial_state(
        cfg=cfg,
        model=built.model,
        optimizer=built.optimizer,
        mesh=mesh,
        checkpointer=checkpointer,
        resume=resume,
        resume_from=resume_from,
        init_from=init_from,
    )
    if data_state is not None:
        loader.restore(data_state)
    start_step = int(state.step)
    log.info("state: %s at step %d", origin, start_step)

    iterator: Iterator = iter(loader)
    summary: dict[str, Any] = {"origin": origin, "start_step": start_step}
    writer = MetricWriter(files)
    preemption = _Preemption()
    profile_steps = tc.profile_steps if profile_steps is None else profile_steps
    profiling_until: int | None = None  # step at which to stop tracing; -1 once stopped
    try:
        compiled = None
        window_start, window_steps, data_wait, last = time.perf_counter(), 0, 0.0, {}
        loop_start = window_start
        for step in range(start_step, tc.steps):
            t_data = time.perf_counter()
            batch = sharding.host_to_global(next(iterator), mesh)
            data_wait += time.perf_counter() - t_data
            if compiled is None:
                batch_struct = sharding.structs(batch, sharding.batch_sharding(mesh))
                compiled, seconds = compile_step(
                    built.step,
                    sharding.structs_like(state, jax.tree.map(lambda x: x.sharding, state)),
                    batch_struct,
                    sharding.structs(rng, sharding.replicated(mesh)),
                )
                summary["compile_seconds"] = seconds
                log.info("train step compiled in %.1f s", seconds)
                window_start = loop_start = time.perf_counter()  # budgets exclude the compile
            state, metrics = compiled(state, batch, rng)
            window_steps += 1
            host = _host_metrics(metrics)
            done = step + 1
            if profile_steps and profiling_until is None and step == start_step:
                jax.profiler.start_trace(str(files.profile))
                profiling_until = done + profile_steps
            elif profiling_until is not None and done == profiling_until:
                jax.profiler.stop_trace()
                profiling_until = -1
            if host["consecutive_skips"] >= tc.max_consecutive_skips:
                raise TrainingDiverged(
                    f"step {done}: {int(host['consecutive_skips'])} consecutive updates had a "
                    f"non-finite loss or gradient (last loss {host['loss']}, grad_norm "
                    f"{host['grad_norm']}); stopping (train.max_consecutive_skips="
                    f"{tc.max_consecutive_skips})"
                )
            if done % tc.log_every == 0 or done == tc.steps:
                elapsed = time.perf_counter() - window_start
                rate = window_steps / max(elapsed, 1e-9)
                updates = done - int(state.skipped)
                host.update(
                    lr=float(built.schedule(max(updates - 1, 0))),  # of the last update
                    steps_per_sec=rate,
                    pairs_per_sec=rate * tc.global_batch_size,
                    data_wait_frac=data_wait / max(elapsed, 1e-9),
                    skipped_total=float(state.skipped),
                )
                writer.write(done, host)
                eta = (tc.steps - done) / max(rate, 1e-9)
                log.info(
                    "step %d/%d loss %.5f pairs/s %.1f ETA %s",
                    done,
                    tc.steps,
                    host["loss"],
                    host["pairs_per_sec"],
                    _hms(eta),
                )
                window_start, window_steps, data_wait = time.perf_counter(), 0, 0.0
            last = host
            stop = preemption.any_requested()
            out_of_time = bool(tc.max_train_seconds) and _agree(
                time.perf_counter() - loop_start > tc.max_train_seconds
            )
            if done % tc.checkpoint_every == 0 or done == tc.steps or stop or out_of_time:
                checkpointer.save(done, run_tree(state, rng), loader.state(), config_dict)
            if stop or out_of_time:
                reason = "SIGTERM" if stop else f"time budget {tc.max_train_seconds:g} s spent"
                log.warning("%s: saved step %d, stopping", reason, done)
                summary["stopped_early"] = reason
                break
        summary.update(final_step=int(state.step), last_metrics=last)
    finally:
        if profiling_until is not None and profiling_until >= 0:
            jax.profiler.stop_trace()
        preemption.restore()
        checkpointer.close()
        writer.close()
        close = getattr(loader, "close", None)
        if callable(close):
            close()
    summary["state"] = state
    return summary


def _agree(flag: bool) -> bool:
    """True if `flag` is True on any process (every process calls; process-local otherwise)."""
    if jax.process_count() == 1:
        return flag
    return bool(np.any(multihost_utils.process_allgather(np.asarray([flag], np.int32))))


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"
