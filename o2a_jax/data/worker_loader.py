"""`ProcessPairLoader`: the `PairLoader`'s batches, decoded in worker processes (grain).

Decoding a pair record holds the GIL for about half of its CPU time, so decode threads stop
scaling near 2x; worker processes each have their own. The order, skip replacement,
augmentation and `state()` / `restore()` are the `PairLoader`'s (module doc of
o2a_jax.data.pair_loader): each worker holds a copy of the loader's `PairBatcher` and builds whole
batches, so the batches are bitwise those of a `PairLoader` with the same settings, and a state
saved by either loader restores in the other.

Pipeline (grain): `MapDataset.range(t0, t1)` over linear batch numbers t = epoch x
batches_per_epoch + batch, mapped to `PairBatcher.make_batch`, `mp_prefetch` over
`worker_processes` spawned processes; worker w builds the batches t0 + w, t0 + w + N, ... and
grain interleaves them back in order. The arrays come back through a ring of reused
shared-memory slots per worker (o2a_jax.data.batch_slots), copied out here. `restore()` ends
the workers and the next batch starts new ones at the restored position.

Errors: a `SampleSkipped` is a counted skip in the worker (as in the `PairLoader`); any other
exception is raised in the main process with its message, the note naming the source index and
the worker's traceback (an exception that cannot be pickled arrives as a RuntimeError carrying
its type and message). `close()` ends the workers; a worker whose parent process died exits
by itself within `PARENT_POLL_S`. Workers keep freed memory for reuse (`_keep_freed_memory`).
"""

from __future__ import annotations

import ctypes
import logging
import os
import pickle
import threading
import time
from typing import Any

from .batch_slots import SlotReader, SlotRef, SlotWriter
from .pair_loader import PairBatcher, PairLoader, PairSource, Record

log = logging.getLogger(__name__)

PARENT_POLL_S = 0.5
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters (malloc.h)
_ENDLESS = 2**62
"""Linear batch numbers of a loader without `num_epochs`: never reached."""


class _BatchAt:
    """Linear batch number -> ((epoch, batch), slot of the stacked records, skips); runs in the
    workers, each with its own ring of `slots` shared-memory slots."""

    def __init__(self, batcher: PairBatcher, batches_per_epoch: int, slots: int) -> None:
        self.batcher, self.batches_per_epoch = batcher, batches_per_epoch
        self.writer = SlotWriter(slots)

    def __call__(self, linear: int) -> tuple[tuple[int, int], SlotRef, dict]:
        epoch, batch = divmod(int(linear), self.batches_per_epoch)
        try:
            records, skipped = self.batcher.make_batch(epoch, batch)
            ref = self.writer.put(records)
        except Exception as err:
            raise portable_error(err) from None
        return (epoch, batch), ref, skipped


def portable_error(err: Exception) -> Exception:
    """`err` if it survives pickling (its notes included), else a RuntimeError saying it all."""
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:  # noqa: BLE001 - any failure to pickle means: send it as text
        notes = "".join(f"\n{n}" for n in getattr(err, "__notes__", ()))
        return RuntimeError(f"{type(err).__qualname__}: {err}{notes}")


def _keep_freed_memory() -> None:
    """glibc only: keep freed decode buffers in the heap (no mmap per large array, no trimming),
    so a batch reuses the pages of the one before instead of faulting in fresh zeroed pages
    (~900 page faults per sd15 pair otherwise; benchmarks/README.md, "Input pipeline")."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        ok = libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20) and libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30)
    except (OSError, AttributeError):
        ok = False
    if not ok:
        log.info("worker process: glibc mallopt unavailable; decode buffers come from mmap")


def _worker_start(worker_index: int, worker_count: int) -> None:
    """Worker start-up: malloc settings, and a daemon thread that ends this process once its
    parent has died (a SIGKILL of the training process gives the workers no chance to be
    told)."""
    del worker_index, worker_count
    _keep_freed_memory()
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


class ProcessPairLoader(PairLoader):
    """A `PairLoader` (same arguments, `workers` = 1) whose batches are built by
    `worker_processes` spawned processes.

    `prefetch` is the batches each worker keeps ready (at least 1); each worker holds 2 x
    prefetch + 2 host-local batches in shared memory (sd15, 96 pairs per host at prefetch 2:
    ~1.5 GiB per worker). The source travels to the workers by pickle (shard readers re-open
    their files there, `ShardReader.__reduce__`); one that cannot is refused here with a
    TypeError naming it.
    """

    def __init__(self, source: PairSource, *, worker_processes: int, **kwargs: Any) -> None:
        if worker_processes < 1:
            raise ValueError(f"worker_processes: {worker_processes}, expected >= 1")
        if kwargs.get("workers", 1) != 1:
            raise ValueError(
                f"workers: {kwargs['workers']} decode threads with worker_processes="
                f"{worker_processes}; each worker process decodes with one thread (workers=1)"
            )
        super().__init__(source, **kwargs)
        self.worker_processes = worker_processes
        self._iterator = None
        self._slots = SlotReader()
        self._check_picklable()

    def _check_picklable(self) -> None:
        import cloudpickle

        try:
            cloudpickle.dumps(self.batcher)
        except Exception as err:
            raise TypeError(
                f"worker_processes={self.worker_processes}: the source "
                f"{type(self.source).__name__} (or the augmentation) cannot be sent to worker "
                f"processes: {type(err).__name__}: {err}; use worker_processes=0"
            ) from err

    def _open_iterator(self):
        import grain

        start = self._epoch * self.batches_per_epoch + self._batch
        stop = _ENDLESS if self.num_epochs is None else self.num_epochs * self.batches_per_epoch
        buffer = max(1, self.prefetch)
        # in flight per worker: its queue and the interleave's buffer (buffer each), one being
        # written, one being copied out
        slots = 2 * buffer + 2
        dataset = (
            grain.MapDataset.range(start, stop)
            .map(_BatchAt(self.batcher, self.batches_per_epoch, slots))
            .to_iter_dataset(grain.ReadOptions(num_threads=0, prefetch_buffer_size=0))
            .mp_prefetch(
                grain.MultiprocessingOptions(
                    num_workers=self.worker_processes, per_worker_buffer_size=buffer
                ),
                worker_init_fn=_worker_start,
            )
        )
        return iter(dataset)

    def _next_item(self) -> tuple[tuple[int, int], Record, dict]:
        if self._iterator is None:
            self._iterator = self._open_iterator()
        (epoch, batch), ref, skipped = next(self._iterator)
        records = self._slots.take(ref)
        if (epoch, batch) != (self._epoch, self._batch):
            raise RuntimeError(
                f"ProcessPairLoader: workers returned batch ({epoch}, {batch}), expected "
                f"({self._epoch}, {self._batch})"
            )
        return self._advance(epoch, batch), records, skipped

    def _stop_producer(self) -> None:
        if self._iterator is not None:
            iterator, self._iterator = self._iterator, None
            self._slots.closing()
            iterator.close()
            self._slots.close()
