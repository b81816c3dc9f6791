"""Why a body fit failed, when the cause is the scan's orientation: upside down, or lying
down. Asked only after a poor or failed fit (the fit itself starts from a standing body):
the body's start poses (``fitting.initialise.hypotheses``) are placed on the scan as it is
and turned over or stood up, and a turned scan that they fit clearly better is the answer.
Pure numpy / scipy."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .body.base import BodyModel, Pose
from .metrics import sample_surface
from .scan_checks import ScanFrame

CLEARLY_BETTER = 0.92  # a turned scan whose start-pose distance is below this share of the upright one's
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
    from .fitting.initialise import PreparedScan, hypotheses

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


def orientation_problem(body: BodyModel, vertices: np.ndarray, faces: np.ndarray, frame: ScanFrame) -> str | None:
    """A one-line cause when the normalised scan (metres, Z up; ``frame`` maps the file's
    coordinates to it) is clearly upside down or lying down, else None."""
    upright = start_distance(body, vertices, faces)
    scores = {name: start_distance(body, vertices @ turn.T, faces) for name, turn in TURNS.items()}
    name = min(scores, key=scores.get)
    if scores[name] >= CLEARLY_BETTER * upright:
        return None
    head = TURNS[name].T @ np.array([0.0, 0.0, 1.0])  # where the head points in the normalised scan
    in_file = _file_axis(frame.rotation.T @ head)
    if name == "over":
        return (f"the scan is upside down: the head points along {in_file} of the file (a standing body fits it "
                "clearly better turned over): turn it over, or for a person who really is upside down (a handstand) "
                "pose the body in Blender and pass --body-params")
    up = "Y" if frame.up == "Y" else "Z"
    return (f"the person in the scan is lying down: the head points along {in_file} of the file (a standing body "
            f"fits it clearly better stood up); SHERT fits a standing person: rotate the scan so the head points "
            f"along +{up} (or pass --up if the file's up axis is another)")


def _file_axis(direction: np.ndarray) -> str:
    k = int(np.argmax(np.abs(direction)))
    return f"{'+' if direction[k] > 0 else '-'}{'XYZ'[k]}"
