"""Shape keys a registered result can carry, as vertex offsets in the body's rest space
(metres, Z up), computed on the body model's base mesh and carried to a result's
(subdivided) topology by the sub-template's interpolation.

- SMPL-X: the model file's expression components (one key per component, coefficient = key
  value, -2..2 on the slider), and on request the pose correctives of one pose.
- anny: the phenotypes that change the surface but barely the skeleton, ``muscle`` and
  ``weight`` (towards 0 and towards 1). Moving gender, age, height or proportions moves the
  joints as much as the skin (centimetres to decimetres), and a shape key cannot move bones:
  the skin would leave the rig, so those are left out (README: "Shape keys").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import BodyModel, Pose

ANNY_SURFACE_PHENOTYPES = ("muscle", "weight")
EXPRESSION_RANGE = (-2.0, 2.0)  # slider range of an expression key (PCA coefficients, about 2 std either way)
POSE_CORRECTIVES_KEY = "SMPL-X pose correctives"


@dataclass
class ShapeTarget:
    """One shape key: name, base-mesh offsets (N0, 3) metres, slider range, initial value."""

    name: str
    offsets: np.ndarray
    slider_min: float = 0.0
    slider_max: float = 1.0
    value: float = 0.0


def model_targets(body: BodyModel, shape: np.ndarray) -> list[ShapeTarget]:
    """The shape keys that make sense for a result of ``body`` with shape (S,): SMPL-X's
    expressions, anny's surface phenotypes (ends of their range that differ from ``shape``)."""
    if body.name == "smplx":
        lo, hi = EXPRESSION_RANGE
        return [ShapeTarget(f"expression {k:02d}", off, lo, hi) for k, off in enumerate(body.expression_offsets())]
    if body.name != "anny":
        return []
    shape = np.asarray(shape, dtype=np.float64)
    rest = body.rest_vertices(shape)
    targets = []
    for name in ANNY_SURFACE_PHENOTYPES:
        i = body.shape_names.index(name)
        for end, label in ((0.0, "min"), (1.0, "max")):
            if abs(shape[i] - end) < 1e-6:
                continue
            moved = shape.copy()
            moved[i] = end
            targets.append(ShapeTarget(f"{name} {label}", body.rest_vertices(moved) - rest))
    return targets


def pose_corrective_target(body: BodyModel, shape: np.ndarray, pose: Pose, registered_pose: Pose | None = None
                           ) -> ShapeTarget:
    """SMPL-X's pose correctives for ``pose`` as one key (value 1). A result's rest surface was
    unposed from a scan in ``registered_pose`` (None: the zero pose, e.g. a body mesh), so it
    holds that pose's correctives already: the key adds corr(pose) - corr(registered_pose),
    which is zero when the armature is still in the registration pose."""
    if not hasattr(body, "pose_corrective_offsets"):
        raise ValueError(f"the {body.name} body has no pose-corrective blend shapes (only SMPL-X has)")
    offsets = body.pose_corrective_offsets(shape, pose)
    if registered_pose is not None:
        offsets = offsets - body.pose_corrective_offsets(shape, registered_pose)
    return ShapeTarget(POSE_CORRECTIVES_KEY, offsets, 0.0, 1.0, 1.0)


def level_vertex_counts(subtemplate) -> tuple[int, ...]:
    """Vertex counts of the base mesh and each subdivision level (each a prefix of the next)."""
    n0 = subtemplate.body.n_vertices
    f = np.asarray(subtemplate.body.faces, dtype=np.int64)
    a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
    n_edges = np.unique(np.minimum(a, b) * n0 + np.maximum(a, b)).size  # one int key per edge: 10x faster than rows
    counts = [n0, n0 + n_edges]
    return tuple(counts[: subtemplate.subdivision.levels] + [subtemplate.n_vertices])


def on_topology(subtemplate, offsets: np.ndarray, n_vertices: int) -> np.ndarray:
    """Base-mesh offsets (N0, 3) carried to a mesh of ``n_vertices``: the base mesh, or the
    once or twice subdivided one (a prefix of the sub-template's vertices)."""
    counts = level_vertex_counts(subtemplate)
    if n_vertices not in counts:
        raise ValueError(f"a mesh of {n_vertices} vertices is not the {subtemplate.body.name} body at any "
                         f"subdivision level ({', '.join(map(str, counts))})")
    if n_vertices == counts[0]:
        return np.asarray(offsets, dtype=np.float64)
    return subtemplate.subdivision.apply(np.asarray(offsets, dtype=np.float64))[:n_vertices]
