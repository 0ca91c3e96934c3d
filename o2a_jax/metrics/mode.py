"""The metric mode switch ([DEF] published definitions vs [O2A] official evaluator) and precision.

`mode="default"` computes every metric as published (docs/evaluation.md, [DEF]); `mode="official"`
reproduces the official One2Any evaluator where it departs from the definition (evaluation.md §9):

* MSSD / MSPD over only the first three model vertices (`official_vertex_count`);
* absolute poses cast to float16 before MSSD / MSPD (translation then x 1000 in float16), and the
  ADD-family point transform done in float16 (`round_float16`);
* ADD-S direction estimate -> GT for ADD(S)-0.1d (ADI-AUC keeps GT -> estimate in both modes);
* n°m-cm without symmetry handling, thresholds (5,5), (10,5), (10,10) only;
* MSPD thresholds not rescaled by w / 640;
* symmetry discretisation step 0.05 instead of BOP's 0.01 (`max_sym_disc_step`).

`precision` selects the arithmetic of the JAX point kernels: "float32" (default, fast; agrees
with float64 to ~1e-7 of the object size) or "float64" (run under `jax.enable_x64`).
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np

MetricsMode = Literal["default", "official"]
Precision = Literal["float32", "float64"]

MODES: tuple[str, ...] = get_args(MetricsMode)
PRECISIONS: tuple[str, ...] = get_args(Precision)

MODE_DESCRIPTIONS: dict[str, str] = {
    "default": "published metric definitions [DEF]",
    "official": "official One2Any evaluator compatibility [O2A]",
}

# Symmetry discretisation steps (fraction of the diameter a point may travel between steps).
BOP_MAX_SYM_DISC_STEP = 0.01
OFFICIAL_MAX_SYM_DISC_STEP = 0.05

# The official MSSD / MSPD helpers keep only pts[:, :3] of a (1, N, 3) array.
OFFICIAL_VERTEX_COUNT = 3


def check_mode(mode: str) -> MetricsMode:
    """Return `mode` if it is "default" or "official", else raise ValueError."""
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    return mode  # type: ignore[return-value]


def check_precision(precision: str) -> Precision:
    """Return `precision` if it is "float32" or "float64", else raise ValueError."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision: expected one of {PRECISIONS}, got {precision!r}")
    return precision  # type: ignore[return-value]


def max_sym_disc_step(mode: MetricsMode) -> float:
    """Symmetry discretisation step of the mode: 0.01 (BOP) for "default", 0.05 for "official".

    Pass it to `o2a_jax.geometry.symmetry.symmetry_transforms` when building the symmetry set
    for MSSD / MSPD.
    """
    return BOP_MAX_SYM_DISC_STEP if check_mode(mode) == "default" else OFFICIAL_MAX_SYM_DISC_STEP


def round_float16(x) -> np.ndarray:
    """`x` rounded to float16 (round to nearest even) and returned as float64 numpy."""
    return np.asarray(x, dtype=np.float64).astype(np.float16).astype(np.float64)
