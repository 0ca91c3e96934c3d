"""o2a-jax: a JAX/Flax reimplementation of One2Any (CVPR 2025).

Conventions used throughout the package:
  * images are NHWC (batch, height, width, channels), float32 unless stated;
  * poses are 4x4 homogeneous matrices in metres: object-to-camera for absolute poses,
    reference-camera-to-query-camera for relative poses;
  * intrinsics K are 3x3 in pixels; pixel (u, v) = (column, row) with integer pixel coordinates
    at pixel centres' integer indices (the official code's convention: x = z K^-1 [u, v, 1]).
"""

__version__ = "0.1.0"
