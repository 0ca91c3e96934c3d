"""Procedural objects: superquadrics, lathes, prisms and compositions with procedural colours.

Every object is a pure function of (seed, obj_id, config): `make_object` draws its shape,
appearance, size and symmetry from `np.random.default_rng(SeedSequence([seed, OBJECT_STREAM,
obj_id]))`. Shapes are parametric grids (closed, outward CCW faces), centred on their bounding
box, scaled to a diameter in [config.diameter_min, config.diameter_max] metres.

Symmetric objects (a `config.symmetric_fraction` of them) have a shape *and* appearance that a
rotation maps onto itself; the rotation is recorded BOP-style in `models_info` (millimetres,
`symmetries_discrete` row-major 4x4, `symmetries_continuous` axis + offset). Their model-frame
origin is sometimes shifted off the symmetry axis so that offsets / translations are non-zero.
Asymmetric objects get colour blobs or noise textures that break every shape symmetry.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from o2a_jax.render.mesh import Mesh

from .config import SyntheticConfig

OBJECT_STREAM = 1
"""Seed-sequence stream id of object generation (pairs use other stream ids)."""

KINDS = (
    "superquadric",
    "lathe",
    "prism",
    "composite",
    "lathe_sym",
    "superquadric_round",
    "superquadric_4fold",
    "box_2fold",
    "prism_nfold",
)
SYMMETRIC_KINDS = KINDS[4:]


@dataclass(frozen=True, eq=False)
class SyntheticObject:
    """One procedural object: id, mesh (metres, model frame), kind and BOP models_info entry."""

    obj_id: int
    mesh: Mesh
    kind: str
    models_info: dict

    @property
    def diameter_m(self) -> float:
        return float(self.models_info["diameter"]) * 1e-3


# ----------------------------------------------------------------------------- grid geometry


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    """(2 (rows-1)(cols-1), 3) faces of a rows x cols vertex grid (row-major)."""
    i = (np.arange(rows - 1)[:, None] * cols + np.arange(cols - 1)[None, :]).reshape(-1)
    a, b, c, d = i, i + 1, i + cols, i + cols + 1
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _surface(grid: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed grid surface (rows, cols, 3) -> (vertices, outward faces without degenerates, uvs)."""
    rows, cols = grid.shape[:2]
    v = grid.reshape(-1, 3).astype(np.float64)
    f = _grid_faces(rows, cols)
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    f = f[area > 1e-12 * max(area.max(), 1e-30)]
    if _signed_volume(v, f) < 0:
        f = f[:, ::-1]
    return v, np.ascontiguousarray(f), uv.reshape(-1, 2)


def _spow(x: np.ndarray, e: float) -> np.ndarray:
    """sign(x) |x|^e, with |x| < 1e-12 (cos / sin rounding at multiples of pi / 2) set to 0."""
    x = np.where(np.abs(x) < 1e-12, 0.0, x)
    return np.sign(x) * np.abs(x) ** e


def superquadric(a, b, c, e1, e2, n_rows, n_cols):
    """Superquadric with semi-axes (a, b, c), exponents e1 (latitude) and e2 (longitude).

    n_cols - 1 longitude segments (a multiple of 4 keeps the 4-fold symmetry of a = b exact).
    Returns (vertices (V, 3), faces (F, 3), uvs (V, 2)).
    """
    eta = np.linspace(-np.pi / 2, np.pi / 2, n_rows)[:, None]
    omega = np.linspace(-np.pi, np.pi, n_cols)[None, :]
    ce, se = _spow(np.cos(eta), e1), _spow(np.sin(eta), e1)
    grid = np.stack(
        np.broadcast_arrays(
            a * ce * _spow(np.cos(omega), e2), b * ce * _spow(np.sin(omega), e2), c * se
        ),
        -1,
    )
    uu, vv = np.meshgrid(np.linspace(0, 1, n_cols), np.linspace(0, 1, n_rows))
    return _surface(grid, np.stack([uu, vv], -1))


def revolve(profile_s, profile_z, n_cols, polar=None):
    """Generalised solid of revolution: ring j at height z_j with radius s_j * polar(theta).

    profile_s starts and ends at 0 (closed caps); polar: radius factor of the angle (None = 1,
    a lathe). n_cols - 1 angular segments starting at theta = 0.
    Returns (vertices, faces, uvs) with u = angle / 2 pi, v = normalised profile arc length.
    """
    s = np.asarray(profile_s, np.float64)[:, None]
    z = np.asarray(profile_z, np.float64)[:, None]
    theta = np.linspace(0, 2 * np.pi, n_cols)[None, :]
    r = np.ones_like(theta) if polar is None else polar(theta)
    grid = np.stack(np.broadcast_arrays(s * r * np.cos(theta), s * r * np.sin(theta), z), -1)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(s[:, 0]), np.diff(z[:, 0])))])
    vv = (arc / max(arc[-1], 1e-12))[:, None]
    uu = np.linspace(0, 1, n_cols)[None, :]
    return _surface(grid, np.stack(np.broadcast_arrays(uu, vv), -1))


def torus(major, minor, n_rows, n_cols):
    """Torus about z: (vertices, faces, uvs)."""
    phi = np.linspace(0, 2 * np.pi, n_rows)[:, None]
    theta = np.linspace(0, 2 * np.pi, n_cols)[None, :]
    ring = major + minor * np.cos(phi)
    grid = np.stack(
        np.broadcast_arrays(ring * np.cos(theta), ring * np.sin(theta), minor * np.sin(phi)), -1
    )
    uu, vv = np.meshgrid(np.linspace(0, 1, n_cols), np.linspace(0, 1, n_rows))
    return _surface(grid, np.stack([uu, vv], -1))


def polygon_polar(n: int, phase: float = 0.0):
    """Radius factor of a regular n-gon (circumradius 1, a vertex at angle `phase`)."""
    sector = 2 * np.pi / n

    def polar(theta):
        return np.cos(np.pi / n) / np.cos(np.mod(theta - phase, sector) - np.pi / n)

    return polar


def box_profile(half_height: float):
    """Profile (s, z) of a flat-capped prism/cylinder, rim rows doubled for sharp edges."""
    h = half_height
    return [0.0, 1.0, 1.0, 1.0, 1.0, 0.0], [-h, -h, -h, h, h, h]


def _lathe_profile(rng, height: float, radius: float, n: int):
    t = np.linspace(0, 1, n)
    r = np.ones(n)
    for k in range(1, 4):
        r += rng.uniform(-0.25, 0.25) / k * np.sin(k * np.pi * t + rng.uniform(0, 2 * np.pi))
    r = radius * np.clip(r + rng.uniform(-0.3, 0.3) * t, 0.3, 1.5)
    z = height * (t - 0.5)
    s = np.concatenate([[0.0, r[0]], r, [r[-1], 0.0]])
    zz = np.concatenate([[z[0], z[0]], z, [z[-1], z[-1]]])
    return s, zz


# ----------------------------------------------------------------------------- appearance


def _random_color(rng) -> np.ndarray:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(60, 255), rng.uniform(80, 255)]]])
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255


def _smooth_noise(rng, shape: tuple[int, int], octaves=(4, 8, 16)) -> np.ndarray:
    """(h, w) float64 smooth noise in [0, 1]."""
    h, w = shape
    acc = np.zeros((h, w))
    for k, o in enumerate(octaves):
        small = rng.random((o, o)).astype(np.float32)
        acc += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) / (2**k)
    acc -= acc.min()
    return acc / max(acc.max(), 1e-12)


def _palette_map(rng, x: np.ndarray, n_colors: int = 3) -> np.ndarray:
    """Map values in [0, 1] (any shape) through a random piecewise-linear colour ramp, (..., 3)."""
    stops = np.stack([_random_color(rng) for _ in range(n_colors)])
    pos = np.linspace(0, 1, n_colors)
    return np.stack([np.interp(x, pos, stops[:, c]) for c in range(3)], -1)


def noise_texture(rng, size: int = 64) -> np.ndarray:
    """(size, size, 3) uint8 asymmetric procedural texture (noise ramp, optional stripes)."""
    x = _smooth_noise(rng, (size, size))
    if rng.random() < 0.5:
        yy, xx = np.mgrid[0:size, 0:size] / size
        angle = rng.uniform(0, np.pi)
        freq = rng.uniform(2, 8)
        x = 0.6 * x + 0.4 * (
            np.sin(2 * np.pi * freq * (np.cos(angle) * xx + np.sin(angle) * yy)) > 0
        )
    return np.round(_palette_map(rng, x) * 255).astype(np.uint8)


def row_texture(rng, size: int = 64) -> np.ndarray:
    """(size, size, 3) uint8 texture that varies along rows (v) only: bands and ramps."""
    x = _smooth_noise(rng, (size, 1), octaves=(3, 6, 12))[:, 0]
    if rng.random() < 0.5:
        x = np.floor(x * rng.integers(3, 7)) / 6.0
    col = _palette_map(rng, x)[:, None, :]
    return np.round(np.broadcast_to(col, (size, size, 3)) * 255).astype(np.uint8)


def blob_colors(rng, vertices: np.ndarray, n_blobs: int = 6) -> np.ndarray:
    """(V, 3) vertex colours: base colour plus coloured Gaussian blobs at random vertices."""
    extent = np.ptp(vertices, axis=0).max()
    col = np.broadcast_to(_random_color(rng), vertices.shape).copy()
    for _ in range(n_blobs):
        centre = vertices[rng.integers(vertices.shape[0])]
        sigma = extent * rng.uniform(0.08, 0.3)
        g = np.exp(-((vertices - centre) ** 2).sum(1) / (2 * sigma**2))[:, None]
        col = (1 - g) * col + g * _random_color(rng)
    return col


def band_colors(rng, coord: np.ndarray) -> np.ndarray:
    """(V, 3) colours that depend only on `coord` (V,) (e.g. height z): random bands / ramp."""
    t = (coord - coord.min()) / max(np.ptp(coord), 1e-12)
    phase = rng.uniform(0, 1)
    x = 0.5 + 0.5 * np.sin(2 * np.pi * (rng.uniform(1.0, 3.5) * t + phase))
    if rng.random() < 0.5:
        x = np.round(x * 3) / 3
    return _palette_map(rng, x * 0.7 + 0.3 * t)


def fold_colors(rng, vertices: np.ndarray, n: int) -> np.ndarray:
    """(V, 3) colours invariant under rotations by 2 pi / n about z but not under other motions."""
    z = vertices[:, 2]
    t = (z - z.min()) / max(np.ptp(z), 1e-12)
    ang = np.arctan2(vertices[:, 1], vertices[:, 0])
    rho = np.hypot(vertices[:, 0], vertices[:, 1])
    rho = rho / max(rho.max(), 1e-12)  # the angular pattern fades out at the axis (continuity)
    x = 0.5 * t + 0.5 * (0.5 + 0.5 * np.cos(n * ang + rng.uniform(0, 2 * np.pi)) * t * rho)
    return _palette_map(rng, x)


# ----------------------------------------------------------------------------- symmetries


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _discrete_entry(rot: np.ndarray, origin_m: np.ndarray) -> list[float]:
    """Row-major 16 numbers (mm) of x -> R (x - o) + o: the symmetry about an axis through o."""
    mat = np.eye(4)
    mat[:3, :3] = rot
    mat[:3, 3] = (origin_m - rot @ origin_m) * 1e3
    return [float(x) for x in mat.reshape(-1)]


# ----------------------------------------------------------------------------- objects


def _budget_grid(rng, max_triangles: int, cols_multiple: int = 4) -> tuple[int, int]:
    """(rows, cols) of a grid with about 2 (rows-1)(cols-1) <= max_triangles, cols-1 % m == 0."""
    tri = rng.uniform(0.4, 1.0) * max_triangles
    rows = max(int(np.sqrt(tri / 4.0)), 6)
    segs = max(cols_multiple * int(round(2 * rows / cols_multiple)), cols_multiple)
    while 2 * (rows - 1) * segs > max_triangles and segs > cols_multiple:
        segs -= cols_multiple
    return rows, segs + 1


def _shape(rng, kind: str, max_tri: int):
    """(vertices, faces, uvs, symmetry) of a `kind` shape at about unit size, uncentred.

    symmetry: None, ("continuous",) about z, or ("fold", n): rotations by 2 pi k / n about z.
    """
    if kind in ("superquadric", "superquadric_round", "superquadric_4fold", "box_2fold"):
        rows, cols = _budget_grid(rng, max_tri, 4)
        a, b, c = rng.uniform(0.4, 1.0, 3)
        e1, e2 = rng.uniform(0.2, 1.4), rng.uniform(0.2, 1.4)
        if kind in ("superquadric_round", "superquadric_4fold"):
            b = a
        if kind == "superquadric_round":
            e2 = 1.0
        if kind == "superquadric_4fold":
            e2 = rng.uniform(0.2, 0.6)
        if kind == "box_2fold":
            a, b = sorted((a, b))
            b = max(b, a * 1.3)
            e1, e2 = rng.uniform(0.1, 0.4), rng.uniform(0.1, 0.4)
        v, f, uv = superquadric(a, b, c, e1, e2, rows, cols)
        sym = {"superquadric_round": ("continuous",), "superquadric_4fold": ("fold", 4)}.get(
            kind, ("fold", 2) if kind == "box_2fold" else None
        )
        return v, f, uv, sym
    if kind in ("lathe", "lathe_sym"):
        rows, cols = _budget_grid(rng, max_tri, 4)
        s, z = _lathe_profile(rng, rng.uniform(0.8, 2.0), rng.uniform(0.3, 0.6), max(rows - 4, 4))
        v, f, uv = revolve(s, z, cols)
        return v, f, uv, ("continuous",) if kind == "lathe_sym" else None
    if kind in ("prism", "prism_nfold"):
        n = int(rng.choice([3, 5, 6, 8])) if kind == "prism_nfold" else int(rng.integers(3, 9))
        _, cols = _budget_grid(rng, max_tri // 2, n)
        s, z = box_profile(rng.uniform(0.2, 0.8))
        if kind == "prism_nfold":
            polar = polygon_polar(n)
        else:
            radii = rng.uniform(0.5, 1.0, n)

            def polar(theta, radii=radii):
                k = np.mod(theta / (2 * np.pi) * n, n)
                return np.interp(k, np.arange(n + 1), np.append(radii, radii[0]))

        v, f, uv = revolve(s, z, cols, polar)
        return v, f, uv, ("fold", n) if kind == "prism_nfold" else None
    if kind == "composite":
        return _composite(rng, max_tri) + (None,)
    raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")


def _composite(rng, max_tri: int):
    """A body (superquadric or lathe) with 1-2 attachments (torus handle, superquadric knobs)."""
    n_parts = int(rng.integers(2, 4))
    budget = max_tri // n_parts
    parts = []
    body_kind = "lathe" if rng.random() < 0.5 else "superquadric"
    v, f, uv, _ = _shape(rng, body_kind, budget)
    parts.append((v, f, uv))
    extent = np.ptp(v, axis=0)
    for _ in range(n_parts - 1):
        if rng.random() < 0.5:
            rows, cols = _budget_grid(rng, budget, 4)
            pv, pf, puv = torus(0.25 * extent.max(), 0.05 * extent.max(), max(rows // 2, 6), cols)
            rot = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # stand it up (xz plane)
            pv = pv @ rot.T + np.array([0.5 * extent[0], 0.0, rng.uniform(-0.2, 0.2) * extent[2]])
        else:
            pv, pf, puv, _ = _shape(rng, "superquadric", budget)
            pv = pv * rng.uniform(0.2, 0.45) * extent.max() / np.ptp(pv, axis=0).max()
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            pv = pv + 0.45 * direction * extent
        rz = _rot_z(rng.uniform(0, 2 * np.pi))
        parts.append((pv @ rz.T, pf, puv))
    verts, faces, uvs, offset = [], [], [], 0
    for pv, pf, puv in parts:
        verts.append(pv)
        faces.append(pf + offset)
        uvs.append(puv)
        offset += pv.shape[0]
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(uvs)


def make_object(config: SyntheticConfig, obj_id: int) -> SyntheticObject:
    """The procedural object `obj_id` of `config` (deterministic in config.seed and obj_id)."""
    if obj_id < 1:
        raise ValueError(f"obj_id: expected >= 1, got {obj_id}")
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, OBJECT_STREAM, obj_id]))
    if rng.random() < config.symmetric_fraction:
        kind = str(rng.choice(SYMMETRIC_KINDS))
    else:
        kind = str(rng.choice(KINDS[:4]))
    v, f, uv, sym = _shape(rng, kind, config.max_triangles)
    # Centre on the bounding box; symmetric shapes only along z, so that their symmetry axis
    # stays the z axis through the origin (the bbox centre of an odd n-gon is off-axis).
    centre = 0.5 * (v.min(0) + v.max(0))
    if sym is not None:
        centre[:2] = 0.0
    v = v - centre
    probe = Mesh(v, f)
    diameter = rng.uniform(config.diameter_min, config.diameter_max)
    v = v * (diameter / probe.diameter())

    colors, texture = None, None
    textured = kind != "composite" and rng.random() < 0.5
    if sym is None and textured:
        texture = noise_texture(rng)
    elif sym is None:
        colors = blob_colors(rng, v)
    elif sym[0] == "continuous" and textured:
        texture = row_texture(rng)
    elif sym[0] == "continuous":
        colors = band_colors(rng, v[:, 2])
    else:
        colors = fold_colors(rng, v, sym[1])

    shift = np.zeros(3)
    if sym is not None and rng.random() < 0.5:
        shift = rng.uniform(-0.1, 0.1, 3) * diameter
        v = v + shift
    mesh = Mesh(
        v.astype(np.float32),
        f,
        vertex_colors=None if colors is None else colors.astype(np.float32),
        uvs=None if texture is None else uv.astype(np.float32),
        texture=texture,
    )
    return SyntheticObject(obj_id, mesh, kind, _models_info(mesh, sym, shift))


def _models_info(mesh: Mesh, sym, shift: np.ndarray) -> dict:
    """BOP models_info entry (mm) of `mesh`, with the symmetry about the z axis through `shift`."""
    v = mesh.vertices.astype(np.float64) * 1e3
    lo, size = v.min(0), np.ptp(v, axis=0)
    info = {
        "diameter": mesh.diameter() * 1e3,
        "min_x": float(lo[0]),
        "min_y": float(lo[1]),
        "min_z": float(lo[2]),
        "size_x": float(size[0]),
        "size_y": float(size[1]),
        "size_z": float(size[2]),
    }
    if sym is not None and sym[0] == "continuous":
        info["symmetries_continuous"] = [
            {"axis": [0.0, 0.0, 1.0], "offset": [float(x) for x in shift * 1e3]}
        ]
    elif sym is not None:
        n = sym[1]
        info["symmetries_discrete"] = [
            _discrete_entry(_rot_z(2 * np.pi * k / n), shift) for k in range(1, n)
        ]
    return info


def make_distractor(rng: np.random.Generator, size_m: float) -> Mesh:
    """A low-poly clutter object (superquadric or prism, ~300-600 triangles) of diameter ~size_m."""
    if rng.random() < 0.5:
        v, f, uv = superquadric(*rng.uniform(0.3, 1.0, 3), *rng.uniform(0.2, 1.3, 2), 12, 25)
    else:
        n = int(rng.integers(3, 9))
        s, z = box_profile(rng.uniform(0.2, 1.0))
        v, f, uv = revolve(s, z, 4 * n + 1, polygon_polar(n))
    v = (v - 0.5 * (v.min(0) + v.max(0))) * (size_m / np.ptp(v, axis=0).max())
    if rng.random() < 0.5:
        return Mesh(v, f, uvs=uv, texture=noise_texture(rng, 32))
    return Mesh(v, f, vertex_colors=blob_colors(rng, v, 3))
