"""Metric inputs are checked before anything is computed (issue: a sheared or reflected
"rotation" gave 0 / 180 deg errors, a wrong bottom row and integer depth maps were accepted).

Protects: ADD, ADD-S, MSSD, MSPD and the n deg m cm errors raise ValueError naming the argument
for a reflected, sheared or scaled rotation block (degree_cm: a uniform positive scale is
allowed and removed) and for a bottom row other than (0, 0, 0, 1); float32-rounded rotations
pass; VSD refuses integer depth maps, naming the map.
"""

from __future__ import annotations

import numpy as np
import pytest

from o2a_jax.eval.vsd import vsd_from_depths
from o2a_jax.metrics.add import add_error, adds_error
from o2a_jax.metrics.bop import mspd_error, mssd_error
from o2a_jax.metrics.degree_cm import rotation_translation_errors

RNG = np.random.default_rng(2)
POINTS = RNG.uniform(-0.05, 0.05, (50, 3))
SYMS, COUNT = np.eye(4)[None], 1
K = np.array([[500.0, 0, 32], [0, 500, 24], [0, 0, 1]])


def _pose():
    q, _ = np.linalg.qr(RNG.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = q, [0.0, 0.0, 0.7]
    return pose


def _calls():
    return {
        "add": lambda e, g: add_error(e, g, POINTS),
        "adds": lambda e, g: adds_error(e, g, POINTS),
        "mssd": lambda e, g: mssd_error(e, g, POINTS, SYMS, COUNT),
        "mspd": lambda e, g: mspd_error(e, g, POINTS, K, SYMS, COUNT),
        "degree_cm": lambda e, g: rotation_translation_errors(e, g),
    }


def _broken(kind):
    pose = _pose()
    if kind == "reflected":
        pose[:3, 0] *= -1
    elif kind == "sheared":
        pose[:3, :3] = pose[:3, :3] @ np.array([[1.0, 0.2, 0], [0, 1, 0], [0, 0, 1]])
    elif kind == "bottom_row":
        pose[3] = [0.0, 0.0, 0.1, 1.0]
    return pose


@pytest.mark.parametrize("metric", sorted(_calls()))
@pytest.mark.parametrize("kind", ["reflected", "sheared", "bottom_row"])
@pytest.mark.parametrize("which", ["pose_est", "pose_gt"])
def test_improper_poses_raise_naming_the_argument(metric, kind, which):
    good, bad = _pose(), _broken(kind)
    est, gt = (bad, good) if which == "pose_est" else (good, bad)
    match = "bottom row" if kind == "bottom_row" else "proper rotation|det"
    with pytest.raises(ValueError, match=f"{which}: pose 0.*({match})"):
        _calls()[metric](est[None], gt[None])


@pytest.mark.parametrize("metric", sorted(_calls()))
def test_float32_rounded_rotations_pass_and_give_zero_error_for_equal_poses(metric):
    pose = _pose().astype(np.float32)
    err = np.asarray(_calls()[metric](pose[None], pose[None]), np.float64)
    assert np.all(np.abs(err) < 1e-3), err


def test_scale_only_in_degree_cm_and_removed_there():
    pose = _pose()
    scaled = pose.copy()
    scaled[:3, :3] *= 2.5
    rot, trans = rotation_translation_errors(scaled[None], pose[None])
    assert rot[0] < 1e-4 and trans[0] < 1e-9
    with pytest.raises(ValueError, match="pose_est: pose 0.*proper rotation"):
        add_error(scaled[None], pose[None], POINTS)


def test_vsd_refuses_integer_depth_maps_naming_the_map():
    depth = np.full((48, 64), 0.7)
    raw = np.full((48, 64), 700, np.uint16)
    with pytest.raises(ValueError, match="depth_test_m: expected a float depth map.*uint16"):
        vsd_from_depths(depth, depth, raw, K, 0.1)
    with pytest.raises(ValueError, match="depth_est_m: expected a float depth map"):
        vsd_from_depths(raw.astype(np.int32), depth, depth, K, 0.1)
    assert np.all(vsd_from_depths(depth, depth, depth, K, 0.1) == 0.0)
