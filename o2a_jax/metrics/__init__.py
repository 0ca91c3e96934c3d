"""Pose metrics of One2Any (docs/evaluation.md §1-6, §9).

Modules (each function takes absolute object-to-camera poses (..., 4, 4) in metres):
  mode       `MetricsMode` = "default" ([DEF] published definitions) | "official" ([O2A]
             evaluator compatibility), precision, symmetry step per mode, float16 rounding.
  add        ADD, ADD-S (directions "gt_to_est" / "est_to_gt"), ADD(S); metres.
  curves     VOCap AUC, FoundationPose AUC, ADD(S)-0.1d recall, recall at thresholds.
  degree_cm  n°m-cm errors and accuracy with NOCS symmetry handling.
  bop        MSSD (mm), MSPD (px), their strict-threshold correctness, VSD correctness slot,
             Average Recall over the available errors.
  tables     per-object tables with mean / group / pooled rows, Markdown stating the mode.
  arrays     input checks and the JAX kernel runner shared by `add` and `bop`.

Units: model points, symmetry transforms and diameters are accepted in metres; BOP errors are
returned in millimetres (MSSD) and pixels (MSPD). Point kernels are jitted JAX (float32 by
default, `precision="float64"` available), memory bounded by chunking.
"""
