"""VSD renders both triangle sides (bop_toolkit does not cull): a cube wound inward scores the
same VSD as the outward cube, and both match a hand-derived count of pixels."""

from types import SimpleNamespace

import numpy as np
import pytest

from o2a_jax.eval.metric_registry import METRICS, ObjectPairs
from o2a_jax.eval.protocols import get_protocol
from o2a_jax.eval.scoring import ObjectModel, score_outcomes
from o2a_jax.eval.vsd import vsd_error, vsd_renderer
from o2a_jax.metrics.bop import VSD_TAUS
from o2a_jax.render import Mesh, NumpyRasterizer

W, H = 128, 96
K = np.array([[500.0, 0.0, 63.3], [0.0, 500.0, 47.7], [0.0, 0.0, 1.0]])
SIDE = 0.1  # cube edge, m
CENTRE = np.array([0.01, -0.005, 0.6])  # camera frame, m
DZ = 0.03  # the estimate is the GT moved 30 mm away from the camera


def cube(side: float) -> Mesh:
    """Axis-aligned cube about the origin, 12 triangles wound counter-clockwise from outside."""
    h = side / 2
    v = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))]
    return Mesh(v, np.array(faces))


def signed_volume(mesh: Mesh) -> float:
    tri = mesh.vertices.astype(np.float64)[mesh.faces]
    return float(np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6)


def translation(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def front_face_pixels(centre) -> np.ndarray:
    """(H, W) bool: pixel centres inside the projection of the face z = centre_z - SIDE / 2."""
    z = centre[2] - SIDE / 2
    u = np.arange(W)
    v = np.arange(H)
    lo_u, hi_u = (K[0, 2] + K[0, 0] * (centre[0] + s * SIDE / 2) / z for s in (-1, 1))
    lo_v, hi_v = (K[1, 2] + K[1, 1] * (centre[1] + s * SIDE / 2) / z for s in (-1, 1))
    return ((v >= lo_v) & (v <= hi_v))[:, None] & ((u >= lo_u) & (u <= hi_u))[None, :]


def hand_derived_vsd() -> np.ndarray:
    """The estimate's front face lies 30 mm behind the test surface (> delta = 15 mm), so it
    is visible only where the GT is (V^ = est pixels), inside the GT silhouette: union = GT
    pixels, intersection = estimate pixels, misalignment 30 mm x ray factor ~ 0.17 d."""
    gt = front_face_pixels(CENTRE)
    est = front_face_pixels(CENTRE + [0, 0, DZ])
    assert not (est & ~gt).any() and est.sum() < gt.sum()
    u = (np.arange(W) - K[0, 2]) / K[0, 0]
    v = (np.arange(H) - K[1, 2]) / K[1, 1]
    ray = np.sqrt(1 + u[None, :] ** 2 + v[:, None] ** 2)[est]
    misalign = DZ * ray / (SIDE * np.sqrt(3))
    costs = np.array([(misalign >= tau).sum() for tau in VSD_TAUS])
    return (costs + gt.sum() - est.sum()) / gt.sum()


def test_hand_derived_cube_has_errors_one_then_the_silhouette_difference():
    want = hand_derived_vsd()
    # tau <= 0.15: every shared pixel is misaligned -> 1; tau >= 0.2: the area outside only.
    assert np.all(want[:3] == 1.0) and np.all(want[3:] == want[3]) and 0.05 < want[3] < 0.15


@pytest.mark.parametrize("inward", [False, True])
def test_vsd_of_a_cube_is_the_hand_derived_value_whatever_its_winding(inward):
    mesh = cube(SIDE)
    assert signed_volume(mesh) > 0  # outward: counter-clockwise seen from outside
    if inward:
        mesh = Mesh(mesh.vertices, mesh.faces[:, ::-1].copy())
        assert signed_volume(mesh) < 0
    test_depth = np.where(front_face_pixels(CENTRE), CENTRE[2] - SIDE / 2, 0.0)
    errors = vsd_error(
        vsd_renderer(),
        mesh,
        translation(CENTRE + [0, 0, DZ]),
        translation(CENTRE),
        test_depth,
        K,
        SIDE * np.sqrt(3),
    )
    np.testing.assert_allclose(errors, hand_derived_vsd(), rtol=0, atol=1e-12)


def test_a_culling_renderer_shows_the_far_side_of_an_inward_cube_and_ar_refuses_it():
    outward = cube(SIDE)
    inward = Mesh(outward.vertices, outward.faces[:, ::-1].copy())
    culled = NumpyRasterizer(cull_backfaces=True).render([inward], [translation(CENTRE)], K, W, H)
    far = culled.depth[front_face_pixels(CENTRE) & (culled.depth > 0)]
    np.testing.assert_allclose(far.max(), CENTRE[2] + SIDE / 2, rtol=1e-6)  # the back face
    culling = NumpyRasterizer(cull_backfaces=True)
    pairs = _object_pairs(inward, culling)
    with pytest.raises(ValueError, match="culls back faces"):
        METRICS["ar"].per_pair(pairs)
    with pytest.raises(ValueError, match="culls back faces"):  # the public VSD function too
        vsd_error(culling, inward, translation(CENTRE), translation(CENTRE), culled.depth, K, 0.1)


def test_score_outcomes_refuses_a_culling_renderer_before_any_metric_runs():
    # no outcome at all: nothing is scored, so only a check at the start can raise
    protocol = get_protocol("tyol")
    with pytest.raises(ValueError, match="culls back faces"):
        score_outcomes([], {}, protocol, renderer=NumpyRasterizer(cull_backfaces=True))
    assert score_outcomes([], {}, protocol, renderer=vsd_renderer()) == []


def _object_pairs(mesh: Mesh, renderer, mode="default", est_t=CENTRE + [0, 0, DZ]) -> ObjectPairs:
    depth = np.where(front_face_pixels(CENTRE), CENTRE[2] - SIDE / 2, 0.0)
    outcome = SimpleNamespace(
        query_view=SimpleNamespace(depth=depth, rgb=np.zeros((H, W, 3), np.uint8)),
        record={"query_K_full": K, "ref_K_full": K},
    )
    model = ObjectModel(obj_id=1, points=mesh.vertices, diameter_m=SIDE * np.sqrt(3), mesh=mesh)
    est = translation(est_t)[None]
    gt = translation(CENTRE)[None]
    protocol = SimpleNamespace()
    return ObjectPairs([outcome], est, gt, model, protocol, mode, renderer)


def test_the_ar_vsd_of_an_inward_mesh_equals_the_outward_one_in_scoring():
    outward = cube(SIDE)
    inward = Mesh(outward.vertices, outward.faces[:, ::-1].copy())
    rows = [METRICS["ar"].per_pair(_object_pairs(m, vsd_renderer())) for m in (outward, inward)]
    np.testing.assert_allclose(rows[0]["vsd"][0], hand_derived_vsd(), atol=1e-12)
    np.testing.assert_allclose(rows[1]["vsd"][0], hand_derived_vsd(), atol=1e-12)
    assert rows[0]["ar_vsd"] == rows[1]["ar_vsd"]


def test_official_mode_scores_a_float16_overflow_as_a_miss_in_every_ar_part():
    """An estimate 70 m away overflows the official float16 mm translation: MSSD / MSPD inf,
    VSD errors 1, AR 0, and the pair is scored (the run goes on)."""
    far = _object_pairs(cube(SIDE), vsd_renderer(), "official", est_t=(0.0, 0.0, 70.0))
    row = METRICS["ar"].per_pair(far)
    assert row["mssd_mm"] == [np.inf] and row["mspd_px"] == [np.inf]
    assert row["vsd"] == [[1.0] * len(VSD_TAUS)]
    assert row["ar_mssd"] == row["ar_mspd"] == row["ar_vsd"] == row["ar"] == [0.0]
    near = METRICS["ar"].per_pair(_object_pairs(cube(SIDE), vsd_renderer(), "official"))
    assert np.isfinite(near["mssd_mm"][0]) and near["vsd"][0] != [1.0] * len(VSD_TAUS)
