"""Sanity checks on a user's scan: size, units and up axis.

``normalize_scan`` returns the scan in metres, Z up, and says what it assumed.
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


def normalize_scan(vertices: np.ndarray, faces: np.ndarray, units: str = "auto", up: str = "auto"
                   ) -> tuple[np.ndarray, ScanFrame]:
    """Validate and convert a scan to metres, Z up. Returns (vertices (N, 3) float64, frame)."""
    check_mesh(vertices, faces)
    frame = detect_frame(vertices, units, up)
    return frame.apply(vertices), frame


__all__ = ["ScanError", "ScanFrame", "check_mesh", "detect_frame", "normalize_scan"]
