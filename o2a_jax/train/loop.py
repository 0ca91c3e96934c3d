"""The training loop: `train(cfg, workdir)` runs one experiment end to end.

Mesh -> input -> `setup` (model, optimizer, layouts, step) -> first state -> compile once ->
steps, with metrics every `log_every`, checkpoints every `checkpoint_every` and at the ends of
`keep_epochs` (kept), the validation loss at `validation_steps` (train/validation.py), a clean
stop on SIGTERM or a spent time budget (saving the current step), and `TrainingDiverged` after
`max_consecutive_skips` non-finite updates in a row. The work-dir layout: o2a_jax.experiment.

The host never waits on the devices per step: batches are placed `device_prefetch` steps
ahead (train/device_prefetch.py), the host dispatches up to that many steps ahead of the
devices, and step metrics stay on the devices until a log or checkpoint step reads the window
(train/metric_window.py; every device->host read goes through train/host_reads.py; a
validation reads its losses once). Stopping is agreed between processes at log / checkpoint
steps and every few seconds of steps (train/stop_signals.py).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax

from o2a_jax.checkpoint import Checkpointer, WorkDir, run_tree
from o2a_jax.config import to_dict
from o2a_jax.data.loader import PairLoader, loader_from_config
from o2a_jax.data.source_factory import open_source
from o2a_jax.experiment import ExperimentConfig
from o2a_jax.inference.query_latents import check_query_latents
from o2a_jax.train import host_reads, sharding
from o2a_jax.train.device_prefetch import DevicePrefetch
from o2a_jax.train.metric_window import MetricWindow, TrainingDiverged
from o2a_jax.train.setup import TrainSetup, setup
from o2a_jax.train.state import initial_state
from o2a_jax.train.step import compile_step
from o2a_jax.train.step_cost import StepCost, format_hfu
from o2a_jax.train.stop_signals import StopSignals
from o2a_jax.train.validation import Validation, open_pairs
from o2a_jax.train.writers import MetricWriter

log = logging.getLogger(__name__)

__all__ = ["TrainingDiverged", "make_loader", "setup_compilation_cache", "train"]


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


@dataclasses.dataclass
class _Run:
    """What the steps need: the resolved config, files, mesh, loader, setup, writers."""

    cfg: ExperimentConfig
    files: WorkDir
    mesh: jax.sharding.Mesh
    loader: PairLoader
    built: TrainSetup
    checkpointer: Checkpointer
    writer: MetricWriter
    stop: StopSignals
    config_dict: dict
    summary: dict[str, Any]
    validation: Validation | None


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
    files = WorkDir(Path(workdir).absolute())
    files.root.mkdir(parents=True, exist_ok=True)
    setup_compilation_cache(cfg.train.compile_cache_dir or files.compile_cache)
    mesh = _make_mesh(cfg)
    cfg, source = _resolve_length(cfg, source)
    validation_pairs = open_pairs(cfg)
    loader = make_loader(cfg, source)
    config_dict = to_dict(cfg)
    if jax.process_index() == 0:
        files.config.write_text(json.dumps(config_dict, indent=2) + "\n")

    built = setup(cfg, mesh, model)
    tc = cfg.train
    checkpointer = _checkpointer(files, cfg)
    state, rng, data_state, origin = initial_state(
        cfg=cfg,
        built=built,
        mesh=mesh,
        checkpointer=checkpointer,
        resume=resume,
        resume_from=resume_from,
        init_from=init_from,
    )
    check_query_latents(cfg.data, cfg.model, source, state.params)
    if data_state is not None:
        loader.restore(data_state)
    start_step, skipped = (int(x) for x in host_reads.fetch((state.step, state.skipped)))
    log.info("state: %s at step %d", origin, start_step)
    summary: dict[str, Any] = {"origin": origin, "start_step": start_step}
    validation = None
    if validation_pairs is not None:
        validation = Validation(validation_pairs, model=built.model, train_cfg=tc, mesh=mesh)
    run = _Run(
        cfg, files, mesh, loader, built, checkpointer, MetricWriter(files),
        StopSignals(tc.max_train_seconds, run_ahead=tc.device_prefetch), config_dict, summary,
        validation,
    )  # fmt: skip
    steps = _Steps(run, state, rng, start_step, skipped)
    return _run_steps(run, steps, tc.profile_steps if profile_steps is None else profile_steps)


def _make_mesh(cfg: ExperimentConfig) -> jax.sharding.Mesh:
    """The `data` x `fsdp` mesh of `cfg.parallel` over every device, checked against the
    config (the recipe's deviations logged)."""
    mesh = sharding.make_mesh(shape=cfg.parallel.resolve(jax.device_count()))
    cfg.train.check_devices(mesh.size)
    for note in cfg.train.recipe_notes(mesh.size):
        log.warning("not the recipe's step: %s", note)
    log.info("mesh: %s over %d processes", dict(mesh.shape), jax.process_count())
    return mesh


def _checkpointer(files: WorkDir, cfg: ExperimentConfig) -> Checkpointer:
    """The run's checkpoints: the latest `max_to_keep`, and the ends of `keep_epochs` kept."""
    tc = cfg.train
    return Checkpointer(
        files.checkpoints,
        max_to_keep=tc.max_to_keep,
        keep_steps=tc.epoch_end_steps(tc.keep_epochs),
        async_save=tc.async_checkpoint,
    )


def _run_steps(run: _Run, steps: _Steps, profile_steps: int) -> dict[str, Any]:
    """Run `steps`, then close what the run opened; the run's summary with the final state."""
    try:
        steps.run(profile_steps)
        run.summary.update(
            final_step=int(host_reads.fetch(steps.state.step)), last_metrics=steps.last
        )
    finally:
        steps.close()
        run.stop.restore()
        run.checkpointer.close()
        run.writer.close()
        close = getattr(run.loader, "close", None)
        if callable(close):
            close()
    run.summary["state"] = steps.state
    return run.summary


def _resolve_length(cfg: ExperimentConfig, source) -> tuple[ExperimentConfig, Any]:
    """(cfg with an epoch-based length resolved from the source's size, the source)."""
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
    return cfg, source


class _Steps:
    """The step loop of one run: dispatch, prefetch, bounded run-ahead, windows, saves."""

    def __init__(self, run: _Run, state, rng, start_step: int, skipped_before: int):
        tc = run.cfg.train
        self.ctx, self.tc, self.state, self.rng = run, tc, state, rng
        self.start_step, self.skipped_total = start_step, skipped_before
        self.feed = DevicePrefetch(
            iter(run.loader),
            run.loader.state,
            run.mesh,
            depth=tc.device_prefetch,
            limit=tc.steps - start_step,
        )
        self.window = MetricWindow(tc.max_consecutive_skips)
        self.keep_steps = frozenset(tc.epoch_end_steps(tc.keep_epochs))
        self.validation_steps = tc.validation_steps() if run.validation else frozenset()
        self.in_flight: collections.deque = collections.deque()
        self.last: dict[str, float] = {}
        self.cost: StepCost | None = None
        self._profiling_until: int | None = None  # step at which tracing stops; -1 once stopped

    def run(self, profile_steps: int) -> None:
        tc, run = self.tc, self.ctx
        if self.start_step >= tc.steps:
            return
        compiled = self._compile()
        if run.validation is not None:
            seconds = run.validation.compile(*self._structs())
            log.info("validation step compiled in %.1f s", seconds)
        run.stop.start(self.start_step)
        self._window_start, self._wait_before = time.perf_counter(), self.feed.wait_seconds
        for step in range(self.start_step, tc.steps):
            done = step + 1
            batch, data_state = self.feed.pop()
            self.state, metrics = compiled(self.state, batch, self.rng)
            self.window.append(done, metrics)
            self.feed.fill()  # the next batches go to the devices while this step runs
            self._bound_run_ahead(metrics)
            self._profile(step, done, profile_steps, metrics)
            log_step = done % tc.log_every == 0 or done == tc.steps
            save_step = (
                done % tc.checkpoint_every == 0 or done == tc.steps or done in self.keep_steps
            )
            halt = run.stop.check(done, sync_step=log_step or save_step)
            if log_step or save_step or halt:
                self.window.read()  # the skip guard, before any save
            if log_step or halt:
                self._log(done)
            if done in self.validation_steps and not halt:
                self._validate(done)
            if save_step or halt:
                run.checkpointer.save(
                    done, run_tree(self.state, self.rng), data_state, run.config_dict
                )
            if halt:
                log.warning("%s: saved step %d, stopping", halt, done)
                run.summary["stopped_early"] = halt
                break

    def _compile(self):
        run = self.ctx
        compiled, seconds = compile_step(
            run.built.step,
            *self._structs(),
            sharding.structs(self.rng, sharding.replicated(run.mesh)),
        )
        run.summary["compile_seconds"] = seconds
        log.info("train step compiled in %.1f s", seconds)
        # a device this process drives: another process's device has no memory stats here
        self.cost = StepCost.of(compiled, run.mesh.local_devices[0])
        run.summary["step_cost"] = self.cost
        log.info("%s", self.cost.memory_line(_per_device_bytes(self.feed.peek(), run.mesh)))
        return compiled

    def _structs(self) -> tuple[Any, Any]:
        """ShapeDtypeStructs of the state and of a global batch, with their shardings."""
        mesh = self.ctx.mesh
        state = sharding.structs_like(self.state, jax.tree.map(lambda x: x.sharding, self.state))
        return state, sharding.structs(self.feed.peek(), sharding.batch_sharding(mesh))

    def _bound_run_ahead(self, metrics: dict) -> None:
        """Wait until at most `device_prefetch` dispatched steps are unfinished (no read)."""
        self.in_flight.append(metrics["loss"])
        while len(self.in_flight) > self.tc.device_prefetch:
            jax.block_until_ready(self.in_flight.popleft())

    def _profile(self, step: int, done: int, profile_steps: int, metrics: dict) -> None:
        if profile_steps and self._profiling_until is None and step == self.start_step:
            jax.profiler.start_trace(str(self.ctx.files.profile))
            self._profiling_until = done + profile_steps
        elif self._profiling_until is not None and done == self._profiling_until:
            jax.block_until_ready(metrics)  # the traced steps' device work, complete
            jax.profiler.stop_trace()
            self._profiling_until = -1

    def _log(self, done: int) -> None:
        """Write the window's line (metrics.jsonl, TensorBoard, the log) and start a new one."""
        tc, run = self.tc, self.ctx
        elapsed = max(time.perf_counter() - self._window_start, 1e-9)
        host = self.window.means()
        steps = len(self.window)
        self.skipped_total += int(host["skipped"])
        step_seconds = elapsed / steps
        updates = done - self.skipped_total
        lr = host_reads.on_host(run.built.schedule, max(updates - 1, 0))  # of the last update
        host.update(
            lr=lr,
            step_seconds=step_seconds,
            steps_per_sec=1.0 / step_seconds,
            pairs_per_sec=tc.global_batch_size / step_seconds,
            data_wait_frac=(self.feed.wait_seconds - self._wait_before) / elapsed,
            skipped_total=float(self.skipped_total),
        )
        figures = self.cost.throughput(step_seconds)
        host["compiled_tflops_per_device"] = figures["compiled_tflops_per_device"]
        if figures["hfu"] is not None:
            host["hfu"] = figures["hfu"]
        run.writer.write(done, host)
        log.info(
            "step %d/%d loss %.5f step %.3f s pairs/s %.1f compiled TFLOP/s/device %.3g "
            "HFU %s (incl. remat, of bf16 peak) ETA %s",
            done,
            tc.steps,
            host["loss"],
            step_seconds,
            host["pairs_per_sec"],
            figures["compiled_tflops_per_device"],
            format_hfu(figures["hfu"]),
            _hms((tc.steps - done) * step_seconds),
        )
        self.last = host
        self.window.clear()
        self._window_start, self._wait_before = time.perf_counter(), self.feed.wait_seconds

    def _validate(self, done: int) -> None:
        """Write the validation loss of the state after step `done` (one host read)."""
        run, start = self.ctx, time.perf_counter()
        val_loss = run.validation.loss(self.state)
        run.writer.write(done, {"val_loss": val_loss})
        seconds = time.perf_counter() - start
        self._window_start += seconds  # the training window's step time leaves it out
        log.info("step %d/%d val_loss %.5f (%.1f s)", done, self.tc.steps, val_loss, seconds)
        run.summary["val_loss"] = val_loss

    def close(self) -> None:
        if self._profiling_until is not None and self._profiling_until >= 0:
            jax.profiler.stop_trace()


def _per_device_bytes(batch, mesh) -> int:
    """Bytes of one global batch per device (split over the mesh): array metadata, no read."""
    return sum(x.nbytes for x in jax.tree.leaves(batch)) // mesh.size


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"
