"""Automatic body fitting as a service (numpy: runs wherever the add-on runs)."""
from __future__ import annotations

import numpy as np

from ..core.body import BodyModel
from ..core.inputs.formats import LANDMARKS
from ..core.inputs.scan_checks import ScanError, check_mesh, detect_frame
from ..core.inputs.scan_geometry import check_geometry
from ..core.inputs.scan_orientation import orientation_problem
from .errors import UsageError
from .progress import console_progress

LANDMARKS_VERSION = LANDMARKS.version  # OUT_landmarks.json as ``landmarks_record`` writes it
LANDMARKS_RECORD_KEYS = ("format", "version", "method", "notes", "landmarks", "joints", "confidence")


def fit_scan_arrays(raw_vertices: np.ndarray, faces: np.ndarray, body: BodyModel, units: str = "auto",
                    up: str = "auto", facing: str = "auto", landmarks: dict | None = None, progress=console_progress,
                    keypoints: str = "auto", name: str = "the scan"):
    """Automatic body fitting. Returns the FitResult (params in the scan's normalised frame:
    ``result.frame.apply(raw_vertices)``). ``keypoints``: "auto" (the detector when its model
    is found), "mediapipe" or "none" (``core.keypoints``). The scan's geometry is checked first
    (``core.scan_geometry``); a poor or failed fit of a scan that is upside down or lying down
    says so (``core.scan_orientation``), ``name`` naming the scan."""
    from ..core.fitting import FitError, fit_body
    from ..core.fitting.quality import POOR_SCORE_CM

    if keypoints == "mediapipe":
        from ..core.fitting.keypoints import INSTALL_HINT, detector_available

        if not detector_available():
            raise UsageError(f"--keypoints mediapipe: MediaPipe Pose's model files are not found: {INSTALL_HINT}")
    check_mesh(raw_vertices, faces, name)
    check_geometry(raw_vertices, faces, units, name)  # degenerate, stray vertices, flat pieces, a head only
    try:
        result = fit_body(raw_vertices, faces, body, units=units, up=up, facing=facing, landmarks=landmarks,
                          progress=progress, keypoints=keypoints)
    except FitError:
        frame = _frame_or_none(raw_vertices, units, up)
        problem = None if frame is None else orientation_problem(body, frame.apply(raw_vertices), faces, frame)
        if problem:
            raise ScanError(problem) from None
        raise
    if result.score > POOR_SCORE_CM:  # a poor fit: the scan may be upside down or lying (said instead)
        problem = orientation_problem(body, result.frame.apply(raw_vertices), faces, result.frame)
        if problem:
            raise ScanError(problem)
    for warning in result.warnings:
        progress(1.0, f"fit: {warning}")
    return result


def _frame_or_none(vertices: np.ndarray, units: str, up: str):
    try:
        return detect_frame(vertices, units, up)
    except ScanError:
        return None


def landmarks_record(fit, bones: dict[str, str]) -> dict:
    """The fit's detected landmarks for a JSON file, in the scan file's own coordinates:
    {"format": "shert-landmarks", "version", "method", "notes", "landmarks": {bone name: [x, y, z]},
    "joints": {bone: joint}, "confidence": {bone: 0..1}} (the landmarks dict is what --landmarks
    reads back)."""
    found = fit.details.get("landmarks", {})
    points = {bones[j]: fit.frame.invert(np.asarray(p, float)[None])[0].round(5).tolist()
              for j, p in found.get("points", {}).items() if j in bones}
    return {**LANDMARKS.header(), "method": found.get("method", "geometric"), "notes": found.get("notes", []),
            "landmarks": points,
            "joints": {bones[j]: j for j in found.get("points", {}) if j in bones},
            "confidence": {bones[j]: c for j, c in found.get("confidence", {}).items() if j in bones}}


def refit_scan_arrays(vertices: np.ndarray, faces: np.ndarray, body: BodyModel, start, landmarks: dict | None,
                      weights: dict | None = None, progress=console_progress):
    """Fit again from ``start`` (BodyParams) with the scan (S, 3) / (T, 3) in the parameters'
    own frame (metres, Z up: a fitted rig's local space) and ``landmarks`` {bone: (3,)} in it,
    weighted by ``weights`` {bone: weight} (``core.fitting.EDITED_WEIGHT`` for edited ones).
    Returns the FitResult (identity frame)."""
    from ..core.fitting import refit_body

    result = refit_body(vertices, faces, body, start, landmarks=landmarks, landmark_weights=weights,
                        progress=progress)
    for warning in result.warnings:
        progress(1.0, f"refit: {warning}")
    return result


def landmark_weights(points: dict, recorded: dict, confidence: dict, edited_weight: float,
                     tolerance: float = 1e-3) -> tuple[dict, list[str]]:
    """Weights of landmarks {bone: (3,)} for a refit, and the edited ones: a landmark more than
    ``tolerance`` (same units) away from where the fit recorded it (``recorded`` {bone: (3,)}),
    or not recorded at all (placed by hand), is edited and weighs ``edited_weight``; one left
    where it was keeps its detection ``confidence`` (default 1)."""
    weights, edited = {}, []
    for name, p in points.items():
        before = recorded.get(name)
        moved = before is None or float(np.linalg.norm(np.asarray(p, float) - np.asarray(before, float))) > tolerance
        if moved:
            edited.append(name)
        weights[name] = edited_weight if moved else float(confidence.get(name, 1.0))
    return weights, sorted(edited)
