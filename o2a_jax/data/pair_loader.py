"""`PairLoader`: deterministic, resumable, multi-process batches of pair records (imported
through o2a_jax.data.loader, which also builds loaders from a config).

Order. Epoch `e` visits the source in the permutation `default_rng([seed, e]).permutation(n)`
(identity without shuffling). Global batch `b` of an epoch holds permutation positions
`[b G, (b + 1) G)`, G = global batch size; process `p` of `P` takes the contiguous slice
`[b G + p L, b G + (p + 1) L)`, L = G / P, so the processes' batches are disjoint and together
cover every pair once per epoch (the last `n mod G` positions are dropped).

Skips. A position whose sample raises `SampleSkipped` is replaced by the next permutation position
that works (`(q + j) mod n`, j = 1, 2, ...), counted by reason; the rule depends only on the
position, so replays are exact. Augmentation (optional) receives a generator seeded by
(seed, epoch, source index).

State. `state()` is a JSON-able dict naming the next global batch (epoch, batch) plus the skip
tally; `restore(state)` makes the loader yield exactly the batch an uninterrupted run would
yield next. It is per-process data but identical on every process (the position is global), and
restoring with another process count keeps the global order.

Prefetch: a background thread prepares up to `prefetch` batches (`workers` threads decode the
records of one batch in parallel; results do not depend on either setting). `PairBatcher` holds
the rules above and builds a batch; `worker_loader.ProcessPairLoader` runs copies of it in
worker processes and yields the same batches.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

import numpy as np

from .record import stack_records
from .skips import SampleSkipped, SkipCounter

log = logging.getLogger(__name__)

STATE_VERSION = 1
AUGMENT_STREAM = 11

Record = dict[str, np.ndarray]
Augment = Callable[[Record, np.random.Generator], Record]


class PairSource(Protocol):
    """Random access to pair records: `len(source)`, `source[i]` (may raise SampleSkipped)."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Record: ...


class PairBatcher:
    """Builds batch `(epoch, batch)` of one process: the order, skip and augmentation rules of
    the module doc, as a pure function of the position. It holds no threads or files of its own,
    so worker processes receive a copy and build the same batches (o2a_jax.data.worker_loader).
    """

    def __init__(
        self, source: PairSource, *, global_batch_size: int, process_index: int,
        process_count: int, seed: int, shuffle: bool, augment: Augment | None,
        max_replacements: int,
    ) -> None:  # fmt: skip
        self.source = source
        self.num_examples = len(source)
        self.global_batch_size = global_batch_size
        self.process_index = process_index
        self.local_batch_size = global_batch_size // process_count
        self.seed, self.shuffle, self.augment = seed, shuffle, augment
        self.max_replacements = max_replacements
        self._perm_cache: tuple[int, np.ndarray] | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_perm_cache": None}

    def permutation(self, epoch: int) -> np.ndarray:
        """(n,) int64 source indices of `epoch` in visiting order."""
        cached = self._perm_cache
        if cached is not None and cached[0] == epoch:
            return cached[1]
        if self.shuffle:
            perm = np.random.default_rng([self.seed, epoch]).permutation(self.num_examples)
        else:
            perm = np.arange(self.num_examples)
        self._perm_cache = (epoch, perm)
        return perm

    def local_positions(self, batch: int) -> range:
        """Permutation positions of this process's slice of global batch `batch`."""
        start = batch * self.global_batch_size + self.process_index * self.local_batch_size
        stop = min(start + self.local_batch_size, self.num_examples)
        return range(start, stop)

    def fetch(self, epoch: int, perm: np.ndarray, position: int) -> tuple[Record, dict]:
        """The record at `position` (or its replacement) and the skips met on the way; any other
        error gets a note naming the source index, epoch and position."""
        skipped: dict[str, int] = {}
        n = self.num_examples
        for j in range(self.max_replacements):
            index = int(perm[(position + j) % n])
            try:
                record = self.source[index]
                if self.augment is not None:
                    rng = np.random.default_rng([self.seed, AUGMENT_STREAM, epoch, index])
                    record = self.augment(record, rng)
                return record, skipped
            except SampleSkipped as err:
                skipped[err.reason] = skipped.get(err.reason, 0) + 1
                log.debug("pair %d skipped (%s), replacing", index, err)
            except Exception as err:
                err.add_note(
                    f"PairLoader: source index {index} (epoch {epoch}, position {position})"
                )
                raise
        raise RuntimeError(
            f"PairLoader: {self.max_replacements} consecutive samples from position {position} "
            f"of epoch {epoch} were skipped ({skipped}); check the source"
        )

    def make_batch(
        self, epoch: int, batch: int, pool: ThreadPoolExecutor | None = None
    ) -> tuple[Record, dict]:
        """(stacked records of this process's slice of batch `batch`, skips by reason)."""
        perm = self.permutation(epoch)
        positions = list(self.local_positions(batch))
        if pool is not None:
            results = list(pool.map(lambda q: self.fetch(epoch, perm, q), positions))
        else:
            results = [self.fetch(epoch, perm, q) for q in positions]
        skipped: dict[str, int] = {}
        for _, s in results:
            for k, v in s.items():
                skipped[k] = skipped.get(k, 0) + v
        return stack_records([r for r, _ in results]), skipped


class PairLoader(Iterator[Record]):
    """Host-local batches (leading axis `global_batch_size / process_count`) of pair records.

    Args:
      source: random-access pair source (synthetic source, reader, ShardedPairSource).
      global_batch_size: records per step over all processes (divisible by process_count).
      process_index, process_count: this process and the process count (pass
        `jax.process_index()` / `jax.process_count()`; defaults 0 / 1).
      seed: shuffling and augmentation seed. shuffle: permute each epoch.
      drop_remainder: drop the last partial global batch (required with several processes);
        False yields it smaller (single process only).
      prefetch: batches prepared ahead by a background thread (0 = synchronous).
      augment: optional `(record, rng) -> record` (o2a_jax.data.augment.Augmenter).
      num_epochs: stop after this many epochs (None = forever).
      workers: threads decoding the records of one batch.
      max_replacements: tries per position before giving up on skipped samples.
    """

    def __init__(
        self,
        source: PairSource,
        *,
        global_batch_size: int,
        process_index: int = 0,
        process_count: int = 1,
        seed: int = 0,
        shuffle: bool = True,
        drop_remainder: bool = True,
        prefetch: int = 2,
        augment: Augment | None = None,
        num_epochs: int | None = None,
        workers: int = 1,
        max_replacements: int = 64,
    ) -> None:
        n = len(source)
        if process_count < 1 or not 0 <= process_index < process_count:
            raise ValueError(
                f"process_index/process_count: expected 0 <= {process_index} < {process_count}"
            )
        if global_batch_size < 1 or global_batch_size % process_count:
            raise ValueError(
                f"global_batch_size: {global_batch_size} must be >= 1 and divisible by "
                f"process_count={process_count}"
            )
        if not drop_remainder and process_count > 1:
            raise ValueError("drop_remainder: False is only supported with one process")
        if n < 1 or (drop_remainder and n < global_batch_size):
            raise ValueError(f"source: {n} pairs, fewer than global_batch_size={global_batch_size}")
        if prefetch < 0 or workers < 1 or max_replacements < 1:
            raise ValueError(
                f"prefetch >= 0, workers >= 1, max_replacements >= 1 expected, got "
                f"{prefetch}, {workers}, {max_replacements}"
            )
        self.source = source
        self.num_examples = n
        self.global_batch_size = global_batch_size
        self.process_index, self.process_count = process_index, process_count
        self.seed, self.shuffle, self.drop_remainder = seed, shuffle, drop_remainder
        self.prefetch, self.num_epochs, self.workers = prefetch, num_epochs, workers
        full, rest = divmod(n, global_batch_size)
        self.batches_per_epoch = full + (0 if drop_remainder or rest == 0 else 1)
        self._epoch, self._batch = 0, 0
        self._skips = SkipCounter()
        self.batcher = PairBatcher(
            source, global_batch_size=global_batch_size, process_index=process_index,
            process_count=process_count, seed=seed, shuffle=shuffle, augment=augment,
            max_replacements=max_replacements,
        )  # fmt: skip
        self._thread: threading.Thread | None = None
        self._queue: queue.Queue | None = None
        self._stop = threading.Event()
        self._pool = ThreadPoolExecutor(workers) if workers > 1 else None

    # -- order -------------------------------------------------------------------------------
    def _make_batch(self, epoch: int, batch: int) -> tuple[Record, dict]:
        return self.batcher.make_batch(epoch, batch, self._pool)

    def _advance(self, epoch: int, batch: int) -> tuple[int, int]:
        batch += 1
        if batch >= self.batches_per_epoch:
            return epoch + 1, 0
        return epoch, batch

    def _finished(self, epoch: int) -> bool:
        return self.num_epochs is not None and epoch >= self.num_epochs

    # -- iteration ---------------------------------------------------------------------------
    @staticmethod
    def _put(out: queue.Queue, item: object, stop: threading.Event) -> None:
        """Block until `item` is queued or `stop` is set (a full queue never hangs close())."""
        while not stop.is_set():
            try:
                out.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def _producer(self, epoch: int, batch: int, out: queue.Queue, stop: threading.Event) -> None:
        try:
            while not stop.is_set() and not self._finished(epoch):
                item = (self._advance(epoch, batch), *self._make_batch(epoch, batch))
                self._put(out, item, stop)
                epoch, batch = item[0]
            self._put(out, None, stop)
        except BaseException as err:  # handed to the consumer, which re-raises it
            self._put(out, err, stop)

    def __next__(self) -> Record:
        if self._finished(self._epoch):
            raise StopIteration
        (self._epoch, self._batch), batch, skipped = self._next_item()
        self._skips.update(skipped)
        return batch

    def _next_item(self) -> tuple[tuple[int, int], Record, dict]:
        """(position after the batch, the batch, its skips); StopIteration at the end."""
        if self.prefetch == 0:
            batch, skipped = self._make_batch(self._epoch, self._batch)
            return self._advance(self._epoch, self._batch), batch, skipped
        if self._thread is None:
            self._start()
        item = self._queue.get()
        if item is None:
            raise StopIteration
        if isinstance(item, BaseException):
            raise item
        return item

    def __iter__(self) -> PairLoader:
        return self

    def _start(self) -> None:
        self._stop = threading.Event()
        self._queue = queue.Queue(maxsize=self.prefetch)
        self._thread = threading.Thread(
            target=self._producer,
            args=(self._epoch, self._batch, self._queue, self._stop),
            name="PairLoader-prefetch",
            daemon=True,
        )
        self._thread.start()

    def _stop_producer(self) -> None:
        """End the prefetch (prepared batches are dropped; the position is kept)."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread, self._queue = None, None

    def close(self) -> None:
        """Stop the prefetch thread and the decode pool; log the skip summary."""
        if self._thread is not None or self._skips.total:
            log.info("PairLoader: %s", self.skip_summary())
        self._stop_producer()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> PairLoader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- state -------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """JSON-able position of the next batch to be yielded (+ settings it depends on)."""
        return {
            "version": STATE_VERSION,
            "epoch": self._epoch,
            "batch": self._batch,
            "seed": self.seed,
            "shuffle": self.shuffle,
            "global_batch_size": self.global_batch_size,
            "num_examples": self.num_examples,
            "skips": self._skips.as_dict(),
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from `state` (from `state()`); ValueError naming a setting that differs."""
        if state.get("version") != STATE_VERSION:
            raise ValueError(
                f"loader state: version {state.get('version')!r}, expected {STATE_VERSION}"
            )
        for key in ("seed", "shuffle", "global_batch_size", "num_examples"):
            if state.get(key) != getattr(self, key):
                raise ValueError(
                    f"loader state: {key} = {state.get(key)!r} but this loader has "
                    f"{getattr(self, key)!r}; resuming would not reproduce the data order"
                )
        if not 0 <= int(state["batch"]) < self.batches_per_epoch or int(state["epoch"]) < 0:
            raise ValueError(f"loader state: position ({state['epoch']}, {state['batch']}) invalid")
        self._stop_producer()
        self._epoch, self._batch = int(state["epoch"]), int(state["batch"])
        self._skips = SkipCounter(state.get("skips", {}))

    def skip_summary(self) -> str:
        """One line: samples skipped in the batches yielded so far (+ the source's index skips)."""
        line = self._skips.summary("samples")
        source_skips = getattr(self.source, "skips", None)
        if isinstance(source_skips, SkipCounter) and source_skips.total:
            line += f"; while indexing the source {source_skips.summary('entries')}"
        return line

    @property
    def skips(self) -> dict[str, int]:
        """Skip counts by reason of the batches yielded so far."""
        return self._skips.as_dict()
