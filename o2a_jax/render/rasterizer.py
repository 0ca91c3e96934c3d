"""`NumpyRasterizer`: a vectorised CPU z-buffer rasteriser (numpy only, deterministic).

Algorithm: all meshes are moved into the camera frame and projected; every surviving triangle is
cut into pixel rows, and on each row the span of pixel centres inside it follows from its three
edge functions (float64), so one flat array holds exactly the inside fragments of the whole
scene. 1/z is affine in the image; the fragment with the largest 1/z wins each pixel
(`np.maximum.at`). Barycentrics, colours, UV lookups and normals are evaluated only for winners.
Depth is exact for planar geometry: the camera z of the triangle's plane along the ray through
the pixel centre (pixel convention in `o2a_jax.render.base`).

Limits: triangles with a vertex closer than `near` to the image plane are dropped (no clipping);
textures are sampled nearest-texel; no anti-aliasing.
"""

from __future__ import annotations

import numpy as np

from .base import Light, RenderOutput, check_render_args
from .mesh import Mesh

_GREY = 0.7


class NumpyRasterizer:
    """CPU implementation of the `Renderer` protocol.

    cull_backfaces: drop triangles whose outward side (CCW winding) faces away from the camera;
        valid for closed, consistently wound meshes and about halves the work. With culling off,
        both sides render and normals are flipped towards the camera for shading.
    near: minimum vertex depth, metres.
    """

    def __init__(self, cull_backfaces: bool = True, near: float = 1e-3) -> None:
        if near <= 0:
            raise ValueError(f"near: expected > 0, got {near}")
        self.cull_backfaces = bool(cull_backfaces)
        self.near = float(near)

    def render(
        self,
        meshes: list[Mesh],
        poses: list[np.ndarray],
        K: np.ndarray,
        width: int,
        height: int,
        light: Light | None = None,
    ) -> RenderOutput:
        """Render `meshes` placed by `poses` (object -> camera, metres) seen through `K` (px)."""
        poses64, K64 = check_render_args(meshes, poses, K, width, height)
        light = light if light is not None else Light()
        width, height = int(width), int(height)
        rgb = np.zeros((height, width, 3), np.uint8)
        depth = np.zeros((height, width), np.float32)
        instance = np.full((height, width), -1, np.int32)
        if not meshes:
            return RenderOutput(rgb, depth, instance)

        verts, faces, attrs, face_inst = _gather_scene(meshes, poses64)
        frags = _rasterize(verts, faces, K64, width, height, self.near, self.cull_backfaces)
        if frags is None:
            return RenderOutput(rgb, depth, instance)
        hit, tri, lam, zw = frags
        depth.reshape(-1)[hit] = zw.astype(np.float32)
        inst = np.take(face_inst, tri)
        instance.reshape(-1)[hit] = inst

        # Perspective-correct vertex weights w_k = lambda_k z / z_k (k = 0, 1, 2), then one
        # interpolation of the packed attributes [albedo (3), normal (3), uv (2)].
        corner = [np.take(faces[:, k], tri) for k in range(3)]
        lam_k = (1.0 - lam[0] - lam[1], lam[0], lam[1])
        att = None
        for k in range(3):
            w = (lam_k[k] * zw / np.take(verts[:, 2], corner[k])).astype(np.float32)
            term = w[:, None] * np.take(attrs, corner[k], axis=0)
            att = term if att is None else att + term
        albedo, n = att[:, 0:3], att[:, 3:6]
        _apply_textures(meshes, inst, att[:, 6:8], albedo)
        n /= np.maximum(np.sqrt(np.einsum("nc,nc->n", n, n)), np.float32(1e-20))[:, None]
        if not self.cull_backfaces:
            u = (hit % width).astype(np.float64)
            v = (hit // width).astype(np.float64)
            rays = np.stack([u, v, np.ones_like(u)], axis=1) @ np.linalg.inv(K64).T
            n *= np.where(np.einsum("nc,nc->n", n, rays) > 0.0, -1.0, 1.0).astype(np.float32)[
                :, None
            ]
        lambert = np.maximum(n @ light.unit_direction().astype(np.float32), np.float32(0))
        shade = np.float32(light.ambient) + np.float32(light.diffuse) * lambert
        col = np.clip(albedo * (shade * np.float32(255))[:, None], 0.0, 255.0)
        rgb.reshape(-1, 3)[hit] = (col + np.float32(0.5)).astype(np.uint8)
        return RenderOutput(rgb, depth, instance)


def _gather_scene(meshes: list[Mesh], poses: list[np.ndarray]):
    """Concatenate meshes in the camera frame.

    Returns float64 vertices (V, 3), int64 faces (F, 3), float32 packed vertex attributes
    (V, 8) = [albedo rgb in [0, 1] (grey for textured / uncoloured meshes), camera-frame
    normal (not normalised), uv (0 without texture)] and per-face mesh index (F,) int32.
    """
    verts, faces, attrs, inst = [], [], [], []
    offset = 0
    for i, (m, T) in enumerate(zip(meshes, poses, strict=True)):
        R, t = T[:3, :3], T[:3, 3]
        nv = m.vertices.shape[0]
        verts.append(m.vertices.astype(np.float64) @ R.T + t)
        faces.append(m.faces.astype(np.int64) + offset)
        a = np.zeros((nv, 8), np.float32)
        if m.vertex_colors is not None and m.texture is None:
            a[:, 0:3] = m.vertex_colors
        else:
            a[:, 0:3] = _GREY
        a[:, 3:6] = m.vertex_normals() @ R.T.astype(np.float32)
        if m.uvs is not None:
            a[:, 6:8] = m.uvs
        attrs.append(a)
        inst.append(np.full(m.num_faces, i, np.int32))
        offset += nv
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(attrs), np.concatenate(inst)


def _rasterize(verts, faces, K, width, height, near, cull):
    """Visible fragments (nearest surface per pixel centre) of all triangles.

    Each triangle is split into its pixel rows; on each row the span of pixel centres inside the
    triangle follows from its three edge functions, so only inside fragments are enumerated.
    1/z is affine in the image: the nearest fragment has the largest 1/z (`np.maximum.at`).
    Returns (hit (N,) int64 flat pixel indices, tri (N,) int64 face index, lam (2, N) float64
    screen-space barycentrics of vertices 1 and 2, z (N,) float64 camera depth), or None.
    """
    screen = _screen_triangles(verts, faces, K, width, height, near, cull)
    if screen is None:
        return None
    idx, fu, fv, fz, box = screen
    a1, b1, c1, a2, b2, c2 = _barycentric_planes(fu, fv)
    iz = 1.0 / fz
    d1, d2 = iz[1] - iz[0], iz[2] - iz[0]
    inverse_depth = (a1 * d1 + a2 * d2, b1 * d1 + b2 * d2, iz[0] + c1 * d1 + c2 * d2)
    edges = ((-a1 - a2, -b1 - b2, 1.0 - c1 - c2), (a1, b1, c1), (a2, b2, c2))
    spans = _row_spans(box, edges)
    if spans is None:
        return None
    hit, tri, invz = _nearest_fragments(spans, inverse_depth, width, height)
    pu, pv = (hit % width).astype(np.float64), (hit // width).astype(np.float64)
    lam = np.stack([a1[tri] * pu + b1[tri] * pv + c1[tri], a2[tri] * pu + b2[tri] * pv + c2[tri]])
    return hit, idx[tri], lam, 1.0 / invz


def _edge_vectors(fu: np.ndarray, fv: np.ndarray) -> tuple[np.ndarray, ...]:
    """(e1u, e1v, e2u, e2v, area2) of triangles with vertex pixel coordinates `fu`, `fv` (3, F):
    edges 0 -> 1 and 0 -> 2 and twice the signed area (> 0: the CCW, outward side faces away
    from the camera)."""
    e1u, e1v = fu[1] - fu[0], fv[1] - fv[0]
    e2u, e2v = fu[2] - fu[0], fv[2] - fv[0]
    return e1u, e1v, e2u, e2v, e1u * e2v - e1v * e2u


def _screen_triangles(verts, faces, K, width, height, near, cull):
    """The triangles that can cover a pixel centre: (face indices (T,), their vertices' u, v,
    camera z (3, T) each, pixel bounding box (x0, x1, y0, y1) (T,) each), or None.

    Dropped: a vertex closer than `near`, zero area, back faces with `cull`, no pixel centre
    in the clipped bounding box."""
    z = verts[:, 2]
    zs = np.maximum(z, near)
    u = (K[0, 0] * verts[:, 0] + K[0, 1] * verts[:, 1]) / zs + K[0, 2]
    v = K[1, 1] * verts[:, 1] / zs + K[1, 2]
    ft = faces.T
    fu, fv, fz = u[ft], v[ft], z[ft]  # (3, F)
    area2 = _edge_vectors(fu, fv)[4]
    keep = (np.minimum(np.minimum(fz[0], fz[1]), fz[2]) > near) & (
        (area2 < 0.0) if cull else (area2 != 0.0)
    )
    x0 = np.maximum(np.ceil(np.minimum(np.minimum(fu[0], fu[1]), fu[2])), 0.0)
    x1 = np.minimum(np.floor(np.maximum(np.maximum(fu[0], fu[1]), fu[2])), width - 1.0)
    y0 = np.maximum(np.ceil(np.minimum(np.minimum(fv[0], fv[1]), fv[2])), 0.0)
    y1 = np.minimum(np.floor(np.maximum(np.maximum(fv[0], fv[1]), fv[2])), height - 1.0)
    keep &= (x1 >= x0) & (y1 >= y0)
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return None
    return idx, fu[:, idx], fv[:, idx], fz[:, idx], (x0[idx], x1[idx], y0[idx], y1[idx])


def _barycentric_planes(fu: np.ndarray, fv: np.ndarray) -> tuple[np.ndarray, ...]:
    """(a1, b1, c1, a2, b2, c2): the barycentrics of vertices 1 and 2 as affine functions of the
    pixel centre (u, v), lambda_k = a_k u + b_k v + c_k (float64, (T,) each)."""
    e1u, e1v, e2u, e2v, area2 = _edge_vectors(fu, fv)
    inv_a = 1.0 / area2
    u0, v0 = fu[0], fv[0]
    a1, b1 = e2v * inv_a, -e2u * inv_a
    a2, b2 = -e1v * inv_a, e1u * inv_a
    return a1, b1, -(a1 * u0 + b1 * v0), a2, b2, -(a2 * u0 + b2 * v0)


def _row_spans(box, edges):
    """(count, lo, ry, rt): the inside pixel span of every (triangle, pixel row) that has one,
    `count` pixels from column `lo` on row `ry` of triangle `rt`; None when none has.

    box: the triangles' pixel bounding boxes (x0, x1, y0, y1); edges: the three edge functions
    (a, b, c) per triangle, a u + b v + c >= 0 inside."""
    x0, x1, y0, y1 = box
    ny = (y1 - y0 + 1.0).astype(np.int64)
    rt = np.repeat(np.arange(x0.size), ny)
    ry = y0[rt] + (np.arange(rt.size) - np.repeat(np.cumsum(ny) - ny, ny))
    lo, hi = x0[rt], x1[rt]
    eps = 1e-9  # barycentric slack: pixel centres on a shared edge belong to both triangles
    with np.errstate(divide="ignore", invalid="ignore"):
        for ea, eb, ec in edges:
            A = ea[rt]
            D = eb[rt] * ry + ec[rt] + eps  # edge value at u = 0 on this row (>= 0 inside)
            bound = -D / A
            lo = np.where(A > 0, np.maximum(lo, np.ceil(bound)), lo)
            hi = np.where(A < 0, np.minimum(hi, np.floor(bound)), hi)
            hi = np.where((A == 0) & (D < 0), lo - 1.0, hi)
    count = np.maximum(hi - lo + 1.0, 0.0).astype(np.int64)
    spans = np.flatnonzero(count)
    if spans.size == 0:
        return None
    return count[spans], lo[spans], ry[spans], rt[spans]


def _nearest_fragments(spans, inverse_depth, width: int, height: int):
    """(hit pixels (N,), triangle of each (N,), its 1/z (N,)): of the fragments of `spans`
    (`_row_spans`) the one with the largest 1/z per pixel, 1/z = a u + b v + c with (a, b, c)
    = `inverse_depth`; ties (shared edges at equal depth) keep one fragment."""
    count, lo, ry, rt = spans
    az, bz, cz = inverse_depth
    # Fragments: k-th pixel of each span.
    total = int(count.sum())
    fs = np.repeat(np.arange(count.size), count)
    k = (np.arange(total) - np.repeat(np.cumsum(count) - count, count)).astype(np.float64)
    start = ry * width + lo
    pix = (np.take(start, fs) + k).astype(np.int64)
    iz_start = az[rt] * lo + bz[rt] * ry + cz[rt]
    invz = np.take(iz_start, fs) + np.take(az[rt], fs) * k

    ibuf = np.zeros(width * height)
    np.maximum.at(ibuf, pix, invz)
    win = np.flatnonzero(invz == ibuf[pix])
    owner = np.full(width * height, -1, np.int64)
    owner[pix[win]] = win
    hit = np.flatnonzero(owner >= 0)
    frag = owner[hit]
    return hit, rt[fs[frag]], invz[frag]


def _apply_textures(meshes, inst: np.ndarray, uv: np.ndarray, albedo: np.ndarray) -> None:
    """Overwrite `albedo` (N, 3) rows of textured meshes with nearest-texel lookups, in place.

    inst: (N,) mesh index per pixel; uv: (N, 2) interpolated texture coordinates.
    """
    for i, m in enumerate(meshes):
        if m.texture is None:
            continue
        rows = np.flatnonzero(inst == i)
        if rows.size == 0:
            continue
        h, w = m.texture.shape[:2]
        col = np.clip(np.rint(uv[rows, 0] * (w - 1)), 0, w - 1).astype(np.int64)
        row = np.clip(np.rint((1.0 - uv[rows, 1]) * (h - 1)), 0, h - 1).astype(np.int64)
        texels = np.take(m.texture.reshape(-1, 3), row * w + col, axis=0)
        albedo[rows] = texels.astype(np.float32) * np.float32(1 / 255)
