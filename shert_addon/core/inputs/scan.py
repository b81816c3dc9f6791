"""A scan as the registration sees it: arrays in metres, Z up, in the body's frame, with
its colour source and one ray-casting structure built on first use and then shared
(SNS, texture lookup)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .scan_checks import ScanFrame, orient_faces
from ..registration.targets import MeshTarget


@dataclass
class ScanData:
    """vertices (S, 3) metres, Z up; faces (T, 3) int; colors (S, 4) sRGB or None;
    texture_image (H, W, 4) sRGB (row 0 = top) and texture_uvs (T, 3, 2), or None;
    frame: how the file's coordinates were brought here; oriented: whether the face winding
    is consistent (else normals are compared unoriented); repairs: what was fixed on the way in;
    excluded_faces: how many faces an exclusion mask left out (``core.scan_mask``)."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    frame: ScanFrame = field(default_factory=ScanFrame)
    texture_image: np.ndarray | None = None
    texture_uvs: np.ndarray | None = None
    oriented: bool = True
    repairs: list[str] = field(default_factory=list)
    excluded_faces: int = 0  # faces an exclusion mask left out on the way in (core.scan_mask)
    _target: MeshTarget | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def from_arrays(cls, data: dict, frame: ScanFrame | None = None, orient: bool = True) -> "ScanData":
        """From the adapter's dict (``vertices``, ``faces``, ``vertex_colors``,
        ``texture_image``, ``texture_uvs``; ``notes``: what was done to it on the way, e.g.
        faces left out by an exclusion mask, kept in ``repairs``). ``orient``: make the face winding consistent and
        outward first (``scan_checks.orient_faces``; texture corners follow their faces)."""
        vertices, faces = np.asarray(data["vertices"], np.float64), np.asarray(data["faces"])
        uvs = data.get("texture_uvs")
        oriented, repairs = True, []
        if orient:
            faces, flipped, oriented, repairs = orient_faces(vertices, faces)
            if uvs is not None and flipped.any():
                uvs = np.array(uvs)
                uvs[flipped] = uvs[flipped][:, ::-1]
        repairs = list(data.get("notes", [])) + repairs  # e.g. faces left out by an exclusion mask
        return cls(vertices, faces, data.get("vertex_colors"), frame or ScanFrame(), data.get("texture_image"), uvs,
                   oriented, repairs, int(data.get("excluded_faces", 0)))

    @property
    def target(self) -> MeshTarget:
        """The scan's Embree BVH, built once."""
        if self._target is None:
            self._target = MeshTarget(self.vertices, self.faces, oriented=self.oriented)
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
