"""Batched evaluation runs: an `inference.session.InferenceSession` over a pair source.

Each batch is one `session.predict` call (an evaluation session pads every batch to its
`batch_size`, so one shape compiles; the padding is dropped). The first batch is predicted once
before the run (a warm-up whose result is discarded; its wall time, compilation included, is
`RunOutput.warmup_s`), so every timed call runs the compiled program: the run's batch j uses the
session's solver key of batch j + 1.

A query is *invalid* when it has fewer than `min_points` mask pixels or the solver reports a
failure; its relative pose is then the identity (the official fallback, so its prediction is
`T_ref`) and `valid` is False (`failures` decides whether it is scored with that pose or as a
failure). Pairs a source cannot build raise `SampleSkipped`; the run records their indices and
reasons (`RunOutput.skipped`) and goes on.

Sources are random-access (`len` + `source[i] -> EvalPair`), so `max_pairs` and the progress
bar's ETA are exact. A batch never mixes two tracking sequences (`PairMeta.sequence`); inputs
shared by a sequence (its encoded reference) are computed once per sequence (`sequence_inputs`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..data.pairs import View
from ..data.record import PAIR_FIELDS
from ..data.skips import SampleSkipped, SkipCounter
from ..inference.session import InferenceSession
from .progress import ProgressBar

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PairMeta:
    """Where a pair comes from (BOP ids for the results CSV; 0 when the source has none).

    scene_id, im_id: the query image; ref_scene_id, ref_im_id: the reference image; obj_id: the
    object; sequence: tracking sequence key (pairs of one sequence share one reference).
    """

    scene_id: int = 0
    im_id: int = 0
    obj_id: int = 0
    ref_scene_id: int = 0
    ref_im_id: int = 0
    sequence: str = ""


@dataclass(frozen=True)
class EvalPair:
    """One pair to evaluate: its ids, its pair record, and optionally the full query view.

    query_view: the full-resolution query (test depth for VSD); None when the source cannot
    give it (VSD is then not computed).
    """

    meta: PairMeta
    record: Mapping[str, np.ndarray]
    query_view: View | None = None


class EvalPairSource(Protocol):
    """Random-access evaluation pairs; `source[i]` may raise `SampleSkipped`, `meta(i)` gives
    pair i's ids without reading its files (to count a skipped pair against its object)."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> EvalPair: ...

    def meta(self, index: int) -> PairMeta: ...


@dataclass
class PairOutcome:
    """The hot path's output for one pair (host numpy, float64 poses in metres).

    pred_rel_pose: predicted reference-camera -> query-camera transform (identity if invalid).
    pred_pose: predicted absolute query pose `pred_rel_pose @ ref_pose`.
    inlier_ratio: the solver's inlier ratio (the confidence / BOP score), 0 if invalid.
    num_points: query mask pixels used by the solver.
    valid: the solver succeeded with at least `min_points` points.
    time_s: this pair's share of its batch's wall time (prediction + solver, seconds; the
      compiled program's: compilation excluded).
    """

    index: int
    meta: PairMeta
    record: Mapping[str, np.ndarray]
    pred_rel_pose: np.ndarray
    pred_pose: np.ndarray
    inlier_ratio: float
    num_points: int
    valid: bool
    time_s: float
    query_view: View | None = None
    pred_roc: np.ndarray | None = None


@dataclass
class RunOutput:
    """All outcomes plus counters: invalid queries, skipped pairs by reason (and each skipped
    pair's (index, reason, detail) in `skipped`), timing.

    wall_s: the whole run (warm-up included); warmup_s: the discarded first call (compilation
    and one run of the first batch); compile_s: warmup_s less the timed call of the same batch
    (the compilation's share); pairs_per_s: pairs over the timed calls' seconds.
    """

    outcomes: list[PairOutcome]
    skips: dict[str, int]
    skipped: list[tuple[int, str, str]]
    num_invalid: int
    wall_s: float
    warmup_s: float
    compile_s: float
    pairs_per_s: float
    extra: dict[str, Any] = field(default_factory=dict)


def run_pairs(
    source: EvalPairSource,
    session: InferenceSession,
    *,
    max_pairs: int | None = None,
    keep_roc: int = 8,
    progress: bool = True,
    indices: Sequence[int] | None = None,
    sequence_inputs: Callable[[EvalPair], Mapping[str, Any]] | None = None,
) -> RunOutput:
    """Predict every pair of `source` with `session`, `session.batch_size` pairs per call.

    Args:
      source: random-access pairs (`EvalPairSource`).
      session: the batched predictor (its batch k uses the solver key `fold_in(key, k)`).
      max_pairs: evaluate at most this many pairs (None = all).
      keep_roc: keep the predicted ROC maps of the first `keep_roc` pairs (for pictures).
      progress: draw the progress bar on stderr.
      indices: explicit source indices (default `range(len(source))`).
      sequence_inputs: tracking: `sequence_inputs(pair)` on the first pair of each sequence
        (`PairMeta.sequence`) -> the reference inputs shared by all its pairs (the session's
        `encode_reference`), computed once per sequence and given to each of its batches; the
        time is counted in the sequence's first batch (the first sequence's: in the warm-up).
      The first batch is also predicted once before, untimed in the outcomes (module docstring).
    Returns:
      RunOutput with one `PairOutcome` per evaluated (non-skipped) pair, in source order.
    """
    if max_pairs is not None and max_pairs < 1:
        raise ValueError(f"max_pairs: expected >= 1 or None, got {max_pairs}")
    order = list(range(len(source))) if indices is None else list(indices)
    order = order if max_pairs is None else order[:max_pairs]
    tally = _Tally(ProgressBar(len(order), enabled=progress), keep_roc)
    shared = _SequenceInputs(sequence_inputs)
    start = time.perf_counter()
    for batch in _batches(_readable_pairs(source, order, tally), session.batch_size):
        if tally.batches == 0:
            tally.warmup_s = _warm_up(batch, session, shared)
        t0 = time.perf_counter()
        reference = shared.of(batch[0][1])
        out = session.predict([pair.record for _, pair in batch], reference)
        tally.add(batch, out, time.perf_counter() - t0)
    tally.bar.close()
    if tally.skips.total:
        log.warning(tally.skips.summary("pairs"))
    return tally.output(time.perf_counter() - start)


def _warm_up(batch, session: InferenceSession, shared: _SequenceInputs) -> float:
    """Seconds of one discarded prediction of `batch`, so the compilation falls outside the
    timed calls (the first sequence's reference inputs are computed here, once)."""
    t0 = time.perf_counter()
    reference = shared.of(batch[0][1])
    session.predict([pair.record for _, pair in batch], reference)
    return time.perf_counter() - t0


def _readable_pairs(source, order: list[int], tally: _Tally) -> Iterator[tuple[int, EvalPair]]:
    """(index, pair) of the pairs `source` can build; the others are counted as skipped."""
    for index in order:
        try:
            pair = source[index]
        except SampleSkipped as skip:
            tally.skip(index, skip)
            continue
        _check_record(pair.record, index)
        yield index, pair


def _batches(pairs, batch_size: int) -> Iterator[list[tuple[int, EvalPair]]]:
    """Consecutive pairs in batches of at most `batch_size`, never mixing two sequences."""
    pending: list[tuple[int, EvalPair]] = []
    for item in pairs:
        if pending and pending[-1][1].meta.sequence != item[1].meta.sequence:
            yield pending
            pending = []
        pending.append(item)
        if len(pending) == batch_size:
            yield pending
            pending = []
    if pending:
        yield pending


class _SequenceInputs:
    """The reference inputs of the current sequence, computed on its first pair (or None)."""

    def __init__(self, inputs: Callable[[EvalPair], Mapping[str, Any]] | None) -> None:
        self._inputs = inputs
        self._sequence: str | None = None
        self._current: Mapping[str, Any] | None = None

    def of(self, pair: EvalPair) -> Mapping[str, Any] | None:
        if self._inputs is not None and pair.meta.sequence != self._sequence:
            self._sequence = pair.meta.sequence
            self._current = dict(self._inputs(pair))
        return self._current


class _Tally:
    """The run's outcomes, skips and counters as its batches come in."""

    def __init__(self, bar: ProgressBar, keep_roc: int) -> None:
        self.bar = bar
        self.keep_roc = keep_roc
        self.outcomes: list[PairOutcome] = []
        self.skips = SkipCounter()
        self.skipped: list[tuple[int, str, str]] = []
        self.num_invalid = 0
        self.batches = 0
        self.warmup_s = 0.0
        self.first_batch_s = 0.0
        self.timed_s = 0.0

    def skip(self, index: int, skip: SampleSkipped) -> None:
        self.skips.add(skip.reason, f"pair {index}: {skip.detail}")
        self.skipped.append((index, skip.reason, skip.detail))
        self.bar.update(1, invalid=self.num_invalid, skipped=self.skips.total)

    def add(self, batch: list[tuple[int, EvalPair]], out: Mapping[str, np.ndarray], dt: float):
        """The outcomes of one batch (`out`: the session's rows) that took `dt` seconds."""
        if self.batches == 0:
            self.first_batch_s = dt
        self.batches += 1
        self.timed_s += dt
        for row, (index, pair) in enumerate(batch):
            keep = len(self.outcomes) < self.keep_roc
            self.outcomes.append(
                PairOutcome(
                    index=index,
                    meta=pair.meta,
                    record=pair.record,
                    pred_rel_pose=out["pred_rel_pose"][row],
                    pred_pose=out["pred_pose"][row],
                    inlier_ratio=float(out["inlier_ratio"][row]),
                    num_points=int(out["num_points"][row]),
                    valid=bool(out["valid"][row]),
                    time_s=dt / len(batch),
                    query_view=pair.query_view,
                    pred_roc=out["pred_roc"][row] if keep else None,
                )
            )
            self.num_invalid += int(not out["valid"][row])
        self.bar.update(len(batch), invalid=self.num_invalid, skipped=self.skips.total)

    def output(self, wall_s: float) -> RunOutput:
        """The RunOutput of a run of `wall_s` seconds."""
        return RunOutput(
            outcomes=self.outcomes,
            skips=self.skips.as_dict(),
            skipped=self.skipped,
            num_invalid=self.num_invalid,
            wall_s=wall_s,
            warmup_s=self.warmup_s,
            compile_s=max(0.0, self.warmup_s - self.first_batch_s),
            pairs_per_s=len(self.outcomes) / self.timed_s if self.timed_s > 0 else 0.0,
        )


def _check_record(record: Mapping[str, np.ndarray], index: int) -> None:
    missing = sorted(set(PAIR_FIELDS) - set(record))
    if missing:
        raise ValueError(f"pair {index}: pair record is missing fields {missing}")
