"""The pose solver of the evaluation hot path, over `o2a_jax.geometry.ransac`.

`make_solver(settings)` returns `solve(source, target, mask, key, scale_reference)` for batches:
source (B, N, 3) = S^-1 (roc - 0.5) (reference camera, metres), target (B, N, 3) the query point
map (query camera, metres), mask (B, N) bool, scale_reference (B,) object size in metres.
Returns (pose (B, 4, 4) source -> target = T_rel, inlier_ratio (B,), solved (B,) bool).

Default: `batched_ransac_umeyama` (correct hypothesis scoring, inliers within
`inlier_threshold` x object size, refit on the inliers). `official=True`: the official solver
with its defects (`official_estimate_rigid`, evaluation.md §8.6), for parity with published numbers.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax

from ..config import check_fields
from ..geometry.ransac import (
    DEFAULT_RELATIVE_THRESHOLD,
    batched_ransac_umeyama,
    official_estimate_rigid,
)


@dataclass(frozen=True)
class SolverSettings:
    """Solver options (recorded in every report).

    official: use the official solver (defects included) instead of the corrected RANSAC.
    num_hypotheses, sample_size: RANSAC budget. inlier_threshold: fraction of the object size
    (the reference's largest extent). min_points: fewer query mask pixels = unsolvable.
    """

    official: bool = False
    num_hypotheses: int = 100
    sample_size: int = 5
    inlier_threshold: float = DEFAULT_RELATIVE_THRESHOLD
    min_points: int = 5

    def __post_init__(self) -> None:
        check_fields(
            self,
            [
                ("num_hypotheses", self.num_hypotheses >= 1, ">= 1"),
                ("sample_size", self.sample_size >= 3, ">= 3"),
                ("inlier_threshold", self.inlier_threshold > 0, "> 0"),
                ("min_points", self.min_points >= 3, ">= 3"),
            ],
        )


@functools.cache
def _solver(settings: SolverSettings):
    return _build(settings)


def make_solver(settings: SolverSettings | None = None):
    """The batched, traceable solver of `settings` (default `SolverSettings()`).

    Cached per settings, so equal settings give the same function (and reuse compiled steps).
    """
    return _solver(SolverSettings() if settings is None else settings)


def _build(settings: SolverSettings):

    def solve(source, target, mask, key, scale_reference):
        keys = jax.random.split(key, source.shape[0])
        if settings.official:
            iterations = settings.num_hypotheses
            fit = jax.vmap(
                lambda k, s, t, m: official_estimate_rigid(k, s, t, m, num_iterations=iterations)
            )(keys, source, target, mask)
        else:
            fit = batched_ransac_umeyama(
                keys,
                source,
                target,
                mask,
                num_hypotheses=settings.num_hypotheses,
                sample_size=settings.sample_size,
                inlier_threshold=settings.inlier_threshold,
                scale_reference=scale_reference,
            )
        return fit.pose, fit.inlier_ratio, fit.valid

    return solve
