"""Float64 numpy reference for the convolution tests."""

from __future__ import annotations

import numpy as np


def direct_correlation(x, k, stride: int, pads) -> np.ndarray:
    """float64 zero-padded cross-correlation, one einsum per tap.

    x (B, H, W, C); k (kh, kw, C, O) HWIO; pads ((top, bottom), (left, right)).
    Returns (B, H', W', O) float64.
    """
    x = np.pad(np.asarray(x, np.float64), ((0, 0), pads[0], pads[1], (0, 0)))
    k = np.asarray(k, np.float64)
    kh, kw = k.shape[:2]
    ho, wo = (x.shape[1] - kh) // stride + 1, (x.shape[2] - kw) // stride + 1
    return sum(
        np.einsum(
            "bhwc,co->bhwo",
            x[:, i : i + stride * (ho - 1) + 1 : stride, j : j + stride * (wo - 1) + 1 : stride],
            k[i, j],
        )
        for i in range(kh)
        for j in range(kw)
    )
