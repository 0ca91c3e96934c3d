"""Minimal Wavefront OBJ reader (numpy): vertex positions and triangulated faces.

Reads `v x y z [w]` and `f` lines (`i`, `i/t`, `i//n`, `i/t/n` references, 1-based, negative =
relative to the vertices read so far); polygons are split into fans (0, k, k + 1). Everything
else (normals, texture coordinates, groups, materials) is read past. The NOCS / Real275 models
are OBJ files in metres; callers convert units.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class ObjMesh:
    """vertices (N, 3) float64 (file units); faces (F, 3) int64, 0-based."""

    vertices: np.ndarray
    faces: np.ndarray


def _vertex_index(token: str, count: int, where: str) -> int:
    """The 0-based vertex of one face reference (`i`, `i/t`, `i//n`, `i/t/n`)."""
    try:
        i = int(token.split("/")[0])
    except ValueError as err:
        raise ValueError(f"{where}: bad face reference {token!r}") from err
    index = i - 1 if i > 0 else count + i
    if i == 0 or not 0 <= index < count:
        raise ValueError(f"{where}: face reference {token!r} outside the {count} vertices so far")
    return index


def read_obj(path: str | Path) -> ObjMesh:
    """Vertices and triangles of the OBJ file at `path`; ValueError naming the file and line on a
    malformed `v` / `f` line or a face index outside the vertex list, or a file without faces."""
    path = Path(path)
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as err:
        raise ValueError(f"{path}: unreadable OBJ file ({err})") from err
    vertices: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    for number, line in enumerate(lines, start=1):
        parts = line.split()
        if not parts:
            continue
        where = f"{path}: line {number}"
        if parts[0] == "v":
            try:
                xyz = [float(v) for v in parts[1:4]]
            except ValueError as err:
                raise ValueError(f"{where}: expected 'v x y z', got {line.strip()!r}") from err
            if len(xyz) != 3:
                raise ValueError(f"{where}: expected 'v x y z', got {line.strip()!r}")
            vertices.append(xyz)
        elif parts[0] == "f":
            if len(parts) < 4:
                raise ValueError(f"{where}: a face needs at least 3 vertices: {line.strip()!r}")
            ids = [_vertex_index(t, len(vertices), where) for t in parts[1:]]
            faces.extend((ids[0], ids[k], ids[k + 1]) for k in range(1, len(ids) - 1))
    if not faces:
        raise ValueError(f"{path}: no faces ('f' lines) in the OBJ file")
    return ObjMesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
