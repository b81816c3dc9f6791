"""Prepare a raw scan for fitting: refuse non-people, remove a floor plane, bring it to
metres / Z up, sample it, and build the starting hypotheses (facing x arm pose)."""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from .. import mesh_ops
from ..body.base import Pose
from ..registration.garments import SkirtBand, detect_skirt
from ..metrics.measures import sample_surface
from ..registration.targets import count_index_build
from ..inputs.scan_checks import ScanError, ScanFrame, Y_UP_TO_Z_UP, detect_frame, orient_faces
from .clustering import fit_copy
from .priors import arm_pose, height_shape_index

FACINGS_DEG = (0.0, 90.0, 180.0, 270.0)  # rotation about up of the body (0: facing -Y)
ARM_ELEVATIONS_DEG = {"down": -80.0, "A": -45.0, "T": 0.0}
PARTIAL_HEIGHT_M = 1.2  # a standing adult scan shorter than this is treated as partial


class FitError(ValueError):
    """The scan cannot be fitted with a body (one-line message says why / what to fix)."""


@dataclass
class PreparedScan:
    """The normalised scan (metres, Z up): vertices (S, 3), faces (T, 3), sampled points
    (P, 3) with unit normals (P, 3); the frame from the raw scan; notes; partial flag."""

    vertices: np.ndarray
    faces: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    frame: ScanFrame
    partial: bool
    notes: list[str] = field(default_factory=list)
    garment: SkirtBand | None = None

    @cached_property
    def point_tree(self) -> cKDTree:
        """k-d tree of ``points``, built once and shared by the optimiser and the fit check."""
        count_index_build("scan_kdtree")
        return cKDTree(self.points)


@dataclass
class Hypothesis:
    """A start: world rotation about up (3, 3), translation (3,), bone rotvecs (J, 3), shape (S,)."""

    name: str
    rotation: np.ndarray
    translation: np.ndarray
    rotations: np.ndarray
    shape: np.ndarray


def check_input(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Validate arrays; FitError for empty input, point clouds, NaNs, bad indices."""
    v = None if vertices is None else np.asarray(vertices, dtype=np.float64)
    f = None if faces is None else np.asarray(faces)
    if v is None or v.ndim != 2 or v.shape[-1] != 3 or len(v) == 0:
        raise FitError("the scan has no vertices (expected an (N, 3) array)")
    if f is None or f.size == 0:
        raise FitError("the scan has no faces (a point cloud?): body fitting needs a triangle mesh; "
                       "reconstruct a surface first")
    f = f.reshape(-1, 3).astype(np.int64)
    if not np.isfinite(v).all():
        raise FitError("the scan has NaN or infinite vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise FitError("the scan has face indices out of range")
    area = mesh_ops.face_areas(v, f)
    if area.sum() <= 0:
        raise FitError("the scan has no surface area (degenerate faces)")
    return v, f


def find_dominant_plane(v: np.ndarray, f: np.ndarray, n_candidates: int = 96, seed: int = 0
                        ) -> tuple[np.ndarray, float, np.ndarray]:
    """The planar patch with the most area: (unit normal (3,), offset, face mask (T,)) where
    faces agree with the normal within ~12 deg and lie within 0.6 % of the scan extent."""
    fn = mesh_ops.face_normals(v, f)
    area = mesh_ops.face_areas(v, f)
    cen = v[f].mean(axis=1)
    tol = 0.006 * float(np.ptp(v, axis=0).max())
    rng = np.random.default_rng(seed)
    sub = rng.choice(len(f), size=min(len(f), 40_000), replace=False)
    cand = rng.choice(len(f), size=min(len(f), n_candidates), replace=False, p=area / area.sum())
    normal_ok = np.abs(fn[cand] @ fn[sub].T) > 0.978
    offset_ok = np.abs(np.einsum("cd,sd->cs", fn[cand], cen[sub]) - np.sum(fn[cand] * cen[cand], 1)[:, None]) < tol
    score = (normal_ok & offset_ok) @ area[sub]
    best = cand[int(np.argmax(score))]
    n, d = fn[best], float(fn[best] @ cen[best])
    inliers = (np.abs(fn @ n) > 0.978) & (np.abs(cen @ n - d) < tol)
    return n, d, inliers


def remove_floor(v: np.ndarray, f: np.ndarray, min_fraction: float = 0.2) -> tuple[np.ndarray, np.ndarray, list[str], np.ndarray | None]:
    """Drop a dominant plane (>= ``min_fraction`` of the surface area) and the small pieces it
    leaves. Returns (vertices, faces, notes, plane normal or None). FitError if nothing
    person-like is left."""
    area = mesh_ops.face_areas(v, f)
    n, d, inliers = find_dominant_plane(v, f)
    frac = float(area[inliers].sum() / area.sum())
    if frac < min_fraction:
        return v, f, [], None
    if area[~inliers].sum() < 0.05 * area.sum():
        raise FitError("the scan is a flat plane: no person found")
    side = v[f].mean(axis=1) @ n - d  # (T,) signed distance of face centres from the plane
    keep = ~inliers & (np.abs(side) > 0.5 * 0.006 * np.ptp(v, axis=0).max())
    f2 = f[keep]
    labels = mesh_ops.face_components(f2)
    a2 = area[keep]
    comp_area = np.bincount(labels, weights=a2)
    f2 = f2[comp_area[labels] >= 0.02 * comp_area.max()]
    if len(f2) == 0:
        raise FitError("the scan is a flat plane: no person found")
    used = np.zeros(len(v), bool)
    used[f2.ravel()] = True
    remap = np.cumsum(used) - 1
    note = f"removed a floor plane ({100 * frac:.0f}% of the scan's surface)"
    return v[used], remap[f2], [note], n


def _frame_from_plane(normal: np.ndarray, up: str) -> str:
    """Up axis suggested by a floor normal (Y or Z), else ``up`` unchanged."""
    if up != "auto":
        return up
    axis = int(np.argmax(np.abs(normal)))
    return {1: "Y", 2: "Z"}.get(axis, up) if abs(normal[axis]) > 0.9 else up


def check_single_person(v: np.ndarray, f: np.ndarray) -> None:
    """FitError when two or more large (> 10 % of the area), tall (> 60 % of the height)
    pieces stand apart (horizontal medians > 35 cm apart): several people side by side."""
    labels = mesh_ops.face_components(f)
    area = mesh_ops.face_areas(v, f)
    comp_area = np.bincount(labels, weights=area)
    big = np.flatnonzero(comp_area > 0.1 * area.sum())
    if len(big) < 2:
        return
    z_extent = np.ptp(v[:, 2])
    centres = []
    for c in big:  # a handful of components
        pts = v[np.unique(f[labels == c])]
        if np.ptp(pts[:, 2]) > 0.6 * z_extent:
            centres.append(np.median(pts[:, :2], axis=0))
    if len(centres) >= 2:
        c = np.asarray(centres)
        gap = np.linalg.norm(c[:, None] - c[None], axis=2).max()
        if gap > 0.35:
            raise FitError(f"the scan holds {len(centres)} separate person-sized pieces {gap:.2f} m apart "
                           "(several people?): crop it to one person")


def normalise(vertices, faces, units: str = "auto", up: str = "auto") -> tuple[np.ndarray, np.ndarray, ScanFrame]:
    """Validated, floor-free scan in metres / Z up plus the frame (``frame.apply(raw)``); a
    scan of more than ``clustering.FIT_MAX_FACES`` triangles as its clustered copy."""
    v, f = check_input(vertices, faces)
    v, f, clustered = fit_copy(v, f)
    f, _, _, winding_notes = orient_faces(v, f)  # the fit compares normals: inward-facing faces reversed
    v, f, notes, plane = remove_floor(v, f)
    notes = winding_notes + notes + ([clustered] if clustered else [])
    if plane is not None:
        up = _frame_from_plane(plane, up)
    try:
        frame = detect_frame(v, units=units, up=up)
    except ScanError as exc:
        raise FitError(str(exc)) from None
    if plane is not None:
        rot = Y_UP_TO_Z_UP if frame.up == "Y" else np.eye(3)
        if abs((rot @ plane)[2]) < 0.9:
            notes.append("removed a large plane that is not horizontal (a wall?)")
    frame.notes = notes + frame.notes
    vn = frame.apply(v)
    check_single_person(vn, f)
    return vn, f, frame


def prepare(vertices, faces, units="auto", up="auto", n_points: int = 12_000, seed: int = 0) -> PreparedScan:
    """Normalise and sample (area-uniform) the scan; flag partial (short) scans."""
    v, f, frame = normalise(vertices, faces, units, up)
    pts, face = sample_surface(v, f, n_points, seed)
    normals = mesh_ops.face_normals(v, f)[face]
    height = float(np.ptp(v[:, 2]))
    partial = height < PARTIAL_HEIGHT_M
    notes = list(frame.notes)
    if partial:
        notes.append(f"partial scan: only {height:.2f} m tall, treated as the upper body")
    garment = None if partial else detect_skirt(v, f, seed=seed)
    if garment is not None:  # the skirt says nothing about the legs under it: fit them from the rest
        on = garment.contains(pts)
        pts, normals = pts[~on], normals[~on]
        notes.append(f"skirt or dress detected (hem {garment.z_bottom - v[:, 2].min():.2f} m above the feet): "
                     "legs fitted under it from the hips and lower legs")
    return PreparedScan(v, f, pts, normals, frame, partial, notes, garment)


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def initial_shape(body, scan: PreparedScan) -> np.ndarray:
    """Default shape with the stature parameter set so the rest height ~ the scan's height."""
    shape = np.asarray(body.default_shape(), dtype=np.float64)
    k = height_shape_index(body)
    if k is None or scan.partial:
        return shape
    target = 1.01 * float(np.ptp(scan.vertices[:, 2]))  # posed, with holes: a little taller at rest
    grid = np.linspace(0.0, 1.0, 6) if body.name == "anny" else np.linspace(-2.5, 2.5, 6)
    heights = []
    for g in grid:  # six rest evaluations
        s = shape.copy()
        s[k] = g
        heights.append(body.height(s))
    heights = np.asarray(heights)
    order = np.argsort(heights)
    shape[k] = float(np.interp(target, heights[order], grid[order]))
    return shape


def torso_axis_deg(scan: PreparedScan) -> float:
    """Angle (deg, about up, from +X) of the major horizontal axis of the chest band: the
    subject's left-right axis (a torso is wider than deep), up to 180 deg."""
    z = scan.points[:, 2]
    top = z.max()
    height = top - z.min()
    lo, hi = (top - 0.45, top - 0.25) if scan.partial else (z.min() + 0.6 * height, z.min() + 0.72 * height)
    xy = scan.points[(z > lo) & (z < hi), :2]
    if len(xy) < 20:
        return 0.0
    xy = xy - np.median(xy, axis=0)
    w, v = np.linalg.eigh(xy.T @ xy)
    major = v[:, np.argmax(w)]
    return float(np.degrees(np.arctan2(major[1], major[0])))


def hypotheses(body, scan: PreparedScan, facings=None, arms=None) -> list[Hypothesis]:
    """Facing x arm configuration starts, each placed on the scan: horizontal medians
    aligned; feet on the scan's bottom (full scans) or head at its top (partial). Facings
    default to the four directions square to the chest's left-right axis."""
    if facings is None:
        base = torso_axis_deg(scan)
        facings = tuple((base + k * 90.0) % 360.0 for k in range(4))
    shape = initial_shape(body, scan)
    out = []
    arms = ARM_ELEVATIONS_DEG if arms is None else {a: ARM_ELEVATIONS_DEG[a] for a in arms}
    for arm, elevation in arms.items():
        rot = np.zeros((body.n_bones, 3)) if elevation is None else arm_pose(body, shape, elevation)
        posed = body.pose(shape, Pose(rot)).vertices
        for deg in facings:
            r = _rz(deg)
            pv = posed @ r.T
            t = np.zeros(3)
            t[:2] = np.median(scan.points[:, :2], 0) - np.median(pv[:, :2], 0)
            t[2] = (scan.vertices[:, 2].max() - pv[:, 2].max()) if scan.partial else \
                (scan.vertices[:, 2].min() - pv[:, 2].min())
            out.append(Hypothesis(f"facing {deg:.0f} deg, arms {arm}", r, t, rot, shape.copy()))
    return out


__all__ = ["FitError", "PreparedScan", "Hypothesis", "prepare", "hypotheses", "normalise", "remove_floor",
           "check_single_person", "initial_shape"]
