"""Automatic body fitting as a service (needs torch: a clear error without it)."""
from __future__ import annotations

import numpy as np

from ..core.body import BodyModel
from .errors import UsageError
from .progress import console_progress


def fit_scan_arrays(raw_vertices: np.ndarray, faces: np.ndarray, body: BodyModel, units: str = "auto",
                    up: str = "auto", facing: str = "auto", landmarks: dict | None = None, progress=console_progress):
    """Automatic body fitting (needs torch). Returns the FitResult (params in the scan's
    normalised frame: ``result.frame.apply(raw_vertices)``)."""
    try:
        from ..core.fitting import fit_body
    except ImportError as exc:
        raise UsageError(f"automatic body fitting needs PyTorch ({exc}): install torch==2.13.0 (see the README) "
                         "or pass --body-params") from None
    result = fit_body(raw_vertices, faces, body, units=units, up=up, facing=facing, landmarks=landmarks,
                      progress=progress)
    for warning in result.warnings:
        progress(1.0, f"fit: {warning}")
    return result
