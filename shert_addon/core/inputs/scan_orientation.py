"""Why a body fit failed, when the cause is the scan's orientation: upside down, or lying
down. Asked only after a poor or failed fit (the fit itself starts from a standing body).
Upside down: the scan's top is wider than its bottom (a standing person's feet, apart, span
1.5-4x the crown of the head: 20 synthetic people, hair, hoods and skirts included), and the
body's start poses (``fitting.initialise.hypotheses``) fit it better turned over. Lying:
the scan is longer along a horizontal axis than it is tall, and the start poses fit it
clearly better stood up along that axis. Pure numpy / scipy."""
from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from ..body.base import BodyModel, Pose
from ..metrics.measures import sample_surface
from .scan_checks import ScanFrame

CLEARLY_BETTER = 0.92  # lying: a turned scan whose start-pose distance is below this share of the upright one's ...
FITS_A_PERSON_M = 0.18  # ... and below this (a standing person's scan: 10-17 cm; a box, a ball, a blob: 19 cm and more)
LYING_ELONGATION = 1.5  # lying along an axis: the scan is at least this much longer along it than it is tall
WIDER_TOP = 1.3  # upside down: the top 4 % of the scan spans this much more than the bottom 4 % (the feet)
TURNS = {  # normalised (Z up) scan -> the same scan turned over, or stood up from lying along an axis
    "over": np.diag([1.0, -1.0, -1.0]),
    "+X": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
    "-X": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
    "+Y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "-Y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}


def start_distance(body: BodyModel, vertices: np.ndarray, faces: np.ndarray, n_points: int = 3000) -> float:
    """Smallest two-way mean distance (m, each point capped at 20 cm) between the scan (metres,
    Z up) and the body's start poses standing on it (facings x arm poses)."""
    from ..fitting.initialise import PreparedScan, hypotheses

    v = np.asarray(vertices, np.float64)
    points, _ = sample_surface(v, faces, n_points, 0)
    scan = PreparedScan(v, faces, points, points, ScanFrame(), False)
    tree, best = cKDTree(points), np.inf
    for h in hypotheses(body, scan):
        posed = body.pose(h.shape, Pose(h.rotations)).vertices @ h.rotation.T + h.translation
        to_body, _ = cKDTree(posed).query(points)
        to_scan, _ = tree.query(posed)
        best = min(best, float(np.minimum(to_body, 0.2).mean() + np.minimum(to_scan, 0.2).mean()))
    return best


def end_spans(vertices: np.ndarray, faces: np.ndarray, share: float = 0.04) -> tuple[float, float]:
    """Horizontal diameters (m) of the bottom and the top ``share`` of the scan's height."""
    points, _ = sample_surface(np.asarray(vertices, np.float64), faces, 20_000, 0)
    z = points[:, 2]
    low, high = z.min(), z.max()
    cut = share * (high - low)
    return _diameter(points[z <= low + cut, :2]), _diameter(points[z >= high - cut, :2])


def _diameter(xy: np.ndarray) -> float:
    if len(xy) < 3:
        return 0.0
    try:
        xy = xy[ConvexHull(xy).vertices]
    except QhullError:  # all on a line
        pass
    return float(np.max(np.linalg.norm(xy[:, None] - xy[None], axis=2)))


def orientation_problem(body: BodyModel, vertices: np.ndarray, faces: np.ndarray, frame: ScanFrame) -> str | None:
    """A one-line cause when the normalised scan (metres, Z up; ``frame`` maps the file's
    coordinates to it) is clearly upside down or lying down, else None."""
    v = np.asarray(vertices, np.float64)
    extent = np.ptp(v, axis=0)
    upright = start_distance(body, v, faces)
    bottom, top = end_spans(v, faces)
    name = None
    if top > WIDER_TOP * bottom and start_distance(body, v @ TURNS["over"].T, faces) < upright:
        name = "over"
    else:
        lying = {"+X": extent[0], "-X": extent[0], "+Y": extent[1], "-Y": extent[1]}
        scores = {n: start_distance(body, v @ TURNS[n].T, faces) for n in lying
                  if lying[n] >= LYING_ELONGATION * extent[2]}
        best = min(scores, key=scores.get) if scores else None
        if best is not None and scores[best] < min(CLEARLY_BETTER * upright, FITS_A_PERSON_M):
            name = best
    if name is None:
        return None
    head = TURNS[name].T @ np.array([0.0, 0.0, 1.0])  # where the head points in the normalised scan
    in_file = _file_axis(frame.rotation.T @ head)
    if name == "over":
        return (f"the scan is upside down: the head points along {in_file} of the file (its top spans "
                f"{top / max(bottom, 1e-9):.1f}x its bottom, as feet do, and a standing body fits it better turned "
                "over): turn it over, or for a person who really is upside down (a handstand) pose the body in "
                "Blender and pass --body-params")
    up = "Y" if frame.up == "Y" else "Z"
    return (f"the person in the scan is lying down: the head points along {in_file} of the file (a standing body "
            f"fits it clearly better stood up); SHERT fits a standing person: rotate the scan so the head points "
            f"along +{up} (or pass --up if the file's up axis is another)")


def _file_axis(direction: np.ndarray) -> str:
    k = int(np.argmax(np.abs(direction)))
    return f"{'+' if direction[k] > 0 else '-'}{'XYZ'[k]}"
