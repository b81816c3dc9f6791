"""A binary PLY triangle mesh read straight into arrays (numpy, memory-mapped), for the
files Blender's PLY importer would read to the same arrays: a vertex element of float x, y, z
(optional nx, ny, nz and uchar red, green, blue, alpha) and a face element of one index list,
every face a triangle of three distinct in-range vertices, no face repeating another's vertices
(Blender's importer drops those). Anything else returns None: the caller uses the importer.
About 20x quicker than the importer on a 2M-triangle scan (docs/benchmarks.md, "Issue 26, fifth pass")."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .ply_file import FORMATS, read_header

PLAIN = {"x", "y", "z", "nx", "ny", "nz"}  # read (coordinates) or ignored (normals) by both readers
COLOURS = ("red", "green", "blue", "alpha")
ONE_KEY_VERTICES = 2**21  # up to this many vertices a face's three indices pack into one int64 key


def read_ply_triangles(path: Path | str) -> dict | None:
    """dict(vertices (N, 3) float64 (the file's float32 values), faces (M, 3) int32,
    colour_bytes (N, 3 or 4) uint8 or None) of a plain binary triangle PLY (module docstring),
    else None. The file is assumed checked (``ply_file.check_ply_file``)."""
    path = Path(path)
    header = read_header(path)
    if header.format == "ascii" or [e.name for e in header.elements] != ["vertex", "face"]:
        return None
    vertex, face = header.elements
    names = [n for n, _ in vertex.scalars]
    colours = [c for c in COLOURS if c in names]
    types = dict(vertex.scalars)
    if vertex.lists or not set(names) <= PLAIN | set(COLOURS) or not {"x", "y", "z"} <= set(names):
        return None
    if any(types[n] != "f4" for n in "xyz") or any(types[c] != "u1" for c in colours) \
            or colours not in ([], list(COLOURS[:3]), list(COLOURS)):
        return None
    if face.scalars or len(face.lists) != 1 or face.lists[0][0] not in ("vertex_indices", "vertex_index"):
        return None
    order = FORMATS[header.format]
    _, count_type, item_type = face.lists[0]
    if np.dtype(count_type).kind not in "iu" or np.dtype(item_type).kind not in "iu":
        return None
    vdt = np.dtype([(n, order + t) for n, t in vertex.scalars])
    fdt = np.dtype([("n", order + count_type), ("i", order + item_type, 3)])
    start = header.size + vertex.count * vdt.itemsize
    if path.stat().st_size != start + face.count * fdt.itemsize:  # not all triangles (or trailing bytes)
        return None
    v = np.memmap(path, dtype=vdt, mode="r", offset=header.size, shape=(vertex.count,))
    f = np.memmap(path, dtype=fdt, mode="r", offset=start, shape=(face.count,))
    try:
        if face.count == 0 or not (f["n"] == 3).all():
            return None
        faces = _triangles(np.asarray(f["i"]), vertex.count)
        if faces is None:
            return None
        vertices = np.empty((vertex.count, 3))
        for k, name in enumerate("xyz"):
            vertices[:, k] = v[name]
        colour = np.stack([np.asarray(v[c]) for c in colours], axis=1) if colours else None
    finally:
        del v, f
    return dict(vertices=vertices, faces=faces, colour_bytes=colour)


def _triangles(index: np.ndarray, n: int) -> np.ndarray | None:
    """(M, 3) int32 faces when every index is in range, no face has a repeated vertex and
    no two faces have the same three vertices (in any order); else None."""
    if index.min() < 0 or index.max() >= n:
        return None
    faces = index.astype(np.int32)
    a, b, c = (faces[:, k].astype(np.int64) for k in range(3))
    if ((a == b) | (b == c) | (c == a)).any():
        return None
    lo, hi = np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)
    mid = a + b + c - lo - hi
    if n <= ONE_KEY_VERTICES:  # 3 x 21 bits: one int64 key a face, one sort
        key = (lo << 42) | (mid << 21) | hi
        key.sort()
        return None if (key[1:] == key[:-1]).any() else faces
    order = np.lexsort((hi, mid, lo))
    lo, mid, hi = lo[order], mid[order], hi[order]
    same = (lo[1:] == lo[:-1]) & (mid[1:] == mid[:-1]) & (hi[1:] == hi[:-1])
    return None if same.any() else faces


__all__ = ["read_ply_triangles"]
