"""`evaluate(...)`: protocol -> source -> jitted predict + solve -> metrics -> reports.

This is the library behind `eval.py`; tests call it directly with an injected predictor (the
ROC oracle) instead of a checkpoint.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..data.skips import SkipCounter
from ..experiment import ExperimentConfig
from ..inference.loading import LoadedModel, load_model
from ..inference.predictors import Predictor
from ..inference.session import InferenceSession
from ..inference.solver import SolverSettings
from ..metrics.mode import check_mode
from . import reports, scoring
from .failures import FailedTarget, check_policy, default_policy
from .metric_registry import METRICS
from .protocols import EvalProtocol, get_protocol
from .runner import run_pairs
from .sources import DatasetOptions, open_dataset_source
from .synthetic_source import open_synthetic_source
from .vsd import vsd_renderer

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvalRequest:
    """One evaluation run (the eval.py flags).

    checkpoint: train.py work directory or converted checkpoint (None only with `predictor`).
    dataset: protocol name (`protocols.known_protocols()`); data_root: its folder (not needed
    for "synthetic"); workdir: where the reports go; max_pairs: limit (None = all);
    metrics_mode: "default" | "official"; batch_size: pairs per jitted call; seed: the
    solver's RNG seed; progress: draw the progress bar; num_overlays: pose pictures written.
    solver: the pose solver's settings, independent of `metrics_mode`; None = the solver of
    the metrics mode (the official solver with "official" metrics, else the corrected RANSAC).
    dataset_options: how the dataset folder is opened (`sources.DatasetOptions`: BOP targets,
    pair list, Real275 models_info, unit checks).
    unscorable: what an unsolvable query counts as (`failures.UNSCORABLE_POLICIES`): "failure"
    in every metric, or "official" (scored with the fallback pose T_ref, as the official code
    does); None = the metrics mode's (`failures.default_policy`).
    method_name: the METHOD of the BOP results file METHOD_DATASET-SPLIT.csv (no `_`).
    metrics: metrics added to the protocol's (`metric_registry.METRICS` keys, e.g. ("ar",) on
    linemod); the report's columns follow.
    """

    dataset: str = "synthetic"
    checkpoint: str | None = None
    data_root: str | None = None
    workdir: str = "eval_out"
    max_pairs: int | None = None
    metrics_mode: str = "default"
    batch_size: int = 8
    seed: int = 0
    progress: bool = True
    num_overlays: int = 6
    solver: SolverSettings | None = None
    dataset_options: DatasetOptions = DatasetOptions()
    unscorable: str | None = None
    method_name: str = reports.DEFAULT_METHOD_NAME
    metrics: tuple[str, ...] = ()


def with_metrics(protocol: EvalProtocol, extra: Sequence[str]) -> EvalProtocol:
    """`protocol` also reporting the metrics `extra` (those it lists keep their place);
    ValueError naming the known metrics for an unknown one."""
    unknown = sorted(set(extra) - set(METRICS))
    if unknown:
        raise ValueError(f"--metrics: unknown metric(s) {unknown}; known: {sorted(METRICS)}")
    added = tuple(dict.fromkeys(m for m in extra if m not in protocol.metrics))
    return dataclasses.replace(protocol, metrics=protocol.metrics + added)


def _unscorable(request: EvalRequest) -> str:
    if request.unscorable is None:
        return default_policy(request.metrics_mode)
    return check_policy(request.unscorable)


def _failed_targets(source, run) -> list[FailedTarget]:
    """Failed targets of a run: the pairs the source could not build (by index, with their ids
    from `source.meta`) and the targets found unusable while indexing (`failed_targets`)."""
    failed = [
        FailedTarget(source.meta(index), reason, detail, index)
        for index, reason, detail in run.skipped
    ]
    return failed + list(getattr(source, "failed_targets", []))


def _solver_settings(request: EvalRequest) -> SolverSettings:
    if request.solver is None:
        return SolverSettings(official=request.metrics_mode == "official")
    return request.solver


def evaluate(
    request: EvalRequest,
    *,
    config: ExperimentConfig | None = None,
    predictor: Predictor | None = None,
    synthetic_data=None,
    protocol: EvalProtocol | None = None,
    source=None,
) -> dict[str, Any]:
    """Run one evaluation and write every report into `request.workdir`.

    Args:
      request: the run's settings.
      config: the experiment config (`--config`); its model config must match the checkpoint
        and its synthetic data config defines the held-out set. Default: the checkpoint's.
      predictor: an injected ROC predictor (`predictors.oracle_predictor` in tests); when given,
        no checkpoint is loaded (variables None).
      synthetic_data: the DataConfig of the "synthetic" protocol (its `synthetic` generator
        and its crop size and symmetry settings; default: the checkpoint's training data
        config, else DataConfig()).
      protocol: an explicit protocol (default `get_protocol(request.dataset)`).
      source: an explicit `(EvalPairSource, {obj_id: ObjectModel})` instead of the protocol's
        (tests: sources with injected defects).
    Returns:
      The summary dict (also in results.json), with "files" listing the written paths.
    """
    protocol = with_metrics(protocol or get_protocol(request.dataset), request.metrics)
    mode = check_mode(request.metrics_mode)
    unscorable = _unscorable(request)
    reports.check_method_name(request.method_name)
    if request.batch_size < 1:
        raise ValueError(f"--batch-size: expected >= 1, got {request.batch_size}")
    loaded = _load(request, config, predictor)
    session = _session(request, loaded, predictor)
    experiment = config if config is not None else getattr(loaded, "experiment", None)
    source, models, protocol, crop_size = _given_or_opened(
        source, protocol, request, experiment, synthetic_data
    )
    run = _run(request, source, session, protocol, loaded, crop_size)
    results = _score(source, run, models, protocol, mode, unscorable)
    facts = _run_facts(request, loaded, predictor, run, crop_size)
    summary = _summarize(source, results, protocol, mode, unscorable, facts)
    files = reports.write_reports(
        request.workdir,
        summary=summary,
        table=scoring.summary_table(results, protocol, mode),
        results=results,
        outcomes=run.outcomes,
        models=models,
        protocol=protocol,
        num_overlays=request.num_overlays,
        method_name=request.method_name,
    )
    summary["files"] = sorted(str(p) for p in files.values())
    return summary


def _load(request: EvalRequest, config, predictor) -> LoadedModel | None:
    """The checkpoint's model (its config checked against `config.model`), or None when a
    predictor is injected."""
    if predictor is not None:
        return None
    if request.checkpoint is None:
        raise ValueError("checkpoint: required unless a predictor is injected")
    return load_model(request.checkpoint, None if config is None else config.model)


def _session(request: EvalRequest, loaded, predictor) -> InferenceSession:
    """The run's session: the loaded model, else the injected predictor alone."""
    model, variables = (None, None) if loaded is None else (loaded.model, loaded.variables)
    return InferenceSession.for_model(
        model,
        variables,
        predictor=predictor,
        solver=_solver_settings(request),
        batch_size=request.batch_size,
        seed=request.seed,
    )


def _sequence_inputs(session: InferenceSession, protocol: EvalProtocol, loaded):
    """Tracking with a model: `pair -> the encoded reference`, run once per sequence."""
    if not protocol.tracking or loaded is None:
        return None
    return lambda pair: session.encode_reference(pair.record)


def _run(request: EvalRequest, source, session, protocol, loaded, crop_size: int):
    """The `runner.RunOutput` of the session over `source`."""
    log.info(
        "%s: %d pairs (max %s), batch %d, crop %d",
        protocol.name,
        len(source),
        request.max_pairs,
        request.batch_size,
        crop_size,
    )
    return run_pairs(
        source,
        session,
        max_pairs=request.max_pairs,
        keep_roc=request.num_overlays,
        progress=request.progress,
        sequence_inputs=_sequence_inputs(session, protocol, loaded),
    )


def _summarize(source, results, protocol, mode, unscorable, facts) -> dict[str, Any]:
    """The summary dict of the scored `results` (with the source's indexing skips)."""
    index_skips = getattr(source, "skips", None)  # found while indexing the dataset
    return scoring.summarize(
        results,
        protocol,
        mode,
        unscorable=unscorable,
        index_skips=index_skips.as_dict() if isinstance(index_skips, SkipCounter) else None,
        extra=facts,
    )


def _score(source, run, models, protocol, mode, unscorable) -> list[dict[str, Any]]:
    """The results rows of the scored outcomes and of the failed targets, in source order."""
    renderer = vsd_renderer()
    results = scoring.score_outcomes(
        run.outcomes, models, protocol, mode=mode, renderer=renderer, unscorable=unscorable
    )
    results += scoring.failure_results(
        _failed_targets(source, run), models, protocol, mode=mode, renderer=renderer
    )
    results.sort(key=lambda r: (r["index"] is None, r["index"] or 0))
    return results


def _run_facts(request: EvalRequest, loaded, predictor, run, crop_size: int) -> dict[str, Any]:
    """The run's settings and timings for results.json."""
    return {
        "checkpoint": loaded.description if loaded else "injected predictor",
        "model": "One2Any" if loaded else getattr(predictor, "__name__", "predictor"),
        "step": loaded.step if loaded else None,
        "batch_size": request.batch_size,
        "data_root": request.data_root,
        "crop_size": crop_size,
        "solver": _solver_settings(request).__dict__,
        "wall_s": run.wall_s,
        "warmup_s": run.warmup_s,
        "compile_s": run.compile_s,
        "pairs_per_s": run.pairs_per_s,
        "num_invalid_runner": run.num_invalid,
    }


def _given_or_opened(given, protocol, request, experiment, synthetic_data):
    """(source, models, protocol, crop side): the injected `(source, models)` with the protocol
    as it is (crop side of its first record), else the protocol's own source (`_open_source`,
    crop side of its settings)."""
    if given is None:
        source, models, protocol = _open_source(protocol, request, experiment, synthetic_data)
        return source, models, protocol, source.settings.crop_size
    source, models = given
    crop_size = int(source[0].record["query_rgb"].shape[0]) if len(source) else 0
    return source, models, protocol, crop_size


def _open_source(protocol: EvalProtocol, request: EvalRequest, experiment, synthetic_data):
    """(source, models, protocol) of the run; the protocol carries the source's `deviations`
    (departures it was allowed to make) as extra notes."""
    if protocol.layout == "synthetic":
        data = synthetic_data
        if data is None and experiment is not None:
            data = experiment.data
        source, models = open_synthetic_source(protocol, data)
    else:
        if not request.data_root:
            raise ValueError(f"--data-root: required for dataset {protocol.name!r}")
        crop = experiment.data.crop_size if experiment is not None else 192
        source, models = open_dataset_source(
            protocol,
            Path(request.data_root),
            settings=protocol.record_settings(crop_size=crop),
            options=request.dataset_options,
            metrics_mode=request.metrics_mode,
        )
    if source.deviations:
        protocol = dataclasses.replace(protocol, notes=protocol.notes + tuple(source.deviations))
    return source, models, protocol
