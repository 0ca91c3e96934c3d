"""One batched inference session: model + kernel layout + predictor + solver + pose step.

`PoseEstimator` (the API) and `eval.runner` (evaluation) both predict through a session:

    session = InferenceSession.for_model(model, variables, solver=SolverSettings())
    out = session.predict(records)                          # one batch of pair records
    reference = session.encode_reference(records[0])        # tracking: encoded once ...
    out = session.predict(more_records, reference)          # ... reused for every batch

`predict` pads the records to a fixed batch shape by repeating the last one, stacks the nine
fields the pose step reads (`DEVICE_FIELDS`), runs the jitted step with the session's k-th key
`fold_in(key(seed), k)` (k counts the session's batches from 0) and drops the padding. Padding:
"fixed" pads every batch to `batch_size` (one compiled shape; evaluation), "power_of_two" to the
next power of two up to `batch_size` (one compile per size; the API's few queries).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import numpy as np

from ..models.inputs import reference_condition
from ..models.one2any import One2Any
from .layout import inference_variables
from .pose_step import make_pose_step
from .predictors import Predictor, model_predictor, model_tokens_predictor, reference_encoder
from .solver import SolverSettings, make_solver

DEVICE_FIELDS = ("ref_rgb", "ref_mask", "ref_roc", "query_rgb", "query_mask", "query_points",
                 "query_roc", "roc_scale", "ref_pose")  # fmt: skip
"""The pair-record fields the pose step reads (the rest stays on the host)."""

PADDINGS = ("fixed", "power_of_two")

# step(variables, batch, key) -> {"pred_roc", "pred_rel_pose", "pred_pose", "inlier_ratio",
#   "num_points", "valid"} with a leading batch axis (`pose_step.make_pose_step`).
Step = Callable[[Any, Mapping[str, Any], Any], Mapping[str, Any]]


def _padded_size(n: int, batch_size: int, padding: str) -> int:
    """Rows of the padded batch of `n` (1 <= n <= batch_size) records under `padding`."""
    if padding == "fixed":
        return batch_size
    size = 1
    while size < n:
        size *= 2
    return min(size, batch_size)


def _placed_variables(model, variables):
    """`variables` on the device; a One2Any's in its inference layout (`layout`)."""
    if isinstance(model, One2Any) and variables is not None:
        return inference_variables(variables, model.config)
    return jax.device_put(variables)


class InferenceSession:
    """Batched pose prediction with one step, its variables and its RNG (module docstring).

    Args:
      step: the jitted per-batch step, called as `step(variables, batch, key)`.
      variables: its variables pytree, already placed (or None, e.g. for the oracle).
      reference_step: the step `predict` runs when given reference inputs (default `step`).
      encoder: `encode(variables, ref_cond (1, H, W, 7)) -> tokens (1, N, C)` for
        `encode_reference` (None: the session has no tracking form).
      batch_size: most records of one call; padding: "fixed" or "power_of_two".
      seed: base of the per-batch solver keys.
    """

    def __init__(
        self,
        step: Step,
        variables: Any = None,
        *,
        reference_step: Step | None = None,
        encoder: Callable[[Any, Any], Any] | None = None,
        batch_size: int = 8,
        padding: str = "fixed",
        seed: int = 0,
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
        if padding not in PADDINGS:
            raise ValueError(f"padding: expected one of {PADDINGS}, got {padding!r}")
        self.step = step
        self.variables = variables
        self.reference_step = step if reference_step is None else reference_step
        self.encoder = encoder
        self.batch_size = batch_size
        self.padding = padding
        self.batches = 0
        self._key = jax.random.key(seed)

    @classmethod
    def for_model(
        cls,
        model,
        variables,
        *,
        predictor: Predictor | None = None,
        solver: SolverSettings | None = None,
        **options,
    ) -> InferenceSession:
        """The session of a One2Any-like `model` (None only with an injected `predictor`).

        predictor: replaces the model's ROC prediction in `predict` without reference inputs
        (e.g. `predictors.oracle_predictor`); with reference inputs the model's tokens
        predictor runs. solver: default `SolverSettings()`; its `min_points` makes a query
        invalid. options: `batch_size`, `padding`, `seed` of `InferenceSession`.
        """
        solver = SolverSettings() if solver is None else solver
        solve = make_solver(solver)

        def step_of(predict: Predictor) -> Step:
            return make_pose_step(predict, solve, min_points=solver.min_points)

        if model is None:
            if predictor is None:
                raise ValueError("model: required unless a predictor is injected")
            return cls(step_of(predictor), None, **options)
        return cls(
            step_of(model_predictor(model) if predictor is None else predictor),
            _placed_variables(model, variables),
            reference_step=step_of(model_tokens_predictor(model)),
            encoder=reference_encoder(model),
            **options,
        )

    def encode_reference(self, record: Mapping[str, np.ndarray]) -> dict[str, Any]:
        """{"ref_tokens": (1, N, C)} of one record's reference (ref_rgb, ref_roc, ref_mask)."""
        if self.encoder is None:
            raise ValueError("encode_reference: this session has no reference encoder")
        cond = reference_condition(
            record["ref_rgb"][None], record["ref_roc"][None], record["ref_mask"][None]
        )
        return {"ref_tokens": self.encoder(self.variables, cond)}

    def predict(
        self,
        records: Sequence[Mapping[str, np.ndarray]],
        reference: Mapping[str, Any] | None = None,
    ) -> dict[str, np.ndarray]:
        """The step's outputs for 1..batch_size `records`, one row each, as host numpy; the
        poses (pred_rel_pose, pred_pose (n, 4, 4), metres) in float64.

        reference: inputs shared by every record (`encode_reference`); runs `reference_step`.
        """
        n = len(records)
        if not 1 <= n <= self.batch_size:
            raise ValueError(f"records: expected 1 to {self.batch_size} pair records, got {n}")
        size = _padded_size(n, self.batch_size, self.padding)
        padded = list(records) + [records[-1]] * (size - n)
        batch = {k: np.stack([r[k] for r in padded]) for k in DEVICE_FIELDS}
        step = self.step if reference is None else self.reference_step
        batch.update(reference or {})
        key = jax.random.fold_in(self._key, self.batches)
        self.batches += 1
        out = {k: np.asarray(v)[:n] for k, v in step(self.variables, batch, key).items()}
        for k in ("pred_rel_pose", "pred_pose"):
            out[k] = out[k].astype(np.float64)
        return out
