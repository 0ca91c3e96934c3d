"""Minimal PLY reader (numpy): vertices and triangle faces of ascii / binary PLY files.

Supports `format ascii 1.0`, `binary_little_endian 1.0` and `binary_big_endian 1.0`, any scalar
vertex properties (x, y, z required) and a `face` element whose list property `vertex_indices`
(or `vertex_index`, else its first list) holds the triangles; further list properties (e.g. the
per-face `texcoord` of textured BOP models) are read past. BOP models are in millimetres; callers
convert units.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass(frozen=True)
class PlyMesh:
    """vertices (N, 3) float64 (file units); faces (F, 3) int64 or None; every vertex property."""

    vertices: np.ndarray
    faces: np.ndarray | None
    vertex_properties: dict[str, np.ndarray]


@dataclass
class _Element:
    name: str
    count: int
    scalars: list[tuple[str, str]]  # (name, numpy type code)
    lists: list[tuple[str, str, str]]  # (name, count type, item type)


def _parse_header(raw: bytes, path: Path) -> tuple[str, list[_Element], int]:
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (expected 'ply' ... 'end_header')")
    body_start = raw.index(b"\n", end) + 1
    fmt, elements = None, []
    for line in raw[:end].decode("ascii", errors="replace").splitlines()[1:]:
        tokens = line.split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        try:
            if tokens[0] == "format":
                fmt = tokens[1]
            elif tokens[0] == "element":
                elements.append(_Element(tokens[1], int(tokens[2]), [], []))
            elif tokens[0] == "property" and tokens[1] == "list":
                elements[-1].lists.append((tokens[4], _TYPES[tokens[2]], _TYPES[tokens[3]]))
            elif tokens[0] == "property":
                if elements[-1].lists:
                    raise ValueError("scalar property after a list property")
                elements[-1].scalars.append((tokens[2], _TYPES[tokens[1]]))
        except (IndexError, KeyError, ValueError) as err:
            raise ValueError(f"{path}: malformed PLY header line {line!r} ({err})") from err
    if fmt not in _FORMATS:
        raise ValueError(f"{path}: PLY format {fmt!r}, expected one of {tuple(_FORMATS)}")
    return fmt, elements, body_start


def _read_binary(data: bytes, offset: int, el: _Element, order: str, path: Path):
    """(scalar structured array, {list name: (count, length) int64 array}, new offset) of one
    binary element. Lists of the same length in every row are read in one numpy view; a list
    whose length varies (faces that are not all triangles) is an error naming it."""
    scalar_dtype = np.dtype([(n, order + t) for n, t in el.scalars])
    if not el.lists:
        arr = np.frombuffer(data, scalar_dtype, el.count, offset)
        return arr, {}, offset + el.count * scalar_dtype.itemsize
    if el.count == 0:
        return (
            np.zeros(0, scalar_dtype),
            {n: np.zeros((0, 0), np.int64) for n, _, _ in el.lists},
            offset,
        )
    fields: list = [("s", scalar_dtype)]
    pos = offset + scalar_dtype.itemsize
    for i, (_, ctype, itype) in enumerate(el.lists):  # the first row's lengths fix the layout
        length = int(np.frombuffer(data, order + ctype, 1, pos)[0])
        fields += [(f"n{i}", order + ctype), (f"v{i}", order + itype, (length,))]
        pos += np.dtype(order + ctype).itemsize + length * np.dtype(order + itype).itemsize
    row = np.dtype(fields)
    arr = np.frombuffer(data, row, el.count, offset)
    lists = {}
    for i, (name, _, _) in enumerate(el.lists):
        if not np.all(arr[f"n{i}"] == arr[f"n{i}"][0]):
            raise ValueError(
                f"{path}: element '{el.name}' list '{name}': lengths differ between rows "
                "(only uniform lists, e.g. all-triangle faces, are supported)"
            )
        lists[name] = np.array(arr[f"v{i}"])  # (count, length), the file's item type
    return arr["s"], lists, offset + el.count * row.itemsize


def _read_ascii(lines: list[bytes], start: int, el: _Element, path: Path):
    rows = [line.split() for line in lines[start : start + el.count]]
    if len(rows) != el.count:
        raise ValueError(f"{path}: element '{el.name}' truncated ({len(rows)} of {el.count})")
    n_s = len(el.scalars)
    scalar_dtype = np.dtype([(n, t) for n, t in el.scalars])
    scalars = np.zeros(el.count, scalar_dtype)
    for i, r in enumerate(rows):
        if len(r) < n_s:
            raise ValueError(
                f"{path}: element '{el.name}' row {i}: {len(r)} values, expected "
                f"{n_s} ({', '.join(n for n, _ in el.scalars)})"
            )
    if n_s:
        try:
            table = np.array([r[:n_s] for r in rows], dtype=np.float64)
        except ValueError as err:
            raise ValueError(f"{path}: element '{el.name}': non-numeric value ({err})") from err
        for j, (n, _) in enumerate(el.scalars):
            scalars[n] = table[:, j]
    items: dict[str, list] = {name: [] for name, _, _ in el.lists}
    for i, r in enumerate(rows):
        pos = n_s
        for name, _, _ in el.lists:
            try:
                count = int(r[pos])
            except (IndexError, ValueError) as err:
                raise ValueError(
                    f"{path}: element '{el.name}' row {i}: list '{name}' has no length"
                ) from err
            if len(r) < pos + 1 + count:
                raise ValueError(
                    f"{path}: element '{el.name}' row {i}: list '{name}' of {count} items is cut"
                )
            items[name].append(r[pos + 1 : pos + 1 + count])
            pos += 1 + count
    lists = {}
    for name, values in items.items():
        if len({len(x) for x in values}) > 1:
            raise ValueError(f"{path}: element '{el.name}' list '{name}': lengths differ")
        lists[name] = np.array(values, dtype=np.float64)  # _collect casts the vertex indices
    return scalars, lists, start + el.count


def read_ply(path: str | Path) -> PlyMesh:
    """Read a PLY file; ValueError naming the path on anything unsupported or malformed."""
    path = Path(path)
    raw = path.read_bytes()
    fmt, elements, body = _parse_header(raw, path)
    vertex, faces = None, None
    if fmt == "ascii":
        lines = [line for line in raw[body:].splitlines() if line.strip()]
        pos = 0
        for el in elements:
            scalars, lists, pos = _read_ascii(lines, pos, el, path)
            vertex, faces = _collect(el, scalars, lists, vertex, faces)
    else:
        offset = body
        for el in elements:
            try:
                scalars, lists, offset = _read_binary(raw, offset, el, _FORMATS[fmt], path)
            except ValueError as err:
                if str(path) in str(err):
                    raise
                raise ValueError(f"{path}: element '{el.name}' truncated ({err})") from err
            vertex, faces = _collect(el, scalars, lists, vertex, faces)
    if vertex is None or not {"x", "y", "z"} <= set(vertex.dtype.names or ()):
        raise ValueError(f"{path}: expected a 'vertex' element with x, y, z properties")
    xyz = np.stack([vertex[c].astype(np.float64) for c in "xyz"], axis=1)
    props = {n: np.array(vertex[n]) for n in vertex.dtype.names}
    return PlyMesh(vertices=xyz, faces=faces, vertex_properties=props)


def _collect(el, scalars, lists, vertex, faces):
    if el.name == "vertex":
        return scalars, faces
    if el.name == "face" and lists:
        for name in ("vertex_indices", "vertex_index"):
            if name in lists:
                return vertex, lists[name].astype(np.int64)
        return vertex, next(iter(lists.values())).astype(np.int64)
    return vertex, faces


def write_ply(path: str | Path, vertices, faces=None, *, colors=None, binary: bool = True) -> None:
    """Write vertices (N, 3) (float32), optional triangle faces (F, 3) and optional per-vertex
    colors (N, 3) uint8 (uchar red, green, blue) as a PLY file."""
    vertices = np.asarray(vertices, dtype=np.float32)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices: expected (N, 3), got {vertices.shape}")
    faces = None if faces is None else np.asarray(faces, dtype=np.int32)
    if faces is not None and (faces.ndim != 2 or faces.shape[1] != 3):
        raise ValueError(f"faces: expected (F, 3), got {faces.shape}")
    colors = None if colors is None else np.asarray(colors)
    if colors is not None and (colors.shape != vertices.shape or colors.dtype != np.uint8):
        raise ValueError(
            f"colors: expected (N, 3) uint8 like vertices {vertices.shape}, "
            f"got {colors.dtype} {colors.shape}"
        )
    n_faces = 0 if faces is None else len(faces)
    with open(path, "wb") as f:
        f.write(_header(len(vertices), n_faces, colors is not None, binary))
        if binary:
            f.write(_vertex_table(vertices, colors).tobytes())
            if n_faces:
                row = np.dtype([("n", "u1"), ("v", "<i4", (3,))])
                table = np.zeros(n_faces, row)
                table["n"], table["v"] = 3, faces
                f.write(table.tobytes())
        else:
            for i, v in enumerate(vertices):
                rgb = "" if colors is None else " {} {} {}".format(*colors[i])
                f.write(f"{v[0]:.9g} {v[1]:.9g} {v[2]:.9g}{rgb}\n".encode())
            for tri in faces if n_faces else ():
                f.write(f"3 {tri[0]} {tri[1]} {tri[2]}\n".encode())


def _header(n_vertices: int, n_faces: int, colored: bool, binary: bool) -> bytes:
    """PLY 1.0 header of `write_ply`: float x y z [uchar red green blue] [triangle faces]."""
    lines = [
        "ply",
        f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
        f"element vertex {n_vertices}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if colored:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    if n_faces:
        lines += [f"element face {n_faces}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def _vertex_table(vertices: np.ndarray, colors: np.ndarray | None) -> np.ndarray:
    """Binary little-endian vertex rows: x y z float32, then red green blue uint8 if given."""
    fields = [("xyz", "<f4", (3,))] + ([] if colors is None else [("rgb", "u1", (3,))])
    table = np.zeros(len(vertices), np.dtype(fields))
    table["xyz"] = vertices
    if colors is not None:
        table["rgb"] = colors
    return table
