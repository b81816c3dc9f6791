"""The embedded default body: anny (Apache-2.0 code, CC0 MakeHuman data), evaluated
from the compact export in ``assets/anny_body.npz`` (see ``assets/README.md``).

Shape parameters are anny's six phenotypes in [0, 1]: gender, age, muscle,
weight, height, proportions (0.5 each is the average adult).
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from ..inputs.formats import ANNY_BODY
from .base import BodyModel, BodyModelError

# <package>/assets (an installed extension) first, then the repository's top-level assets/
ASSET = next((p for p in (r / "assets" / "anny_body.npz" for r in Path(__file__).resolve().parents[2:4])
              if p.exists()), Path(__file__).resolve().parents[2] / "assets" / "anny_body.npz")
_ANCHORS = {"age": np.linspace(-1.0 / 3.0, 1.0, 5)}
#: The arrays of the asset this code reads (its format: ``formats.ANNY_BODY``).
ASSET_ARRAYS = ("template_vertices", "faces", "corner_uvs", "blendshapes", "skin_indices", "skin_weights", "bone_names",
                "bone_parents", "bone_heads", "bone_heads_blendshapes", "bone_orient", "bone_orient_blendshapes",
                "variation_mask", "phenotype_projection", "phenotype_labels", "variation_groups", "vertex_part",
                "part_labels")


def _interpolation_weights(value: float, anchors: np.ndarray) -> np.ndarray:
    """Piecewise-linear weights of ``value`` (clamped) on increasing ``anchors`` (n,)."""
    value = float(np.clip(value, anchors[0], anchors[-1]))
    i = int(np.clip(np.searchsorted(anchors, value, side="left"), 1, len(anchors) - 1))
    alpha = (value - anchors[i - 1]) / (anchors[i] - anchors[i - 1])
    w = np.zeros(len(anchors))
    w[i - 1], w[i] = 1.0 - alpha, alpha
    return w


class AnnyBody(BodyModel):
    name = "anny"
    uv_source = "anny asset"
    hip_bones = ("upperleg01.L", "upperleg01.R")

    def __init__(self, path: Path | str = ASSET):
        path = Path(path)
        if not path.exists():
            raise BodyModelError(f"embedded body asset missing: {path} (reinstall the add-on)")
        with np.load(path) as z:
            ANNY_BODY.check_npz(z, f"body asset {path.name}", BodyModelError)
            missing = [k for k in ASSET_ARRAYS if k not in z]
            if missing:
                raise BodyModelError(f"body asset {path.name} ({ANNY_BODY.name} version {ANNY_BODY.version}) "
                                     f"lacks {', '.join(missing)}: {ANNY_BODY.remedy}")
            self._read(z)

    def _read(self, z) -> None:
        """The model's arrays (``ASSET_ARRAYS``) from the asset's ``np.load``."""
        self.template = z["template_vertices"].astype(np.float64)
        self.faces = z["faces"].astype(np.int32)
        self.corner_uvs = z["corner_uvs"]
        n = len(self.template)
        self._blend = z["blendshapes"].reshape(len(z["blendshapes"]), n * 3)  # (K, N*3) float32
        self.skin_indices = z["skin_indices"].astype(np.int32)
        w = z["skin_weights"].astype(np.float32)
        self.skin_weights = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
        self.bone_names = [str(s) for s in z["bone_names"]]
        self.parents = z["bone_parents"].astype(np.int64)
        self._heads = z["bone_heads"].astype(np.float64)
        self._heads_blend = z["bone_heads_blendshapes"].astype(np.float64)
        self._orient = z["bone_orient"].astype(np.float64)
        self._orient_blend = z["bone_orient_blendshapes"].astype(np.float64)
        self._mask = z["variation_mask"].astype(np.float64)
        self._projection = z["phenotype_projection"].astype(np.float64)
        self.shape_names = [str(s) for s in z["phenotype_labels"]]
        self._variation_groups = [str(s) for s in z["variation_groups"]]
        self.vertex_part = z["vertex_part"]
        self.part_labels = [str(s) for s in z["part_labels"]]

    def default_shape(self) -> np.ndarray:
        return np.full(len(self.shape_names), 0.5)

    def shape_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Each phenotype's anchor range (what ``blendshape_coefficients`` clamps to)."""
        lo = np.array([_ANCHORS[n][0] if n in _ANCHORS else 0.0 for n in self.shape_names])
        hi = np.array([_ANCHORS[n][-1] if n in _ANCHORS else 1.0 for n in self.shape_names])
        return lo, hi

    def blendshape_coefficients(self, shape: np.ndarray) -> np.ndarray:
        """(K,) compact-basis coefficients for phenotypes (S,) in [0, 1]."""
        shape = np.asarray(shape, dtype=np.float64)
        if shape.shape != (len(self.shape_names),):
            raise BodyModelError(f"anny expects {len(self.shape_names)} shape values {self.shape_names}, got {shape.shape}")
        values = dict(zip(self.shape_names, shape))
        phens = []
        groups = list(dict.fromkeys(self._variation_groups))
        for group in groups:
            n = self._variation_groups.count(group)
            if group == "race":
                phens.append(np.full(n, 1.0 / n))
                continue
            anchors = _ANCHORS.get(group, np.linspace(0.0, 1.0, n))
            phens.append(_interpolation_weights(values.get(group, 0.5), anchors))
        phens = np.concatenate(phens)  # (26,) in variation order
        weights = np.prod(phens[None, :] * self._mask + (1.0 - self._mask), axis=1)  # (624,)
        return weights @ self._projection

    @lru_cache(maxsize=8)
    def _rest(self, key: tuple) -> tuple[np.ndarray, np.ndarray]:
        coeffs = self.blendshape_coefficients(np.asarray(key))
        verts = self.template + (coeffs.astype(np.float32) @ self._blend).reshape(-1, 3).astype(np.float64)
        heads = self._heads + np.einsum("k,kjd->jd", coeffs, self._heads_blend)
        m = self._orient + np.einsum("k,kjab->jab", coeffs, self._orient_blend)
        u, _, vt = np.linalg.svd(m)
        d = np.sign(np.linalg.det(u @ vt))
        u[:, :, 2] *= d[:, None]
        frames = np.tile(np.eye(4), (self.n_bones, 1, 1))
        frames[:, :3, :3] = u @ vt
        frames[:, :3, 3] = heads
        verts.setflags(write=False)
        frames.setflags(write=False)
        return verts, frames

    def rest_vertices(self, shape: np.ndarray) -> np.ndarray:
        return self._rest(tuple(np.asarray(shape, dtype=np.float64).round(12)))[0]

    def rest_frames(self, shape: np.ndarray) -> np.ndarray:
        return self._rest(tuple(np.asarray(shape, dtype=np.float64).round(12)))[1]
