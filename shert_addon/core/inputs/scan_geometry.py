"""What a scan's geometry says before any advice about units or parameters: a degenerate
mesh (all vertices in one point, no area), a few stray vertices far from the rest (they
would make the scan "1e30 units tall"), a scan made of flat pieces (a box, not a person),
and a scan too small to be more than a part of a person. Each refusal names the cause.
Pure numpy / scipy."""
from __future__ import annotations

import numpy as np

from .. import mesh_ops
from .scan_checks import HUMAN_HEIGHT_M, UNIT_SCALES, ScanError, ScanFrame, check_mesh, detect_frame

OUTLIER_SPAN = 10.0  # a vertex farther than this many scan sizes from the bulk is an outlier
OUTLIER_SHARE = 0.005  # at most this share of the vertices: more is not "a few strays"
FLAT = 0.01  # a piece thinner than this share of its size is flat


def check_degenerate(vertices: np.ndarray, faces: np.ndarray, name: str = "scan") -> None:
    """ScanError for a mesh whose vertices all coincide, or whose faces have no area."""
    v = np.asarray(vertices, np.float64)
    extent = np.ptp(v, axis=0)
    if not extent.any():
        raise ScanError(f"{name} is degenerate: all {len(v):,} vertices are the same point "
                        f"{np.round(v[0], 6).tolist()}; export the scan's real geometry")
    if not mesh_ops.face_areas(v, faces).any():
        raise ScanError(f"{name} is degenerate: none of its {len(faces):,} faces has an area (all vertices on one "
                        "line?); export the scan's real geometry")


def robust_box(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) corners holding the middle 90 % of the vertices on each axis (vertex values,
    not interpolated: a few extreme vertices cannot move it)."""
    v = np.asarray(vertices, np.float64)
    sample = v[:: max(1, len(v) // 200_000)]
    return (np.percentile(sample, 5, axis=0, method="lower"),
            np.percentile(sample, 95, axis=0, method="higher"))


def check_outliers(vertices: np.ndarray, name: str = "scan") -> None:
    """ScanError when a few vertices (at most 0.5 %) lie more than ten scan sizes away from
    the rest: stray points of the capture, not part of the person."""
    v = np.asarray(vertices, np.float64)
    low, high = robust_box(v)
    size = float(np.max(high - low))
    if size <= 0:
        return
    away = np.linalg.norm(np.maximum(0.0, np.maximum(low - v, v - high)), axis=1)
    stray = away > OUTLIER_SPAN * size
    count = int(stray.sum())
    if count and count <= max(1, OUTLIER_SHARE * len(v)):
        k = int(np.argmax(away))
        which = "an outlier vertex" if count == 1 else f"{count:,} outlier vertices"
        at = "(" + ", ".join(f"{x:.4g}" for x in v[k]) + ")"
        raise ScanError(f"{name} has {which} far from the rest: vertex {k} at {at} lies {away[k]:.3g} units away, "
                        f"while the rest spans {size:.3g} units; delete the stray vertices and export the scan again")


def check_not_flat(vertices: np.ndarray, faces: np.ndarray, name: str = "scan") -> None:
    """ScanError when the pieces holding 95 % of the surface are all flat (a plane, a box's
    sides): there is no person in it."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces)
    labels = mesh_ops.face_components(f)
    area = mesh_ops.face_areas(v, f)
    piece_area = np.bincount(labels, area)
    order = np.argsort(-piece_area)
    covered = np.cumsum(piece_area[order]) / max(piece_area.sum(), 1e-300)
    big = order[: int(np.searchsorted(covered, 0.95)) + 1][:50]
    used = np.zeros(len(v), bool)
    for piece in big:
        used[:] = False
        used[f[labels == piece].ravel()] = True
        points = v[used]  # the piece's vertices in index order (as np.unique gives them)
        if len(points) < 3:
            continue
        centred = points - points.mean(axis=0)
        spread = np.sqrt(np.maximum(np.linalg.eigvalsh(centred.T @ centred / len(points)), 0.0))
        if spread[0] > FLAT * spread[-1]:
            return
    what = "one flat piece (a plane)" if len(big) == 1 else f"{len(big)} flat pieces (the sides of a box?)"
    raise ScanError(f"{name} is {what}, not a person: SHERT registers a scan of one person")


def check_size_of_person(vertices: np.ndarray, units: str = "auto", name: str = "scan") -> None:
    """ScanError for a scan too small to be more than part of a person (a head-only scan):
    below 0.4 m in the units given, or, with ``units`` auto, in metres while every other unit
    makes it smaller still."""
    height = float(np.max(np.ptp(np.asarray(vertices, np.float64), axis=0)))
    scale = UNIT_SCALES.get(units, 1.0)
    metres = height * scale
    if units == "auto" and any(HUMAN_HEIGHT_M[0] <= height * s <= HUMAN_HEIGHT_M[1] for s in UNIT_SCALES.values()):
        return
    if 0.05 <= metres < HUMAN_HEIGHT_M[0]:
        given = "" if units != "auto" else f" (read as metres; as cm or mm it is smaller still)"
        raise ScanError(f"{name} is only {metres:.2f} m tall{given}: a partial scan of a person (the head only?); "
                        "SHERT needs at least the upper body")


def check_volume_surface(vertices: np.ndarray, faces: np.ndarray, source_area: float | None, name: str) -> None:
    """ScanError for the surface of a Volume made from an open scan: Mesh to Volume fills only
    the closed parts of a mesh, so what is left is many small pieces with a fraction of the
    scan's area (``source_area``: the area of the mesh the volume was made from, if known)."""
    area = mesh_ops.face_areas(np.asarray(vertices, np.float64), faces)
    labels = mesh_ops.face_components(faces)
    largest = float(np.bincount(labels, area).max() / max(area.sum(), 1e-300))
    share = None if not source_area else float(area.sum() / source_area)
    if largest < 0.5 and (share is None or share < 0.5):
        of = "" if share is None else f", {100 * share:.0f}% of the area of the mesh it was made from"
        raise ScanError(f"{name} has almost no surface ({len(vertices):,} vertices in {int(labels.max()) + 1} small "
                        f"pieces{of}): Mesh to Volume fills only the closed parts of a mesh, and an open scan has "
                        "few; register the scan mesh itself, or close its holes first (e.g. a Remesh modifier)")


def check_geometry(vertices: np.ndarray, faces: np.ndarray, units: str = "auto", name: str = "scan") -> None:
    """The checks above in order: degenerate, outliers, flat pieces, a partial too small."""
    check_degenerate(vertices, faces, name)
    check_outliers(vertices, name)
    check_not_flat(vertices, faces, name)
    check_size_of_person(vertices, units, name)


def normalize_scan(vertices: np.ndarray, faces: np.ndarray, units: str = "auto", up: str = "auto",
                   name: str = "scan") -> tuple[np.ndarray, ScanFrame]:
    """Validate and convert a scan to metres, Z up. Returns (vertices (N, 3) float64, frame).
    The geometry is checked first (degenerate, stray vertices, flat pieces,
    a partial scan too small), before the units are guessed."""
    check_mesh(vertices, faces, name)
    check_geometry(vertices, faces, units, name)
    frame = detect_frame(vertices, units, up)
    return frame.apply(vertices), frame
