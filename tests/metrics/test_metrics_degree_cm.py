"""n°m-cm: hand-derived angles, inclusive thresholds, NOCS symmetries and the official mode."""

import numpy as np
import pytest

from o2a_jax.metrics.degree_cm import (
    degree_cm_accuracy,
    degree_cm_correct,
    degree_cm_label,
    degree_cm_thresholds,
    nocs_symmetry,
    rotation_translation_errors,
)


def _rot(axis: str, degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _pose(R, t=(0.0, 0.0, 1.0)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


GT = _pose(_rot("x", 20) @ _rot("z", -35), (0.1, -0.05, 0.9))


def test_rotation_and_translation_errors_hand_derived():
    est = _pose(GT[:3, :3] @ _rot("z", 7.5), GT[:3, 3] + [0.03, 0.0, -0.04])
    rot, trans = rotation_translation_errors(est, GT)
    assert rot == pytest.approx(7.5, abs=1e-9)
    assert trans == pytest.approx(5.0, abs=1e-12)


def test_scale_in_the_pose_is_removed():
    est = _pose(GT[:3, :3] @ _rot("y", 12.0), GT[:3, 3] + [0.0, 0.02, 0.0])
    scaled_est, scaled_gt = est.copy(), GT.copy()
    scaled_est[:3, :3] *= 2.5
    scaled_gt[:3, :3] *= 0.4
    rot, trans = rotation_translation_errors(scaled_est, scaled_gt)
    assert rot == pytest.approx(12.0, abs=1e-9)
    assert trans == pytest.approx(2.0, abs=1e-12)


def test_thresholds_are_inclusive():
    rot = np.array([5.0, np.nextafter(5.0, 6.0), 5.0, 10.0, 15.0])
    trans = np.array([5.0, 5.0, np.nextafter(5.0, 6.0), 10.0, 5.0])
    correct = degree_cm_correct(rot, trans, degree_cm_thresholds("default"))
    np.testing.assert_array_equal(correct["5deg5cm"], [True, False, False, False, False])
    np.testing.assert_array_equal(correct["10deg10cm"], [True, True, True, True, False])
    np.testing.assert_array_equal(correct["15deg5cm"], [True, True, False, False, True])
    accuracy = degree_cm_accuracy(rot, trans, degree_cm_thresholds("default"))
    assert accuracy == {"5deg5cm": 0.2, "10deg5cm": 0.4, "15deg5cm": 0.6, "10deg10cm": 0.8}


def test_threshold_sets_per_mode():
    assert degree_cm_thresholds("default") == ((5, 5), (10, 5), (15, 5), (10, 10))
    assert degree_cm_thresholds("official") == ((5, 5), (10, 5), (10, 10))
    assert degree_cm_label(10, 5) == "10deg5cm"


@pytest.mark.parametrize(
    "category, handle, kind",
    [
        ("bottle", 1, "y_axis"),
        ("bowl", 1, "y_axis"),
        ("can", 1, "y_axis"),
        ("mug", 0, "y_axis"),
        ("mug", 1, "none"),
        ("camera", 0, "none"),
        ("laptop", 1, "none"),
        ("phone", 1, "y_flip"),
        ("eggbox", 1, "y_flip"),
        ("glue", 1, "y_flip"),
    ],
)
def test_nocs_symmetry_kinds(category, handle, kind):
    assert nocs_symmetry(category, handle) == kind


def test_y_axis_symmetry_ignores_spin_about_y_and_measures_the_axis_tilt():
    spun = _pose(GT[:3, :3] @ _rot("y", 70.0), GT[:3, 3])
    tilted = _pose(GT[:3, :3] @ _rot("x", 30.0) @ _rot("y", 110.0), GT[:3, 3])
    est = np.stack([spun, tilted])
    gt = np.stack([GT, GT])
    rot, _ = rotation_translation_errors(est, gt, symmetry="y_axis")
    np.testing.assert_allclose(rot, [0.0, 30.0], atol=1e-6)
    plain, _ = rotation_translation_errors(est, gt, symmetry="none")
    assert plain[0] == pytest.approx(70.0, abs=1e-9)
    per_pair, _ = rotation_translation_errors(est, gt, symmetry=["none", "y_axis"])
    np.testing.assert_allclose(per_pair, [70.0, 30.0], atol=1e-6)


def test_y_flip_symmetry_takes_the_better_of_the_two():
    flipped = _pose(GT[:3, :3] @ _rot("y", 180.0) @ _rot("z", 4.0), GT[:3, 3])
    rot, _ = rotation_translation_errors(flipped, GT, symmetry="y_flip")
    assert rot == pytest.approx(4.0, abs=1e-6)
    plain, _ = rotation_translation_errors(flipped, GT)
    assert plain > 170.0


def test_official_mode_ignores_symmetry_and_clips_the_cosine():
    spun = _pose(GT[:3, :3] @ _rot("y", 70.0), GT[:3, 3])
    rot, _ = rotation_translation_errors(spun, GT, symmetry="y_axis", mode="official")
    assert rot == pytest.approx(70.0, abs=1e-9)
    same, _ = rotation_translation_errors(GT, GT, mode="official")
    assert same == pytest.approx(np.degrees(np.arccos(1.0 - 1e-12)), rel=1e-3)
    assert same > 8e-5
    exact, _ = rotation_translation_errors(GT, GT)
    assert exact < 1e-5


def test_bad_input_raises():
    with pytest.raises(ValueError, match="symmetry"):
        rotation_translation_errors(GT, GT, symmetry="z_axis")
    with pytest.raises(ValueError, match="symmetry"):
        rotation_translation_errors(GT, GT, symmetry=["none", "none"])
    with pytest.raises(ValueError, match="mode"):
        rotation_translation_errors(GT, GT, mode="nocs")
    with pytest.raises(ValueError, match="trans_cm"):
        degree_cm_correct([1.0, 2.0], [1.0], ((5, 5),))
