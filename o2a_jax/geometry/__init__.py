"""Geometry core: cameras, ROC, poses, symmetries, Umeyama and RANSAC pose fitting.

Conventions:
  * poses are 4x4 homogeneous matrices in metres: object-to-camera for absolute poses,
    camera-to-camera for relative poses (T_rel = T_q inv(T_ref), reference -> query camera);
  * images are NHWC; point maps (H, W, 3) are in metres in their own camera frame;
  * K is 3x3 in pixels; pixel (u, v) = (column, row), and back-projection at the integer pixel
    coordinates is x = z K^-1 [u, v, 1]^T;
  * camera / ROC / pose functions accept numpy (host pipeline: float64 math, numpy results in the
    inputs' float dtype) or jax arrays (jit-able, jax results); values are validated on concrete
    inputs (ValueError naming the argument), traced inputs are only shape-checked.

Modules: `camera` (intrinsics, depth, back-projection, crops), `roc` (reference object
coordinates), `pose` (rigid transforms and errors), `symmetry` (BOP symmetry sets), `umeyama`
(weighted least-squares rigid / similarity fit), `ransac` (robust fit, official-solver parity).
"""
