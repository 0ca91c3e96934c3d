"""Batched evaluation runs: the jitted pose step (`inference.pose_step`) over pair records.

Each batch is one call of the step with fixed shapes; the last batch is padded by repeating its
last pair and the padding is dropped.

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
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import jax
import numpy as np

from ..data.pairs import View
from ..data.record import PAIR_FIELDS, stack_records
from ..data.skips import SampleSkipped, SkipCounter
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
    time_s: this pair's share of its batch's wall time (prediction + solver).
    first_batch: the pair was in the first batch (its time includes compilation).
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
    first_batch: bool = False
    query_view: View | None = None
    pred_roc: np.ndarray | None = None


@dataclass
class RunOutput:
    """All outcomes plus counters: invalid queries, skipped pairs by reason (and each skipped
    pair's (index, reason, detail) in `skipped`), timing."""

    outcomes: list[PairOutcome]
    skips: dict[str, int]
    skipped: list[tuple[int, str, str]]
    num_invalid: int
    wall_s: float
    first_batch_s: float
    pairs_per_s: float
    extra: dict[str, Any] = field(default_factory=dict)


def _pad(records: list[Mapping[str, np.ndarray]], size: int) -> dict[str, np.ndarray]:
    padded = list(records) + [records[-1]] * (size - len(records))
    return stack_records(padded)


def _batch_for_device(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The fields the hot path reads (the rest stays on the host)."""
    keep = ("ref_rgb", "ref_mask", "ref_roc", "query_rgb", "query_mask", "query_points",
            "query_roc", "roc_scale", "ref_pose")  # fmt: skip
    return {k: batch[k] for k in keep}


def run_pairs(
    source: EvalPairSource,
    step,
    variables,
    *,
    batch_size: int = 8,
    max_pairs: int | None = None,
    seed: int = 0,
    keep_roc: int = 8,
    progress: bool = True,
    indices: Sequence[int] | None = None,
    sequence_inputs: Callable[[EvalPair], Mapping[str, Any]] | None = None,
) -> RunOutput:
    """Run `step` (from `make_pose_step`) over `source` in fixed-size batches.

    Args:
      source: random-access pairs (`EvalPairSource`).
      step: the jitted per-batch function; called as `step(variables, batch, key)`.
      variables: model variables pytree (or None for the oracle).
      batch_size: pairs per jitted call (the last batch is padded).
      max_pairs: evaluate at most this many pairs (None = all).
      seed: base RNG seed of the solver (batch k uses `fold_in(key, k)`).
      keep_roc: keep the predicted ROC maps of the first `keep_roc` pairs (for pictures).
      progress: draw the progress bar on stderr.
      indices: explicit source indices (default `range(len(source))`).
      sequence_inputs: tracking: `sequence_inputs(pair)` on the first pair of each sequence
        (`PairMeta.sequence`) -> extra device inputs shared by all its pairs (the reference
        tokens), computed once per sequence and added to each of its batches; the time is
        counted in the sequence's first batch.
    Returns:
      RunOutput with one `PairOutcome` per evaluated (non-skipped) pair, in source order.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
    if max_pairs is not None and max_pairs < 1:
        raise ValueError(f"max_pairs: expected >= 1 or None, got {max_pairs}")
    order = list(range(len(source))) if indices is None else list(indices)
    if max_pairs is not None:
        order = order[:max_pairs]
    skips = SkipCounter()
    skipped: list[tuple[int, str, str]] = []
    bar = ProgressBar(len(order), enabled=progress)
    key = jax.random.key(seed)
    outcomes: list[PairOutcome] = []
    pending: list[tuple[int, EvalPair]] = []
    state = {"batches": 0, "invalid": 0, "first": 0.0, "carry_s": 0.0}
    shared: dict[str, Any] = {"sequence": None, "inputs": {}}
    start = time.perf_counter()

    def flush() -> None:
        if not pending:
            return
        t0 = time.perf_counter()
        batch = _batch_for_device(_pad([p.record for _, p in pending], batch_size))
        batch.update(shared["inputs"])
        out = step(variables, batch, jax.random.fold_in(key, state["batches"]))
        out = jax.tree.map(np.asarray, out)
        dt = time.perf_counter() - t0 + state["carry_s"]
        state["carry_s"] = 0.0
        if state["batches"] == 0:
            state["first"] = dt
        state["batches"] += 1
        for row, (index, pair) in enumerate(pending):
            keep = len(outcomes) < keep_roc
            outcomes.append(
                PairOutcome(
                    index=index,
                    meta=pair.meta,
                    record=pair.record,
                    pred_rel_pose=out["pred_rel_pose"][row].astype(np.float64),
                    pred_pose=out["pred_pose"][row].astype(np.float64),
                    inlier_ratio=float(out["inlier_ratio"][row]),
                    num_points=int(out["num_points"][row]),
                    valid=bool(out["valid"][row]),
                    time_s=dt / len(pending),
                    first_batch=state["batches"] == 1,
                    query_view=pair.query_view,
                    pred_roc=out["pred_roc"][row] if keep else None,
                )
            )
            state["invalid"] += int(not out["valid"][row])
        bar.update(len(pending), invalid=state["invalid"], skipped=skips.total)
        pending.clear()

    for index in order:
        try:
            pair = source[index]
        except SampleSkipped as skip:
            skips.add(skip.reason, f"pair {index}: {skip.detail}")
            skipped.append((index, skip.reason, skip.detail))
            bar.update(1, invalid=state["invalid"], skipped=skips.total)
            continue
        _check_record(pair.record, index)
        if pending and _sequence_changes(pending[-1][1], pair):
            flush()
        if sequence_inputs is not None and pair.meta.sequence != shared["sequence"]:
            t0 = time.perf_counter()
            shared.update(sequence=pair.meta.sequence, inputs=dict(sequence_inputs(pair)))
            state["carry_s"] += time.perf_counter() - t0
        pending.append((index, pair))
        if len(pending) == batch_size:
            flush()
    flush()
    bar.close()
    wall = time.perf_counter() - start
    steady = wall - state["first"]
    n_steady = len(outcomes) - min(batch_size, len(outcomes))
    if skips.total:
        log.warning(skips.summary("pairs"))
    return RunOutput(
        outcomes=outcomes,
        skips=skips.as_dict(),
        skipped=skipped,
        num_invalid=state["invalid"],
        wall_s=wall,
        first_batch_s=state["first"],
        pairs_per_s=(n_steady / steady) if steady > 0 and n_steady > 0 else 0.0,
    )


def _sequence_changes(previous: EvalPair, current: EvalPair) -> bool:
    return previous.meta.sequence != current.meta.sequence


def _check_record(record: Mapping[str, np.ndarray], index: int) -> None:
    missing = sorted(set(PAIR_FIELDS) - set(record))
    if missing:
        raise ValueError(f"pair {index}: pair record is missing fields {missing}")
