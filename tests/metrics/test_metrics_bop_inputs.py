"""MSSD / MSPD inputs: symmetry sets of any size, improper symmetries and GT poses behind the
camera refused, an official-mode float16 overflow (and an unprojectable estimate) a miss."""

import numpy as np
import pytest
from helpers.metric_refs import K, mspd_ref, mssd_mm_ref, pose, transform

from o2a_jax.geometry.pose import rotation_defects, rotation_matrix
from o2a_jax.geometry.symmetry import ORTHONORMAL_TOL, symmetry_transforms
from o2a_jax.metrics import bop
from o2a_jax.metrics.bop import mspd_correct, mspd_error, mssd_correct, mssd_error

RNG = np.random.default_rng(4)
POINTS = RNG.uniform(-0.05, 0.05, size=(40, 3))


def test_a_symmetry_set_larger_than_the_record_padding_is_scored_in_full():
    """The metrics take every transform of a 252-entry set (the match is entry 199). This
    passed before issue 25 too: it guards against a cap (e.g. the record's 128) being added
    to the metrics."""
    # Three discrete rotations about x and a continuous axis z at step 0.05: 4 x 63 = 252.
    flips = [pose((1.0, 0.0, 0.0), a, (0.0, 0.0, 0.0)) for a in (np.pi, np.pi / 2, -np.pi / 2)]
    info = {
        "symmetries_discrete": [f.reshape(-1).tolist() for f in flips],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    }
    sym, count = symmetry_transforms(info, max_sym_disc_step=0.05)
    assert count == 252 and sym.shape == (252, 4, 4)
    gt = pose((1.0, 0.0, 0.0), 3.1, (0.0, 0.01, 0.8))
    # The estimate is the GT seen through transform 199 = discrete 3 after rotation 10 of 63:
    # an exact symmetric match, past the first 128 entries.
    est = gt @ sym[3 * 63 + 10].astype(np.float64)
    want_mssd = mssd_mm_ref(est, gt, POINTS, sym.astype(np.float64))
    want_mspd = mspd_ref(est, gt, POINTS, sym.astype(np.float64))
    assert want_mssd < 1e-4 and want_mspd < 1e-4
    assert mssd_mm_ref(est, gt, POINTS, sym[:128].astype(np.float64)) > 10.0  # a cut set misses it
    got = mssd_error(est, gt, POINTS, sym, count, precision="float64")
    np.testing.assert_allclose(got, want_mssd, atol=1e-6)
    got = mspd_error(est, gt, POINTS, K, sym, count, precision="float64")
    np.testing.assert_allclose(got, want_mspd, atol=1e-6)


@pytest.mark.parametrize(
    "bad, what",
    [
        (np.diag([1.0, 1.0, -1.0, 1.0]), "not a proper rotation"),  # reflection, det -1
        (np.diag([2.0, 2.0, 2.0, 1.0]), "not a proper rotation"),  # scale
        (np.array([[1.0, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), "proper"),
        (np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1]]), "bottom row"),
    ],
)
def test_an_improper_symmetry_transform_is_refused_naming_its_index(bad, what):
    sym = np.stack([np.eye(4), pose(angle=1.0, t=(0, 0, 0)), bad])
    for call in (
        lambda: mssd_error(pose(), pose(), POINTS, sym, 3),
        lambda: mspd_error(pose(), pose(), POINTS, K, sym, 3),
    ):
        with pytest.raises(ValueError, match=f"sym_transforms: transform 2: .*{what}"):
            call()
    # the same entry past sym_count is padding and ignored
    assert mssd_error(pose(), pose(), POINTS, sym, 2) == 0.0


@pytest.mark.parametrize("z", [-0.8, 0.0, 0.02])
def test_mspd_refuses_a_gt_pose_that_puts_model_points_at_or_behind_the_camera(z):
    gt = pose(t=(0.0, 0.0, z))  # points reach z - 0.05 <= 0 for every case
    assert transform(gt, POINTS)[:, 2].min() <= 0
    with pytest.raises(ValueError, match="pose_gt: pose 1 .*behind the camera"):
        mspd_error(
            np.stack([pose(), pose()]), np.stack([pose(), gt]), POINTS, K, np.eye(4)[None], 1
        )
    # MSSD does not project: the same poses are scored
    want = mssd_mm_ref(pose(), gt, POINTS, [np.eye(4)])
    np.testing.assert_allclose(mssd_error(pose(), gt, POINTS, np.eye(4)[None], 1), want, rtol=1e-5)


def test_official_mode_counts_a_float16_translation_overflow_as_a_miss():
    far = pose(t=(0.0, 0.0, 70.0))  # 70 000 mm > 65 504, the largest float16
    good_est, gt = pose(angle=0.02, t=(0.0, 0.0, 0.81)), pose()
    est = np.stack([good_est, far, pose()])
    gts = np.stack([gt, gt, far])
    sym = np.eye(4)[None]
    mssd = mssd_error(est, gts, POINTS, sym, 1, mode="official")
    mspd = mspd_error(est, gts, POINTS, K, sym, 1, mode="official")
    assert np.isinf(mssd[1:]).all() and np.isinf(mspd[1:]).all()
    # the other pair is untouched by its batch mates
    alone = mssd_error(good_est, gt, POINTS, sym, 1, mode="official")
    assert mssd[0] == alone and np.isfinite(alone)
    assert not mssd_correct(mssd, 0.1)[1:].any() and not mspd_correct(mspd, 640)[1:].any()
    # default mode has no float16: the far estimate gets its real, finite error
    got = mssd_error(far, gt, POINTS, sym, 1, precision="float64")
    np.testing.assert_allclose(got, mssd_mm_ref(far, gt, POINTS, [np.eye(4)]), rtol=1e-9)


def test_an_estimate_that_puts_a_point_on_the_camera_plane_is_an_mspd_miss():
    points_on_plane = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]])
    est = pose(t=(0.0, 0.0, 0.0))  # the model origin on the camera centre: z = 0
    got = mspd_error(est, pose(), points_on_plane, K, np.eye(4)[None], 1)
    assert np.isinf(got) and not mspd_correct(np.atleast_1d(got), 640).any()


def test_a_non_finite_error_that_is_no_known_miss_is_refused(monkeypatch):
    """Only a float16 overflow and an estimate on the camera plane become inf; a NaN from
    anything else (here a kernel forced to return NaN) stops with an error, not a miss."""
    on_plane = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]])
    monkeypatch.setattr(bop, "run_kernel", lambda kernel, arrays, *a, **k: np.full(2, np.nan))
    two = np.stack([pose(), pose()])
    with pytest.raises(ValueError, match="pair 0 .*non-finite error nan"):
        mssd_error(two, two, POINTS, np.eye(4)[None], 1)
    with pytest.raises(ValueError, match="pair 1 .*non-finite error nan"):
        mspd_error(np.stack([pose(t=(0, 0, 0)), pose()]), two, on_plane, K, np.eye(4)[None], 1)
    far = pose(t=(0.0, 0.0, 70.0))  # official float16 overflow: the NaN of that pair is a miss
    got = mssd_error(np.stack([far, far]), two, POINTS, np.eye(4)[None], 1, mode="official")
    assert np.isinf(got).all()


@pytest.mark.parametrize("chunk_elements", [1, 39, 40, 41, 121, 1 << 22])
def test_the_gt_depth_check_is_chunked_and_finds_the_pose_behind_the_camera(chunk_elements):
    # 40 points: chunk_elements // 40 poses per block (at least 1); the bad pose lies in a later
    # block for every small budget
    gts = np.stack([pose(t=(0.0, 0.0, 0.5 + 0.01 * i)) for i in range(7)])
    want = np.array([transform(g, POINTS)[:, 2].min() for g in gts]) * 1000
    gts_mm = gts.copy()
    gts_mm[:, :3, 3] *= 1000
    got = bop.min_z(gts_mm, POINTS * 1000, chunk_elements)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    gts[5] = pose(t=(0.0, 0.0, 0.02))
    with pytest.raises(ValueError, match="pose_gt: pose 5 .*behind the camera"):
        mspd_error(gts, gts, POINTS, K, np.eye(4)[None], 1, chunk_elements=chunk_elements)


@pytest.mark.parametrize(
    "block, improper",
    [
        (rotation_matrix(np.array([1.0, 2.0, 3.0]), 0.7), False),
        (rotation_matrix(np.array([0.0, 0.0, 1.0]), 0.3) * 1.0002, False),  # rounded file entry
        (np.diag([1.0, 1.0, -1.0]), True),  # reflection
        (-np.eye(3), True),  # point reflection, det -1
        (np.eye(3) * 1.01, True),  # scale
        (np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), True),  # shear
        (np.zeros((3, 3)), True),  # det 0
    ],
)
def test_symmetry_files_and_metrics_apply_one_rotation_rule(block, improper):
    """geometry.pose.rotation_defects decides for both: the models_info check and the metrics'
    symmetry check refuse exactly the same blocks at the file tolerance."""
    got, gram, det = rotation_defects(block, ORTHONORMAL_TOL)
    want_gram = np.abs(block @ block.T - np.eye(3)).max()
    assert bool(got) == improper == (want_gram > ORTHONORMAL_TOL or np.linalg.det(block) <= 0)
    mat = np.eye(4)
    mat[:3, :3] = block
    file_entry = {"symmetries_discrete": [mat.reshape(-1).tolist()]}
    sym = np.stack([np.eye(4), mat])
    if improper:
        with pytest.raises(ValueError, match="not a proper rotation"):
            symmetry_transforms(file_entry)
        with pytest.raises(ValueError, match="transform 1: .*not a proper rotation"):
            mssd_error(pose(), pose(), POINTS, sym, 2)
    else:
        assert symmetry_transforms(file_entry)[1] == 2
        assert np.isfinite(mssd_error(pose(), pose(), POINTS, sym, 2))


def test_the_official_float16_overflow_starts_just_past_65_53125_m():
    """float16(t) has a 1/16 m spacing near 65.5 m: 65.53125 m rounds (to even) to 65.5 m ->
    65 500 mm -> 65 504, finite; the next float64 above rounds to 65.5625 m -> 65 562.5 mm,
    past float16's rounding limit 65 520: inf (evaluation.md §6.4)."""
    sym = np.eye(4)[None]
    edge = pose(t=(0.0, 0.0, 65.53125))
    finite = mssd_error(edge, pose(), POINTS, sym, 1, mode="official")
    # official: first three vertices, float16 poses; the error is the 65.5 m - 0.8 m offset
    assert np.isfinite(finite) and abs(finite - (65504.0 - 800.0)) < 1.0
    past = pose(t=(0.0, 0.0, np.nextafter(65.53125, 70.0)))
    assert np.isinf(mssd_error(past, pose(), POINTS, sym, 1, mode="official"))
