"""Shape keys of results: the body model's own (SMPL-X expressions, anny's surface
phenotypes; ``core.shape_targets``) when a result is made, and SMPL-X's pose correctives
of the armature's current pose on request (Bake Pose Correctives)."""
from __future__ import annotations

import numpy as np

from ..blender import armature as arm
from ..blender.shape_keys import set_shape_keys
from ..core.body import BodyModel, Pose
from ..core.body.shape_targets import model_targets, on_topology, pose_corrective_target
from . import bodies
from .errors import UsageError


def add_model_keys(obj, body: BodyModel, shape) -> list[str]:
    """Give a result mesh (any level of detail of ``body``) the model's shape keys for
    shape (S,). Returns their names."""
    st = bodies.get_subtemplate(body)
    n = len(obj.data.vertices)
    keys = [(t.name, on_topology(st, t.offsets, n), t.slider_min, t.slider_max, t.value)
            for t in model_targets(body, np.asarray(shape, dtype=np.float64))]
    if keys:
        set_shape_keys(obj, keys)
    return [k[0] for k in keys]


def _registered_pose(obj, body: BodyModel) -> Pose | None:
    """The pose a result was registered in (its ``shert_params``), None for other meshes."""
    record = obj.get("shert_params")
    if record is None:
        return None
    rot = np.asarray(record["rotations"], dtype=np.float64).reshape(-1, 3)
    if rot.shape != (body.n_bones, 3):
        return None
    return Pose(rot, np.asarray(record["translation"], dtype=np.float64))


def bake_pose_correctives(obj) -> str:
    """Add (or replace) the key ``SMPL-X pose correctives`` at value 1 on an SMPL-X result
    (or a level of detail of one): SMPL-X's pose-corrective offsets of its armature's
    current pose, relative to the pose it was registered in. Returns a one-line summary."""
    rig = getattr(obj, "parent", None)
    if obj is None or obj.type != "MESH" or rig is None or "shert_body_model" not in rig:
        raise UsageError("make a SHERT result (bound to its body armature) active first")
    body = bodies.body_of_rig(rig)
    if body.name != "smplx":
        raise UsageError(f"only SMPL-X has pose-corrective blend shapes; this result's body is {body.name}")
    shape = bodies.rig_shape(rig, body)
    target = pose_corrective_target(body, shape, arm.get_pose(rig, body.bone_names), _registered_pose(obj, body))
    offsets = on_topology(bodies.get_subtemplate(body), target.offsets, len(obj.data.vertices))
    set_shape_keys(obj, [(target.name, offsets, target.slider_min, target.slider_max, target.value)])
    return f"baked {target.name} (largest offset {1000 * np.linalg.norm(offsets, axis=1).max():.1f} mm)"
