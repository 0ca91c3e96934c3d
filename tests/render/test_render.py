"""The numpy z-buffer rasteriser against analytic depth, occlusion, shading and the pixel
convention (integer pixel coordinates are pixel centres)."""

import numpy as np
import pytest

from o2a_jax.geometry.camera import backproject_depth
from o2a_jax.render import Light, Mesh, NumpyRasterizer

W, H = 96, 80
K = np.array([[110.0, 0.0, 47.0], [0.0, 110.0, 39.0], [0.0, 0.0, 1.0]])


def quad(half: float, z: float = 0.0, color=(0.5, 0.5, 0.5), facing_camera=True) -> Mesh:
    """Square in the plane z (model frame), CCW seen from -z (i.e. facing a camera at -z)."""
    v = [[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]]
    # Seen from -z with y down in the image, (0, 3, 2), (0, 2, 1) is CCW -> normal -z.
    f = [[0, 3, 2], [0, 2, 1]] if facing_camera else [[0, 1, 2], [0, 2, 3]]
    return Mesh(np.array(v), np.array(f), vertex_colors=np.tile(color, (4, 1)))


def uv_sphere(r: float, n_lat: int, n_lon: int) -> Mesh:
    th = np.linspace(0, np.pi, n_lat + 1)[:, None]
    ph = np.linspace(0, 2 * np.pi, n_lon + 1)[None, :]
    v = np.stack(
        np.broadcast_arrays(
            r * np.sin(th) * np.cos(ph), r * np.sin(th) * np.sin(ph), r * np.cos(th)
        ),
        -1,
    ).reshape(-1, 3)
    i = (np.arange(n_lat)[:, None] * (n_lon + 1) + np.arange(n_lon)[None, :]).reshape(-1)
    a, b, c, d = i, i + 1, i + n_lon + 1, i + n_lon + 2
    f = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    return Mesh(v, f, vertex_colors=np.full(v.shape, 0.8))


def translation(x=0.0, y=0.0, z=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def test_fronto_parallel_plane_has_exact_constant_depth_and_background_is_empty():
    out = NumpyRasterizer().render([quad(0.1)], [translation(z=0.7)], K, W, H)
    covered = out.instance == 0
    # Pixel centres u with |u - cx| <= fx * 0.1 / 0.7 = 15.71 -> 31 columns, rows the same.
    assert covered.sum() == 31 * 31
    assert covered[39, 47] and covered[39, 47 + 15] and not covered[39, 47 + 16]
    np.testing.assert_array_equal(out.depth[covered], np.float32(0.7))
    assert np.all(out.depth[~covered] == 0) and np.all(out.instance[~covered] == -1)
    assert np.all(out.rgb[~covered] == 0)


def test_tilted_plane_depth_is_the_ray_plane_intersection_at_pixel_centres():
    # Plane through (0, 0, 0.8) with normal n (camera frame): z(u, v) = d / (n . K^-1 [u, v, 1]).
    angle = np.deg2rad(35.0)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    T = translation(z=0.8)
    T[:3, :3] = R
    out = NumpyRasterizer(cull_backfaces=False).render([quad(0.2)], [T], K, W, H)
    vv, uu = np.nonzero(out.instance == 0)
    n = R @ np.array([0.0, 0.0, 1.0])
    rays = np.stack([uu, vv, np.ones_like(uu)], 1).astype(np.float64) @ np.linalg.inv(K).T
    z = (n @ np.array([0.0, 0.0, 0.8])) / (rays @ n)
    assert uu.size > 500
    np.testing.assert_allclose(out.depth[vv, uu], z, rtol=2e-6)
    # Back-projection at integer (u, v) lands on the plane (the project's pixel convention).
    points, valid = backproject_depth(out.depth, K, out.instance == 0)
    np.testing.assert_allclose(points[valid] @ n, 0.8 * n[2], atol=2e-6)


def test_point_projects_to_the_pixel_round_of_its_image_coordinate():
    # A square of +-0.45 px centred on the image point (20.3, 29.6) contains exactly one
    # integer point, the centre of pixel (col 20, row 30) = (round(u), round(v)).
    z = 0.5
    x = (20.3 - K[0, 2]) * z / K[0, 0]
    y = (29.6 - K[1, 2]) * z / K[1, 1]
    half = 0.45 * z / K[0, 0]
    out = NumpyRasterizer().render([quad(half)], [translation(x, y, z)], K, W, H)
    assert np.argwhere(out.instance == 0).tolist() == [[30, 20]]


def test_sphere_depth_at_centre_and_silhouette_radius_match_analytic_values():
    r, dist = 0.1, 0.5
    mesh = uv_sphere(r, 96, 192)
    size = 129
    Kc = np.array([[150.0, 0.0, 64.0], [0.0, 150.0, 64.0], [0.0, 0.0, 1.0]])
    out = NumpyRasterizer().render([mesh], [translation(z=dist)], Kc, size, size)
    # Tessellation error of the polar cap: r (1 - cos(pi / 96)) = 5.4e-5 m.
    assert abs(out.depth[64, 64] - (dist - r)) < 1e-4
    radius_px = 150.0 * r / np.sqrt(dist**2 - r**2)  # tangent cone of the sphere: 30.62 px
    mask = out.instance == 0
    assert abs(np.sqrt(mask.sum() / np.pi) - radius_px) < 1.0
    cols = np.flatnonzero(mask[64])
    assert abs((cols.max() - cols.min() + 1) / 2 - radius_px) < 1.0
    # Interior depth follows the ray-sphere intersection.
    vv, uu = np.nonzero(mask)
    inner = (uu - 64.0) ** 2 + (vv - 64.0) ** 2 < (0.8 * radius_px) ** 2
    rays = np.stack([uu, vv, np.ones_like(uu)], 1)[inner].astype(np.float64) @ np.linalg.inv(Kc).T
    d = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    c = np.array([0.0, 0.0, dist])
    t = d @ c - np.sqrt((d @ c) ** 2 - (c @ c - r**2))
    np.testing.assert_allclose(out.depth[vv[inner], uu[inner]], t * d[:, 2], atol=2e-4)


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_nearer_object_wins_depth_and_instance_whatever_the_mesh_order(order):
    near = (quad(0.049, color=(1.0, 0.0, 0.0)), translation(x=0.02, z=0.5))
    far = (quad(0.1, color=(0.0, 0.0, 1.0)), translation(z=1.0))
    scene = [near, far]
    meshes = [scene[i][0] for i in order]
    poses = [scene[i][1] for i in order]
    out = NumpyRasterizer().render(meshes, poses, K, W, H)
    near_id, far_id = order.index(0), order.index(1)
    u_near = K[0, 2] + K[0, 0] * 0.02 / 0.5  # near square centre column (51.4)
    assert out.instance[39, round(u_near)] == near_id
    assert out.depth[39, round(u_near)] == np.float32(0.5)
    # Left of the near square (u from 47 + 110 * (-0.029) / 0.5 = 40.62) only the far one.
    assert out.instance[39, 39] == far_id and out.depth[39, 39] == np.float32(1.0)
    # Near square fully visible: columns 41..62, rows 29..49 (v = 39 +- 10.78).
    assert (out.instance == near_id).sum() == 22 * 21
    assert np.all(out.rgb[out.instance == near_id] == out.rgb[39, round(u_near)])
    assert out.rgb[39, round(u_near), 0] > 0 and out.rgb[39, round(u_near), 2] == 0


def test_lambertian_shading_of_vertex_colours_and_texture_lookup():
    light = Light(direction=(0.0, 0.0, -1.0), ambient=0.25, diffuse=0.5)
    out = NumpyRasterizer().render(
        [quad(0.1, color=(0.8, 0.4, 1.0))], [translation(z=0.7)], K, W, H, light
    )
    # n . l = 1 for a plane facing the camera: colour = albedo * (0.25 + 0.5).
    np.testing.assert_array_equal(out.rgb[39, 47], np.round(np.array([0.8, 0.4, 1.0]) * 0.75 * 255))
    oblique = Light(direction=(0.0, np.sin(1.0), -np.cos(1.0)), ambient=0.0, diffuse=1.0)
    out = NumpyRasterizer().render(
        [quad(0.1, color=(1.0, 1.0, 1.0))], [translation(z=0.7)], K, W, H, oblique
    )
    assert abs(int(out.rgb[39, 47, 0]) - round(255 * np.cos(1.0))) <= 1
    # A 2x2 texture on the quad: texel row = (1 - v) (h - 1), column = u (w - 1), nearest.
    tex = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 255]]], np.uint8)
    base = quad(0.1)
    uvs = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])  # vertex 0 at image top-left
    textured = Mesh(base.vertices, base.faces, uvs=uvs, texture=tex)
    full = Light(ambient=1.0, diffuse=0.0)
    out = NumpyRasterizer().render([textured], [translation(z=0.7)], K, W, H, full)
    assert out.rgb[39 - 10, 47 - 10].tolist() == [255, 0, 0]
    assert out.rgb[39 - 10, 47 + 10].tolist() == [0, 255, 0]
    assert out.rgb[39 + 10, 47 - 10].tolist() == [0, 0, 255]
    assert out.rgb[39 + 10, 47 + 10].tolist() == [255, 255, 255]


def test_back_faces_are_culled_only_when_asked():
    away = quad(0.1, facing_camera=False)
    assert (
        NumpyRasterizer().render([away], [translation(z=0.7)], K, W, H).instance == 0
    ).sum() == 0
    both = NumpyRasterizer(cull_backfaces=False).render([away], [translation(z=0.7)], K, W, H)
    assert (both.instance == 0).sum() == 31 * 31


def test_bad_arguments_raise_value_errors_naming_them():
    r = NumpyRasterizer()
    with pytest.raises(ValueError, match="poses"):
        r.render([quad(0.1)], [], K, W, H)
    with pytest.raises(ValueError, match="K"):
        r.render([quad(0.1)], [translation(z=1)], np.eye(2), W, H)
    with pytest.raises(ValueError, match="faces"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="uvs and texture"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), uvs=np.zeros((3, 2)))
