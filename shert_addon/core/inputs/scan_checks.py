"""Sanity checks on a user's scan: size, units and up axis.

(``scan_geometry.normalize_scan`` returns the scan in metres, Z up, and says what it assumed.)
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
HUMAN_HEIGHT_M = (0.4, 2.6)  # plausible extents of a (possibly partial) human scan in metres
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # (x, y, z) -> (x, -z, y)


class ScanError(ValueError):
    """The scan cannot be used (message says what to fix)."""


@dataclass
class ScanFrame:
    """How a scan was brought into metres / Z up: ``normalized = scale * rotation @ raw``."""

    units: str = "m"
    up: str = "Z"
    scale: float = 1.0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    notes: list[str] = field(default_factory=list)

    def apply(self, vertices: np.ndarray) -> np.ndarray:
        return (np.asarray(vertices, dtype=np.float64) @ self.rotation.T) * self.scale

    def invert(self, vertices: np.ndarray) -> np.ndarray:
        return (np.asarray(vertices, dtype=np.float64) / self.scale) @ self.rotation


def check_mesh(vertices: np.ndarray, faces: np.ndarray, name: str = "scan") -> None:
    """Refuse empty meshes, point clouds and non-finite coordinates."""
    if vertices is None or len(vertices) == 0:
        raise ScanError(f"{name} has no vertices")
    if faces is None or len(faces) == 0:
        raise ScanError(f"{name} has no faces (a point cloud?): SHERT needs a triangle mesh; reconstruct a surface first")
    if not np.isfinite(vertices).all():
        raise ScanError(f"{name} has NaN or infinite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ScanError(f"{name} has face indices out of range")


def detect_frame(vertices: np.ndarray, units: str = "auto", up: str = "auto") -> ScanFrame:
    """Guess units (from the largest extent: a person is 0.4-2.6 m) and the up axis
    (the axis of largest extent, Y or Z), unless given. Raises ScanError when no unit fits."""
    extent = np.ptp(np.asarray(vertices, dtype=np.float64), axis=0)
    frame = ScanFrame()
    if up == "auto":
        up = "Y" if extent[1] > 1.3 * max(extent[2], 1e-12) and extent[1] >= extent[0] else "Z"
        if up == "Y":
            frame.notes.append("detected Y up (converted to Blender's Z up)")
    up = up.upper()
    if up not in ("Y", "Z"):
        raise ScanError(f"unsupported up axis {up!r}: use Y or Z")
    frame.up = up
    if up == "Y":
        frame.rotation = Y_UP_TO_Z_UP.copy()
    height = float(extent.max())
    if units == "auto":
        fits = [u for u, s in UNIT_SCALES.items() if HUMAN_HEIGHT_M[0] <= height * s <= HUMAN_HEIGHT_M[1]]
        if not fits:
            raise ScanError(f"scan is {height:g} units tall: no unit (m, cm, mm) makes that a person; "
                            "rescale it or pass the units explicitly")
        units = fits[0]
        if units != "m":
            frame.notes.append(f"detected units {units} ({height:g} {units} tall; converted to metres)")
    if units not in UNIT_SCALES:
        raise ScanError(f"unknown units {units!r}: use m, cm or mm")
    frame.units, frame.scale = units, UNIT_SCALES[units]
    return frame


# --------------------------------------------------------------------------- face winding

def _edge_pairs(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Faces sharing a manifold edge (exactly two faces on it): (face a (P,), face b (P,),
    consistent (P,) bool: the edge runs in opposite directions, i.e. the same winding)."""
    f = np.asarray(faces)
    start, end = f.ravel().astype(np.int64), f[:, [1, 2, 0]].ravel().astype(np.int64)
    n = int(f.max()) + 1
    key = np.minimum(start, end)
    key *= n
    key += np.maximum(start, end)
    del end
    order = np.argsort(key)
    key = key[order]
    same = key[1:] == key[:-1]
    del key
    pad = np.concatenate([[False], same, [False]])
    first = np.flatnonzero(pad[1:-1] & ~pad[:-2] & ~pad[2:])  # runs of exactly two
    e1, e2 = order[first], order[first + 1]
    return e1 // 3, e2 // 3, start[e1] != start[e2]


def orient_faces(vertices: np.ndarray, faces: np.ndarray, min_region: float = 0.01
                 ) -> tuple[np.ndarray, np.ndarray, bool, list[str]]:
    """Make the winding consistent and outward: ``(faces (T, 3), reversed (T,) bool, oriented, notes)``.

    Faces joined through consistently wound manifold edges form regions. A region of at
    least ``min_region`` of the area is reversed when its outward flux about its piece's
    centroid, sum((c_f - c0) . n_f a_f) / (a * rms radius), is below -0.1 (it faces
    inward); a smaller region follows the larger regions it borders (majority of its
    border edges), else the flux rule. ``oriented`` is False when small regions decided by
    flux alone hold over 1 % of the area: then normals should be compared unoriented."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    m = len(f)
    if m == 0:
        return f, np.zeros(0, bool), True, []
    fa, fb, consistent = _edge_pairs(f)

    def labels_of(sel):
        graph = coo_matrix((np.ones(int(sel.sum()), np.int8), (fa[sel], fb[sel])), shape=(m, m))
        return connected_components(graph, directed=False)[1]

    piece = labels_of(np.ones(len(fa), bool))
    region = piece if consistent.all() else labels_of(consistent)
    # float32 geometry about the bounding-box centre: enough for the signs taken here, half the traffic
    v32 = (v - 0.5 * (v.min(axis=0) + v.max(axis=0))).astype(np.float32)
    a, b, c = v32[f[:, 0]].T, v32[f[:, 1]].T, v32[f[:, 2]].T  # (3, T) each
    centre = (a + b + c) / np.float32(3.0)
    b -= a
    c -= a
    cross = (b[1] * c[2] - b[2] * c[1], b[2] * c[0] - b[0] * c[2], b[0] * c[1] - b[1] * c[0])
    del a, b, c
    area = np.sqrt(cross[0] ** 2 + cross[1] ** 2 + cross[2] ** 2).astype(np.float64)
    piece_area = np.maximum(np.bincount(piece, area), 1e-300)
    rel = [centre[k] - (np.bincount(piece, area * centre[k]) / piece_area)[piece] for k in range(3)]
    radius = np.sqrt(np.bincount(piece, area * (rel[0] ** 2 + rel[1] ** 2 + rel[2] ** 2)) / piece_area)
    n_region = int(region.max()) + 1
    region_area = np.bincount(region, area, n_region)
    flux = np.bincount(region, rel[0] * cross[0] + rel[1] * cross[1] + rel[2] * cross[2], n_region)
    del rel, cross, centre
    region_piece = np.zeros(n_region, np.int64)
    region_piece[region] = piece
    flux /= np.maximum(region_area * radius[region_piece], 1e-300)
    big = region_area >= min_region * area.sum()
    flip = big & (flux < -0.1)
    # small regions: follow the big regions they border (border edges are inconsistent by definition)
    ra, rb = region[fa[~consistent]], region[fb[~consistent]]
    votes, total = np.zeros(n_region), np.zeros(n_region)
    for mine, other in ((ra, rb), (rb, ra)):
        sel = ~big[mine] & big[other]
        votes += np.bincount(mine[sel], ~flip[other[sel]], n_region)
        total += np.bincount(mine[sel], None, n_region)
    bordered = ~big & (total > 0)
    flip[bordered] = votes[bordered] > 0.5 * total[bordered]
    alone = ~big & ~bordered
    flip[alone] = flux[alone] < -0.1
    oriented = region_area[alone].sum() <= 0.01 * area.sum()
    reversed_faces = flip[region]
    notes = []
    if reversed_faces.any():
        f = f.copy()
        f[reversed_faces] = f[reversed_faces][:, ::-1]
        share = 100.0 * area[reversed_faces].sum() / max(area.sum(), 1e-300)
        notes.append(f"reversed the winding of {int(reversed_faces.sum())} inward-facing faces "
                     f"({share:.1f}% of the surface)")
    if not oriented:
        notes.append("the scan's face winding is inconsistent in places: normals are compared unoriented")
    return f, reversed_faces, bool(oriented), notes
__all__ = ["ScanError", "ScanFrame", "check_mesh", "detect_frame", "orient_faces"]
