"""Synthetic subjects with known ground truth: a shaped, posed, clothed body and
its virtual scan (see ``synthetic.virtual_scan``). Used by the demo, the tests,
the benchmarks and (later) network training. Deterministic by seed."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.body.base import BodyModel, Pose
from ..core.mesh_ops import laplacian_smooth, vertex_adjacency, vertex_normals
from ..core.inputs.params import BodyParams
from ..core.registration.subdivision import subdivide
from .synthetic import Scan, clothing_displacement, virtual_scan, voxel_size_for_triangles
from ..core.body import lbs

# bones moved by random poses (anny names; SMPL-X names map below), with max angles in radians
POSE_BONES = {
    "anny": {"upperarm01.L": 0.35, "upperarm01.R": 0.35, "lowerarm01.L": 0.4, "lowerarm01.R": 0.4,
             "upperleg01.L": 0.2, "upperleg01.R": 0.2, "lowerleg01.L": 0.25, "lowerleg01.R": 0.25,
             "spine01": 0.12, "neck01": 0.2, "head": 0.2},
    "smplx": {"left_shoulder": 0.35, "right_shoulder": 0.35, "left_elbow": 0.4, "right_elbow": 0.4,
              "left_hip": 0.2, "right_hip": 0.2, "left_knee": 0.25, "right_knee": 0.25,
              "spine1": 0.12, "neck": 0.2, "head": 0.2},
}


@dataclass
class Subject:
    """params: the true body parameters; gt_vertices / gt_faces: the clothed ground-truth
    surface (metres, Z up); scan: its virtual scan (own topology, holes, noise)."""

    params: BodyParams
    gt_vertices: np.ndarray
    gt_faces: np.ndarray
    scan: Scan


def random_params(body: BodyModel, seed: int, pose_scale: float = 1.0) -> BodyParams:
    """A plausible random shape and a moderate random pose (feet near z=0)."""
    rng = np.random.default_rng(seed)
    if body.name == "anny":
        shape = np.clip(0.5 + rng.uniform(-0.35, 0.35, size=len(body.shape_names)), 0.0, 1.0)
        age = body.shape_names.index("age") if "age" in body.shape_names else None
        if age is not None:
            shape[age] = rng.uniform(0.45, 0.9)  # adults
    else:
        shape = rng.normal(scale=0.8, size=len(body.shape_names))
    rot = np.zeros((body.n_bones, 3))
    frames = body.rest_frames(shape)
    for name, limit in POSE_BONES.get(body.name, {}).items():
        if name in body.bone_names:
            j = body.bone_index(name)
            world = rng.uniform(-limit, limit, size=3) * pose_scale
            rot[j] = frames[j, :3, :3].T @ world
    pose = Pose(rot, np.zeros(3))
    verts = body.pose(shape, pose).vertices
    pose.translation = np.array([0.0, 0.0, -verts[:, 2].min()])  # stand on the floor
    return BodyParams(body.name, shape, pose)


SKIN_PARTS = ("head", "face", "hand.L", "hand.R")  # bare skin: no clothing displacement


def _clothed_weight(body: BodyModel, sub) -> np.ndarray:
    """(N,) 0 on bare skin (head, hands), 1 on clothes, smoothed over a few rings."""
    from ..core.registration.subtemplate import _subdivide_parts

    part = _subdivide_parts(sub, body.vertex_part)
    skin = np.isin(part, [body.part_labels.index(p) for p in SKIN_PARTS if p in body.part_labels])
    w = laplacian_smooth((~skin).astype(np.float64), vertex_adjacency(sub.faces, sub.n_vertices), 6)
    return np.where(skin, 0.0, w)


def posed_subdivided_body(body: BodyModel, params: BodyParams):
    """The body mesh subdivided once (``Subdivision``) and posed by ``params``: (sub, vertices (N', 3))."""
    from ..core.registration.subdivision import subdivide_skin_weights

    sub = subdivide(body.faces, body.n_vertices, None, 1)
    rest = sub.apply(body.rest_vertices(params.shape))
    frames = body.rest_frames(params.shape)
    _, skinning = lbs.forward_kinematics(frames, body.parents, params.pose.matrices(), params.pose.translation)
    si, sw = subdivide_skin_weights(sub, body.skin_indices, body.skin_weights, body.n_bones)
    return sub, lbs.skin_vertices(rest, si, sw, skinning)


def make_subject(body: BodyModel, seed: int = 0, scan_triangles: int = 150_000, clothing: float = 0.012,
                 noise_std: float = 0.001, params: BodyParams | None = None) -> Subject:
    """Build a clothed posed body (the body mesh subdivided once) and scan it."""
    params = params or random_params(body, seed)
    sub, posed = posed_subdivided_body(body, params)
    d = clothing_displacement(posed, sub.faces, seed=seed, amplitude=clothing) * _clothed_weight(body, sub)
    gt = posed + d[:, None] * vertex_normals(posed, sub.faces)
    voxel = voxel_size_for_triangles(gt, sub.faces, scan_triangles)
    scan = virtual_scan(gt, sub.faces, voxel_size=voxel, depth_noise_std=noise_std, seed=seed)
    return Subject(params, gt, sub.faces, scan)
