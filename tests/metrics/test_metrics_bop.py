"""MSSD / MSPD / AR: hand-derived cases, float64 numpy brute force, official-mode differences."""

import numpy as np
import pytest
from helpers.metric_refs import K, mspd_ref, mssd_mm_ref, pose, project, transform

from o2a_jax.geometry.symmetry import symmetry_transforms
from o2a_jax.metrics.add import add_error
from o2a_jax.metrics.bop import (
    MSSD_THRESHOLDS,
    average_recall,
    mspd_correct,
    mspd_error,
    mspd_thresholds_px,
    mssd_correct,
    mssd_error,
    mssd_thresholds_mm,
    recalls,
    vsd_correct,
)

IDENTITY_SYM = np.eye(4)[None].astype(np.float32)


CUBE = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05)])


def test_identity_pose_gives_zero_mssd_and_mspd():
    gt = pose((1.0, 1.0, 0.0), 0.5, (0.05, -0.02, 0.9))
    assert mssd_error(gt, gt, CUBE, IDENTITY_SYM, 1) == 0.0
    # The two projections are evaluated by differently compiled code: rounding-level residue.
    assert mspd_error(gt, gt, CUBE, K, IDENTITY_SYM, 1, precision="float64") < 1e-9
    assert mspd_error(gt, gt, CUBE, K, IDENTITY_SYM, 1) < 1e-4


def test_one_centimetre_translation_hand_derived():
    # Cube corners at +-5 cm, centre 80 cm in front of the camera; shift 1 cm along x.
    # MSSD = 10 mm; MSPD = fx * 0.01 / z_min = 600 * 0.01 / 0.75 = 8 px (nearest corners).
    gt = pose()
    est = pose(t=(0.01, 0.0, 0.8))
    assert mssd_error(est, gt, CUBE, IDENTITY_SYM, 1) == pytest.approx(10.0, abs=1e-4)
    assert mssd_error(est, gt, CUBE, IDENTITY_SYM, 1, precision="float64") == pytest.approx(
        10.0, abs=1e-12
    )
    assert mspd_error(est, gt, CUBE, K, IDENTITY_SYM, 1) == pytest.approx(8.0, abs=1e-4)
    assert mspd_error(est, gt, CUBE, K, IDENTITY_SYM, 1, precision="float64") == pytest.approx(
        8.0, abs=1e-10
    )


def test_flip_symmetric_box_gives_zero_mssd_mspd_but_positive_add():
    rng = np.random.default_rng(0)
    half = rng.uniform(-1, 1, size=(60, 3)) * np.array([0.06, 0.04, 0.02])
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    box = np.concatenate([half, half @ flip[:3, :3].T])
    syms = np.stack([np.eye(4), flip, np.eye(4)]).astype(np.float32)  # padded to 3
    gt = pose((0.2, 1.0, 0.1), 0.8, (0.02, 0.03, 0.7))
    est = gt @ flip
    assert mssd_error(est, gt, box, syms, 2) < 1e-3
    assert mspd_error(est, gt, box, K, syms, 2) < 1e-3
    assert mssd_error(est, gt, box, syms, 1) > 50.0  # without the symmetry
    assert add_error(est, gt, box) > 0.03


def test_matches_brute_force_with_continuous_symmetry_and_padding():
    rng = np.random.default_rng(1)
    angle = rng.uniform(0, 2 * np.pi, size=150)
    cylinder = np.stack(
        [0.04 * np.cos(angle), 0.04 * np.sin(angle), rng.uniform(-0.06, 0.06, 150)], 1
    )
    cylinder[:, 2] += 0.01  # the symmetry axis passes through an offset
    info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 10]}]}
    syms, count = symmetry_transforms(info, max_sym_disc_step=0.2, max_count=20, unit_scale=1e-3)
    assert count == 16
    gt = np.stack(
        [pose(rng.normal(size=3), rng.uniform(0, np.pi), (0.0, 0.05, 0.9)) for _ in range(4)]
    )
    est = gt @ np.stack(
        [pose(rng.normal(size=3), rng.uniform(0, 0.5), rng.normal(0, 0.01, 3)) for _ in range(4)]
    )
    valid = syms[:count].astype(np.float64)
    want_mssd = [mssd_mm_ref(e, g, cylinder, valid) for e, g in zip(est, gt, strict=True)]
    want_mspd = [mspd_ref(e, g, cylinder, valid) for e, g in zip(est, gt, strict=True)]
    got_mssd = mssd_error(est, gt, cylinder, syms, count, precision="float64")
    got_mspd = mspd_error(est, gt, cylinder, K, syms, count, precision="float64")
    np.testing.assert_allclose(got_mssd, want_mssd, rtol=1e-10)
    np.testing.assert_allclose(got_mspd, want_mspd, rtol=1e-10)
    size_mm = 1000 * np.linalg.norm(cylinder.max(0) - cylinder.min(0))
    np.testing.assert_allclose(
        mssd_error(est, gt, cylinder, syms, count), want_mssd, rtol=0, atol=1e-6 * size_mm
    )
    np.testing.assert_allclose(
        mssd_error(est, gt, cylinder, syms, count, chunk_elements=1, precision="float64"),
        want_mssd,
        rtol=1e-10,
    )


def test_official_mode_uses_only_the_first_three_vertices_and_float16_poses():
    rng = np.random.default_rng(2)
    near = rng.uniform(-1, 1, size=(3, 3)) * 0.002
    far = rng.uniform(-1, 1, size=(200, 3)) * 0.08
    model = np.concatenate([near, far])
    gt = pose((0.3, 0.2, 1.0), 0.9, (0.03, -0.04, 0.85))
    est = gt @ pose((1.0, 0.0, 0.0), 0.15, (0.001, 0.0, 0.002))
    default_mssd = mssd_error(est, gt, model, IDENTITY_SYM, 1, precision="float64")
    official_mssd = mssd_error(
        est, gt, model, IDENTITY_SYM, 1, mode="official", precision="float64"
    )
    default_mspd = mspd_error(est, gt, model, K, IDENTITY_SYM, 1, precision="float64")
    official_mspd = mspd_error(
        est, gt, model, K, IDENTITY_SYM, 1, mode="official", precision="float64"
    )
    assert default_mssd == pytest.approx(mssd_mm_ref(est, gt, model, [np.eye(4)]), rel=1e-12)
    assert official_mssd < default_mssd - 5.0
    assert official_mspd < default_mspd - 5.0

    def half_mm(T):
        h = T.astype(np.float16)
        h[:3, 3] = h[:3, 3] * np.float16(1000)
        return h.astype(np.float64)

    e16, g16, pts_mm = half_mm(est), half_mm(gt), 1000 * near
    want_mssd = np.linalg.norm(transform(e16, pts_mm) - transform(g16, pts_mm), axis=1).max()
    want_mspd = np.linalg.norm(
        project(transform(e16, pts_mm)) - project(transform(g16, pts_mm)), axis=1
    ).max()
    assert official_mssd == pytest.approx(want_mssd, rel=1e-12)
    assert official_mspd == pytest.approx(want_mspd, rel=1e-12)


def test_mssd_and_mspd_correctness_is_strict():
    np.testing.assert_allclose(mssd_thresholds_mm(0.2), np.arange(1, 11) * 10.0)
    correct = mssd_correct([10.0, 9.99, 100.0], 0.2)
    np.testing.assert_array_equal(correct[0], [False] + [True] * 9)
    np.testing.assert_array_equal(correct[1], [True] * 10)
    np.testing.assert_array_equal(correct[2], [False] * 10)
    np.testing.assert_allclose(mspd_thresholds_px(1280), np.arange(1, 11) * 10.0)
    np.testing.assert_allclose(mspd_thresholds_px(1280, mode="official"), np.arange(1, 11) * 5.0)
    np.testing.assert_array_equal(mspd_correct([5.0], 640)[0], [False] + [True] * 9)
    np.testing.assert_array_equal(mspd_correct([5.0], 1280)[0], [True] * 10)
    np.testing.assert_array_equal(
        mspd_correct([5.0], 1280, mode="official")[0], [False] + [True] * 9
    )


def test_average_recall_over_available_errors():
    rng = np.random.default_rng(3)
    d = 0.15
    mssd_mm = rng.uniform(0, 90, size=40)
    mspd_px = rng.uniform(0, 60, size=40)
    vsd = rng.uniform(0, 1, size=(40, 10))
    want_mssd = [np.mean(mssd_mm < th * d * 1000) for th in MSSD_THRESHOLDS]
    want_mspd = [np.mean(mspd_px < th) for th in range(5, 55, 5)]
    want_vsd = np.mean([[np.mean(vsd[:, i] < th) for th in MSSD_THRESHOLDS] for i in range(10)])
    r_mssd = recalls(mssd_correct(mssd_mm, d))
    r_mspd = recalls(mspd_correct(mspd_px, 640))
    r_vsd = recalls(vsd_correct(vsd))
    np.testing.assert_allclose(r_mssd, want_mssd)
    np.testing.assert_allclose(r_mspd, want_mspd)
    two = average_recall(mode="default", mssd=r_mssd, mspd=r_mspd)
    assert two.ar_mssd == pytest.approx(np.mean(want_mssd))
    assert two.ar_mspd == pytest.approx(np.mean(want_mspd))
    assert two.ar == pytest.approx((np.mean(want_mssd) + np.mean(want_mspd)) / 2)
    assert two.ar_vsd is None and two.components == ("mssd", "mspd")
    three = average_recall(mode="official", vsd=r_vsd, mssd=r_mssd, mspd=r_mspd)
    assert three.ar_vsd == pytest.approx(want_vsd)
    assert three.ar == pytest.approx((want_vsd + np.mean(want_mssd) + np.mean(want_mspd)) / 3)
    assert three.to_dict()["components"] == ["vsd", "mssd", "mspd"]
    assert two.mode == "default" and three.to_dict()["mode"] == "official"


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: average_recall(mode="default"), "at least one"),
        (lambda: average_recall(mode="bop", mssd=np.ones(10)), "mode"),
        (lambda: average_recall(mode="default", mssd=np.ones(9)), "mssd"),
        (lambda: average_recall(mode="default", mspd=np.full(10, 1.5)), "mspd"),
        (lambda: mssd_correct([1.0], 0.0), "diameter"),
        (lambda: mssd_correct([1.0, 2.0], [0.1, 0.2, 0.3]), "diameters_m"),
        (lambda: mspd_correct([1.0], 0), "image_width"),
        (lambda: vsd_correct(np.zeros((3, 9))), "vsd_errors"),
        (lambda: mssd_error(np.eye(4), np.eye(4), CUBE, IDENTITY_SYM, 2), "sym_count"),
        (lambda: mssd_error(np.eye(4), np.eye(4), CUBE, 2 * IDENTITY_SYM, 1), "identity"),
        (lambda: mspd_error(np.eye(4), np.eye(4), CUBE, np.eye(4), IDENTITY_SYM, 1), "K"),
        (lambda: mssd_error(np.eye(4), np.eye(4), CUBE, IDENTITY_SYM, 1, mode="bop"), "mode"),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()
