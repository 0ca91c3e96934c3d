"""Inference API: one reference RGB-D view + one or many query views -> relative poses.

    estimator = PoseEstimator.from_checkpoint("workdir/tiny")
    results = estimator.estimate(reference, [query1, query2], ref_pose=T_ref)
    for result in estimator.track(reference, frames):      # reference encoded once
        ...

Views are full images (`Frame`: RGB uint8, depth in metres, object mask, K). Each is cropped as
in training (`o2a_jax.data.pairs.make_pair_record`: back-projection, reference ROC, square
crop, nearest resize), then an `InferenceSession` (`o2a_jax.inference.session`: the jitted model
and solver) predicts the query ROC map and fits the pose; queries run in batches padded to a power
of two up to `batch_size`, so each size compiles once.

Result per query (`PoseResult`): `rel_pose` (4, 4) maps reference-camera coordinates to query-
camera coordinates for the object (T_q inv(T_ref)); `pose` = rel_pose @ ref_pose when the
reference's object pose is given; the predicted ROC map (crop); the RANSAC inlier ratio as
confidence; `valid` False when the solver failed (then rel_pose is the identity).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from ..data.pairs import ObjectInfo, View, make_pair_record
from ..data.record_settings import RecordSettings
from ..data.skips import SampleSkipped
from ..geometry.camera import backproject_depth, validate_intrinsics
from ..geometry.pose import invert_rigid, transform_points
from .loading import load_model
from .predictors import Predictor
from .session import InferenceSession
from .solver import SolverSettings

MIN_OBJECT_PIXELS = 50
"""Default minimum object pixels (mask & valid depth) of a view (the training loader's rule)."""


@dataclass(frozen=True)
class Frame:
    """One full RGB-D view: rgb (H, W, 3) uint8; depth (H, W) float metres (0 = missing);
    mask (H, W) bool object pixels; K (3, 3) intrinsics, pixels."""

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray

    def check(self, name: str) -> None:
        """Raise ValueError naming `name` and the field on wrong shapes, dtypes or values."""
        rgb = np.asarray(self.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"{name}.rgb: expected (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
        depth = np.asarray(self.depth)
        if depth.shape != rgb.shape[:2]:
            raise ValueError(
                f"{name}.depth: shape {depth.shape} does not match the RGB image {rgb.shape[:2]}"
            )
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"{name}.depth: expected float metres, got dtype {depth.dtype}")
        mask = np.asarray(self.mask)
        if mask.shape != rgb.shape[:2]:
            raise ValueError(
                f"{name}.mask: shape {mask.shape} does not match the RGB image {rgb.shape[:2]}"
            )
        if mask.dtype != bool:
            raise ValueError(f"{name}.mask: expected a bool mask, got dtype {mask.dtype}")
        validate_intrinsics(self.K, f"{name}.K")

    def view(self, pose: np.ndarray) -> View:
        return View(
            rgb=np.asarray(self.rgb),
            depth=np.asarray(self.depth, np.float32),
            mask=np.asarray(self.mask),
            K=np.asarray(self.K, np.float64),
            pose=pose,
        )


@dataclass(frozen=True)
class PoseResult:
    """One query's estimate (metres, float64).

    rel_pose: (4, 4) reference camera -> query camera (identity when invalid).
    pose: (4, 4) object -> query camera (`rel_pose @ ref_pose`), or None without a ref_pose.
    confidence: RANSAC inlier ratio in [0, 1] (0 when invalid).
    valid: the solver succeeded. num_points: query pixels used.
    roc: (S, S, 3) predicted ROC map of the query crop; roc_mask (S, S) its object pixels.
    ref_roc, ref_mask: the reference crop's ROC map and mask (for pictures).
    query_rgb: (S, S, 3) float [0, 1] query crop the model saw; roc_scale: (4, 4) the
      reference's ROC scale matrix S (for point clouds in metres, `point_cloud_export`).
    """

    rel_pose: np.ndarray
    pose: np.ndarray | None
    confidence: float
    valid: bool
    num_points: int
    roc: np.ndarray
    roc_mask: np.ndarray
    ref_roc: np.ndarray
    ref_mask: np.ndarray
    query_rgb: np.ndarray
    roc_scale: np.ndarray


class PoseEstimator:
    """Reference + queries -> poses with a One2Any model (see module docstring).

    Args:
      model, variables: a One2Any module and its {"params", "batch_stats"}; `self.variables`
        holds them on the device, in the out-major inference layout where the model runs its
        CPU-tuned kernels (`inference.layout.inference_variables`).
      crop_size: model input side (a multiple of 64). crop_ratio, crop_mode: crop settings
        (training: 1.2, "train"; official test loaders: 1.5, "test").
      depth_outlier_filter: metres or None (official LM / YCB-V: 0.1).
      min_pixels: minimum object pixels of the reference and of each query.
      solver: pose solver settings (default `SolverSettings()`).
      batch_size: largest batch of one jitted call.
      seed: solver RNG seed.
      predictor: replaces the model's ROC prediction in `estimate` (e.g.
        `inference.predictors.oracle_predictor`, which returns the GT ROC of `query_poses`).
    """

    def __init__(
        self,
        model,
        variables,
        *,
        crop_size: int = 192,
        crop_ratio: float = 1.2,
        crop_mode: str = "train",
        depth_outlier_filter: float | None = None,
        min_pixels: int = MIN_OBJECT_PIXELS,
        solver: SolverSettings | None = None,
        batch_size: int = 8,
        seed: int = 0,
        predictor: Predictor | None = None,
    ) -> None:
        solver = SolverSettings() if solver is None else solver
        if min_pixels < solver.min_points:
            raise ValueError(f"min_pixels: expected >= solver.min_points={solver.min_points}")
        self.settings = RecordSettings(
            crop_size=crop_size, crop_ratio=crop_ratio, crop_mode=crop_mode, roc_rule="clip",
            max_symmetries=1, depth_outlier_filter=depth_outlier_filter,
            min_ref_pixels=min_pixels, min_query_pixels=min_pixels,
        )  # fmt: skip
        self.session = InferenceSession.for_model(
            model, variables, predictor=predictor, solver=solver, batch_size=batch_size,
            padding="power_of_two", seed=seed,
        )  # fmt: skip

    @property
    def variables(self):
        """The model variables on the device, in the inference layout (`session.variables`)."""
        return self.session.variables

    @classmethod
    def from_checkpoint(cls, path, model_config=None, **kwargs) -> PoseEstimator:
        """Load a train.py work directory (latest step) or a converted checkpoint.

        From a work directory the crop size, ratio and mode of its training data config are the
        defaults; keyword arguments override them.
        """
        loaded = load_model(path, model_config)
        if loaded.experiment is not None:
            data = loaded.experiment.data
            defaults = {
                "crop_size": data.crop_size,
                "crop_ratio": data.crop_ratio,
                "crop_mode": data.crop_mode,
            }
            kwargs = {**defaults, **kwargs}
        return cls(loaded.model, loaded.variables, **kwargs)

    # ------------------------------------------------------------------ preprocessing
    def prepare(
        self, reference: Frame, queries: Sequence[Frame], ref_pose=None, query_poses=None
    ) -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
        """The host preprocessing of `estimate`: (one pair record per query, T_ref (4, 4)).

        Checks every view (ValueError naming it), back-projects, computes the reference ROC,
        crops and resizes (`make_pair_record`, ROC rule "clip"). Without `ref_pose` the
        reference camera frame stands in for the object frame (T_ref = I).
        """
        reference.check("reference")
        ref_pose = np.eye(4) if ref_pose is None else np.asarray(ref_pose, np.float64)
        if ref_pose.shape != (4, 4) or not np.all(np.isfinite(ref_pose)):
            raise ValueError(f"ref_pose: expected a finite (4, 4) matrix, got {ref_pose.shape}")
        records = []
        for i, query in enumerate(queries):
            query.check(f"queries[{i}]")
            gt = ref_pose if query_poses is None else np.asarray(query_poses[i], np.float64)
            try:
                records.append(
                    make_pair_record(
                        reference.view(ref_pose),
                        query.view(gt),
                        ObjectInfo(obj_id=0),
                        self.settings,
                    )
                )
            except SampleSkipped as err:
                who = "reference" if err.reason.startswith("ref") else f"queries[{i}]"
                raise ValueError(
                    f"{who}: cannot be used ({err}); the mask needs at least "
                    f"{self.settings.min_query_pixels} pixels with valid depth"
                ) from err
        return records, ref_pose

    # ------------------------------------------------------------------ predictions
    def _run(self, records, reference=None) -> list[dict]:
        """One output row per record, in `batch_size` chunks (`InferenceSession.predict`)."""
        size = self.session.batch_size
        outputs = []
        for start in range(0, len(records), size):
            chunk = records[start : start + size]
            out = self.session.predict(chunk, reference)
            outputs += [{k: v[i] for k, v in out.items()} for i in range(len(chunk))]
        return outputs

    def _results(self, records, outputs, ref_pose, absolute: bool) -> list[PoseResult]:
        results = []
        for rec, out in zip(records, outputs, strict=True):
            rel = out["pred_rel_pose"]
            results.append(PoseResult(
                rel_pose=rel,
                pose=rel @ ref_pose if absolute else None,
                confidence=float(out["inlier_ratio"]),
                valid=bool(out["valid"]),
                num_points=int(out["num_points"]),
                roc=out["pred_roc"],
                roc_mask=rec["query_mask"],
                ref_roc=rec["ref_roc"],
                ref_mask=rec["ref_mask"],
                query_rgb=rec["query_rgb"],
                roc_scale=rec["roc_scale"],
            ))  # fmt: skip
        return results

    def estimate(
        self, reference: Frame, queries: Frame | Sequence[Frame], *, ref_pose=None, query_poses=None
    ) -> list[PoseResult]:
        """Poses of `queries` (one Frame or a sequence) relative to `reference`.

        Args:
          reference: the reference view (its mask selects the object).
          queries: query views.
          ref_pose: optional (4, 4) object -> reference camera pose (metres); gives `pose`.
          query_poses: optional GT object -> query camera poses, only used to fill the
            crops' GT ROC (not needed for prediction).
        Raises:
          ValueError: bad shapes / dtypes / K, or a mask with too few valid-depth pixels
            (names the view).
        """
        queries = [queries] if isinstance(queries, Frame) else list(queries)
        if not queries:
            raise ValueError("queries: expected at least one query Frame")
        records, T_ref = self.prepare(reference, queries, ref_pose, query_poses)
        outputs = self._run(records)
        return self._results(records, outputs, T_ref, ref_pose is not None)

    def track(
        self, reference: Frame, frames: Iterable[Frame], *, ref_pose=None, chunk: int | None = None
    ) -> Iterator[PoseResult]:
        """Estimate every frame of a sequence against one fixed reference (YCB-V tracking).

        The reference is encoded once (`InferenceSession.encode_reference`); its tokens are
        reused for every frame. Frames are processed `chunk` (default batch_size) at a time;
        results come in frame order.
        """
        chunk = chunk or self.session.batch_size
        reference_inputs = None
        pending: list[Frame] = []

        def flush():
            nonlocal reference_inputs
            records, T_ref = self.prepare(reference, pending, ref_pose, None)
            if reference_inputs is None:
                reference_inputs = self.session.encode_reference(records[0])
            outputs = self._run(records, reference_inputs)
            pending.clear()
            return self._results(records, outputs, T_ref, ref_pose is not None)

        for frame in frames:
            pending.append(frame)
            if len(pending) == chunk:
                yield from flush()
        if pending:
            yield from flush()


def object_box_points(reference: Frame, ref_pose=None) -> np.ndarray:
    """The reference's object points in the object frame (N, 3), metres, for drawing a box.

    Without a model, the object frame is the reference camera frame when `ref_pose` is None.
    """
    reference.check("reference")
    points, valid = backproject_depth(
        np.asarray(reference.depth, np.float32),
        np.asarray(reference.K, np.float64),
        np.asarray(reference.mask),
    )
    cam = points[valid].astype(np.float64)
    if ref_pose is None:
        return cam
    return transform_points(invert_rigid(np.asarray(ref_pose, np.float64)), cam)
