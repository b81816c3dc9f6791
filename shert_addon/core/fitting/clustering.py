"""A coarser copy of a large scan for the fit: vertex clustering on a uniform grid.

The fit reads the scan only through area-uniform surface samples (12k points with their
face normals), nearest-neighbour pairs with a Geman-McClure scale of 1-8 cm, renders for
the keypoint detector (256 px, about 8 mm a pixel) and per-part distances of a few cm.
Clustering with a cell of ``h`` moves every surface point by at most the cell's diagonal
(sqrt(3) h; about 5 mm for a standing adult at ``FIT_COPY_FACES``), so those samples and
pairs are the same up to that, well below the robust scale, a render pixel and the scans'
own noise and garments. The registration itself keeps the full scan.
"""
from __future__ import annotations

import numpy as np

from .. import mesh_ops

FIT_MAX_FACES = 400_000  # scans with more triangles are fitted on a clustered copy of
FIT_COPY_FACES = 200_000  # about this many (the families' 10k-300k scans are fitted as they are)


def cell_size(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> float:
    """Grid cell (the scan's units) giving about ``max_faces`` triangles: a surface of area A
    meshed at spacing h has about 2 A / h^2 of them (computed in chunks: no (T, 3, 3) copy)."""
    area = 0.0
    for lo in range(0, len(faces), 1_000_000):
        area += float(mesh_ops.face_areas(vertices, faces[lo:lo + 1_000_000]).sum())
    return float(np.sqrt(2.0 * area / max(max_faces, 1)))


def cluster_mesh(vertices: np.ndarray, faces: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: vertices (N, 3) of a cell of side ``h`` merge into their mean;
    faces (T, 3) are remapped, and those that collapse (two corners in one cell) or repeat
    another are dropped. Returns (vertices (M, 3) float64, faces (K, 3) int64), orientation kept."""
    v = np.asarray(vertices, dtype=np.float64)
    cells = np.floor((v - v.min(axis=0)) / h).astype(np.int64)
    dims = cells.max(axis=0) + 1
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    del cells
    _, label = np.unique(key, return_inverse=True)
    del key
    count = np.bincount(label)
    out_v = np.stack([np.bincount(label, weights=v[:, c]) for c in range(3)], axis=1) / count[:, None]
    f = label[np.asarray(faces, dtype=np.int64)]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(first)]
    used = np.zeros(len(out_v), bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return out_v[used], remap[f]


def fit_copy(vertices: np.ndarray, faces: np.ndarray, max_faces: int | None = None, copy_faces: int | None = None
             ) -> tuple[np.ndarray, np.ndarray, str | None]:
    """(vertices, faces, note): the scan itself when it has at most ``max_faces`` triangles
    (default ``FIT_MAX_FACES``), else its clustered copy with about ``copy_faces`` (default
    ``FIT_COPY_FACES``, at most ``max_faces``) and a note saying so."""
    faces = np.asarray(faces)
    max_faces = FIT_MAX_FACES if max_faces is None else max_faces
    copy_faces = min(FIT_COPY_FACES if copy_faces is None else copy_faces, max_faces)
    if len(faces) <= max_faces:
        return vertices, faces, None
    v = np.asarray(vertices, dtype=np.float64)
    h = cell_size(v, faces.reshape(-1, 3), copy_faces)
    cv, cf = cluster_mesh(v, faces.reshape(-1, 3), h)
    if len(cf) > 1.5 * copy_faces:  # a rough estimate on a very uneven mesh: once more, coarser
        cv, cf = cluster_mesh(v, faces.reshape(-1, 3), h * float(np.sqrt(len(cf) / copy_faces)))
    return cv, cf, f"fitted on a clustered copy of the scan ({len(cf):,} of its {len(faces):,} triangles)"


__all__ = ["FIT_COPY_FACES", "FIT_MAX_FACES", "cluster_mesh", "cell_size", "fit_copy"]
