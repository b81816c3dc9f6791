"""A scan as the registration sees it: arrays in metres, Z up, in the body's frame, with
its colour source and one ray-casting structure built on first use and then shared
(SNS, texture lookup)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .scan_checks import ScanFrame
from .targets import MeshTarget


@dataclass
class ScanData:
    """vertices (S, 3) metres, Z up; faces (T, 3) int; colors (S, 4) sRGB or None;
    texture_image (H, W, 4) sRGB (row 0 = top) and texture_uvs (T, 3, 2), or None;
    frame: how the file's coordinates were brought here."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    frame: ScanFrame = field(default_factory=ScanFrame)
    texture_image: np.ndarray | None = None
    texture_uvs: np.ndarray | None = None
    _target: MeshTarget | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def from_arrays(cls, data: dict, frame: ScanFrame | None = None) -> "ScanData":
        """From the adapter's dict (``vertices``, ``faces``, ``vertex_colors``,
        ``texture_image``, ``texture_uvs``)."""
        return cls(np.asarray(data["vertices"], np.float64), np.asarray(data["faces"]), data.get("vertex_colors"),
                   frame or ScanFrame(), data.get("texture_image"), data.get("texture_uvs"))

    @property
    def target(self) -> MeshTarget:
        """The scan's Embree BVH, built once."""
        if self._target is None:
            self._target = MeshTarget(self.vertices, self.faces)
        return self._target

    def colour_source(self) -> str:
        """"image" (a texture image with UVs), "vertex_colors" (not all white: an all-white
        attribute is taken for an importer's placeholder) or "none"."""
        if self.texture_image is not None and self.texture_uvs is not None:
            return "image"
        colors = self.colors
        if colors is not None and len(colors) and not np.all(np.asarray(colors)[:, :3] >= 0.999):
            return "vertex_colors"
        return "none"
