"""Spies on the training loop: `DispatchSpy` times each dispatch of the compiled step and when
its loss is ready; `spy_reads` records every device->host read with the step count at the time."""

from __future__ import annotations

import queue
import threading
import time

import jax
import jax.numpy as jnp

from o2a_jax.checkpoint import Checkpointer
from o2a_jax.train import host_reads
from o2a_jax.train import loop as loop_module


class _Timed:
    """The compiled step, its dispatches reported to a DispatchSpy (the rest delegated)."""

    def __init__(self, compiled, spy):
        self._compiled, self._spy = compiled, spy

    def __call__(self, state, batch, rng):
        self._spy.dispatching()
        state, metrics = self._compiled(state, batch, rng)
        self._spy.watch(metrics["loss"])
        return state, metrics

    def __getattr__(self, name):
        return getattr(self._compiled, name)


class DispatchSpy:
    """Wraps the loop's compiled step: counts dispatches and records, per step, the host time
    of the dispatch and (from a watcher thread) the time the step's loss became ready."""

    def __init__(self, monkeypatch):
        self.count = 0
        self.dispatched: list[float] = []
        self.ready: list[float] = []
        self._outputs: queue.Queue = queue.Queue()
        self._watcher = threading.Thread(target=self._watch, daemon=True)
        self._watcher.start()
        real = loop_module.compile_step

        def compile_step(*args):
            compiled, seconds = real(*args)
            return _Timed(compiled, self), seconds

        monkeypatch.setattr(loop_module, "compile_step", compile_step)

    def dispatching(self):
        self.dispatched.append(time.perf_counter())
        self.count += 1

    def watch(self, loss):
        self._outputs.put(loss)

    def _watch(self):
        while (loss := self._outputs.get()) is not None:
            jax.block_until_ready(loss)
            self.ready.append(time.perf_counter())

    def finish(self):
        self._outputs.put(None)
        self._watcher.join(timeout=60)


CONVERSIONS = ("__array__", "__float__", "__int__", "__bool__", "__index__", "item", "tolist")


def spy_reads(monkeypatch, spy):
    """Record the device->host reads as (steps dispatched so far, label): each
    `host_reads.fetch` call ("fetch"), each `host_reads.on_host` call ("host", a CPU value),
    and each other `jax.device_get` or conversion of a jax.Array (np.asarray, float, int,
    bool, .item(), .tolist()): "save" inside `Checkpointer.save`, else "other"."""
    reads, where = [], ["other"]
    contexts = ("fetch", "host", "save")

    def spied(label, call):
        def wrapped(*args, **kwargs):
            outer = where[0]
            if label in contexts:
                if label != "save" or outer != "save":
                    reads.append((spy.count, label))
                where[0] = label
            elif outer in ("other", "save"):
                reads.append((spy.count, outer))
            try:
                return call(*args, **kwargs)
            finally:
                where[0] = outer

        return wrapped

    monkeypatch.setattr(host_reads, "fetch", spied("fetch", host_reads.fetch))
    monkeypatch.setattr(host_reads, "on_host", spied("host", host_reads.on_host))
    monkeypatch.setattr(jax, "device_get", spied("read", jax.device_get))
    monkeypatch.setattr(Checkpointer, "save", spied("save", Checkpointer.save))
    array_type = type(jnp.zeros(()))
    for name in CONVERSIONS:
        monkeypatch.setattr(array_type, name, spied("read", getattr(array_type, name)))
    return reads
