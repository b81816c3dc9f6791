"""A synthetic family that imitates real captures of clothed people, made to test the
fitter and the registration on what they were not tuned on (``subjects.make_subject`` is
the body model scanning itself with tight clothes and bare-skin heads and hands).

Each subject draws, by seed: a wider random pose, closed fists, hair, baggy sleeves and
trousers (extra offset shells with drape), a hood (an open shell around the head and
neck) or a knee-length skirt (a draped surface of revolution from the hips), a scan of
10k to 300k triangles with 0.5-3 mm depth noise and cut-out holes. The scan keeps the
body's frame; ``fit_bench.raw_transform`` adds any yaw, tilt, unit and up axis.
Deterministic by seed. Ground truth: the true body parameters and the garment tags.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core import mesh_ops
from ..core.body.base import BodyModel
from ..core.body.limbs import limb_mask, vertex_limbs
from ..core.inputs.params import BodyParams
from .subjects import Subject, _clothed_weight, posed_subdivided_body, random_params
from .synthetic import (Scan, clean_mesh, clothing_colors, clothing_displacement, virtual_scan,
                        voxel_size_for_triangles)

SCAN_SIZES = (10_000, 30_000, 100_000, 300_000)  # triangles
# finger curl of a fist (radians about each finger bone's local X; anny names)
FIST_CURL = {"1": 1.3, "2": 1.5, "3": 1.0}


@dataclass
class RealisticSubject(Subject):
    """A ``Subject`` plus what it wears: tags from fists, hair, baggy, hood, skirt."""

    tags: list[str] = field(default_factory=list)


def fist_pose(body: BodyModel, params: BodyParams, sides=(".L", ".R")) -> BodyParams:
    """``params`` with the fingers of the given hands curled into fists (anny rig)."""
    rot = params.pose.rotations.copy()
    for side in sides:
        for finger in range(2, 6):
            for seg, angle in FIST_CURL.items():
                name = f"finger{finger}-{seg}{side}"
                if name in body.bone_names:
                    rot[body.bone_index(name)] = [angle, 0.0, 0.0]
        for seg in ("2", "3"):  # the thumb folds less
            name = f"finger1-{seg}{side}"
            if name in body.bone_names:
                rot[body.bone_index(name)] = [0.6, 0.0, 0.0]
    pose = type(params.pose)(rot, params.pose.translation.copy())
    return BodyParams(params.body_model, params.shape.copy(), pose)


def _limb_weight(limbs: np.ndarray, names: list[str], words: tuple[str, ...], faces, n) -> np.ndarray:
    """(N,) smooth 0..1 weight of the vertices on limbs whose name contains any of ``words``."""
    on = limb_mask(limbs, names, words)
    return np.clip(mesh_ops.laplacian_smooth(on.astype(float), mesh_ops.vertex_adjacency(faces, n), 8), 0.0, 1.0)


def _revolution_shell(centre: np.ndarray, z_top: float, z_bottom: float, radius_at, n_rings: int = 40,
                      n_segments: int = 96, drape: float = 0.02, seed: int = 0):
    """An open surface of revolution (vertices (R*S, 3), faces CCW outward) around the
    vertical line through ``centre`` between ``z_top`` and ``z_bottom``; ``radius_at(z,
    theta)`` (R, S) gives the radius, plus sinusoidal drape folds growing downward."""
    rng = np.random.default_rng(seed)
    z = np.linspace(z_top, z_bottom, n_rings)
    th = np.linspace(0.0, 2 * np.pi, n_segments, endpoint=False)
    zz, tt = np.meshgrid(z, th, indexing="ij")
    depth = (z_top - zz) / max(z_top - z_bottom, 1e-9)
    folds = sum(rng.uniform(0.3, 1.0) * np.sin(k * tt + rng.uniform(0, 2 * np.pi)) for k in (5, 7, 9)) / 3
    r = radius_at(zz, tt) + drape * depth * folds
    v = np.stack([centre[0] + r * np.cos(tt), centre[1] + r * np.sin(tt), zz], -1).reshape(-1, 3)
    i = np.arange(n_rings - 1)[:, None] * n_segments
    j = np.arange(n_segments)[None]
    a, b = i + j, i + (j + 1) % n_segments
    c, d = a + n_segments, b + n_segments
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)])
    return v, faces


def _skirt(posed: np.ndarray, limbs: np.ndarray, names: list[str], rng, seed: int):
    """A knee-length skirt over the legs of a posed body (metres, Z up)."""
    legs = limb_mask(limbs, names, ("thigh", "shin"))
    thigh = limb_mask(limbs, names, ("thigh",))
    z_top = float(np.percentile(posed[thigh, 2], 97)) + 0.03
    z_bottom = float(np.percentile(posed[legs, 2], 35))
    centre = posed[thigh].mean(axis=0)
    pts = posed[legs | (np.abs(posed[:, 2] - z_top) < 0.04)]
    rel = pts[:, :2] - centre[:2]
    rad, ang = np.hypot(rel[:, 0], rel[:, 1]), np.arctan2(rel[:, 1], rel[:, 0]) % (2 * np.pi)
    n_bins = 48
    max_r = np.zeros(n_bins)
    np.maximum.at(max_r, (ang / (2 * np.pi) * n_bins).astype(int) % n_bins, rad)
    max_r = np.maximum(max_r, np.percentile(max_r, 60))  # the skirt spans both legs
    flare = rng.uniform(0.03, 0.12)

    def radius_at(zz, tt):
        base = np.interp(tt, np.linspace(0, 2 * np.pi, n_bins, endpoint=False), max_r, period=2 * np.pi)
        return base + 0.015 + flare * (z_top - zz) / max(z_top - z_bottom, 1e-9)

    return _revolution_shell(centre, z_top, z_bottom, radius_at, drape=rng.uniform(0.01, 0.03), seed=seed)


def _hood(posed: np.ndarray, faces: np.ndarray, limbs: np.ndarray, names: list[str], rng):
    """An open shell 3-5 cm around the head and neck, open at the face."""
    head = limbs == names.index("head")
    normals = mesh_ops.vertex_normals(posed, faces)
    centre = posed[head].mean(axis=0)
    forward = np.array([0.0, -1.0, 0.0])  # the body faces -Y in its own frame
    keep_v = head & ((posed - centre) @ forward < 0.02) | head & (normals[:, 2] > 0.5)
    sel = keep_v[faces].all(axis=1)
    shell = posed + rng.uniform(0.03, 0.05) * normals
    used = np.unique(faces[sel])
    remap = np.full(len(posed), -1)
    remap[used] = np.arange(len(used))
    return shell[used], remap[faces[sel]]


def _cut_holes(scan: Scan, rng, n_holes: int) -> Scan:
    """Delete the scan's faces inside ``n_holes`` random spheres of 4-10 cm radius."""
    v, f = scan.vertices, scan.faces
    centres = v[rng.integers(0, len(v), n_holes)]
    radii = rng.uniform(0.04, 0.10, n_holes)
    mid = v[f].mean(axis=1)
    inside = (np.linalg.norm(mid[:, None] - centres[None], axis=2) < radii).any(axis=1)
    used = np.zeros(len(v), bool)
    used[f[~inside].ravel()] = True
    remap = np.cumsum(used) - 1
    colors = None if scan.colors is None else scan.colors[used]
    v2, f2 = v[used], remap[f[~inside]]
    return Scan(v2, f2, colors, scan.voxel_size, scan.truncation, scan.cameras, scan.seed)


def make_realistic_subject(body: BodyModel, seed: int, scan_triangles: int | None = None) -> RealisticSubject:
    """One subject of the realistic family (see the module docstring)."""
    rng = np.random.default_rng(seed + 424_242)
    params = random_params(body, seed, pose_scale=rng.uniform(1.0, 1.6))
    tags = []
    if body.name == "anny" and rng.random() < 0.5:
        params, tags = fist_pose(body, params), ["fists"]
    sub, posed = posed_subdivided_body(body, params)
    body_limbs, names = vertex_limbs(body.bone_names, body.skin_indices, body.skin_weights)
    limbs = body_limbs[np.asarray(sub.interpolation.argmax(axis=1)).ravel()]  # a midpoint: an endpoint's limb
    n, faces = sub.n_vertices, sub.faces
    normals = mesh_ops.vertex_normals(posed, faces)
    d = clothing_displacement(posed, faces, seed=seed, amplitude=0.012) * _clothed_weight(body, sub)
    folds = 0.5 * (1 + np.sin(posed @ rng.normal(size=3) * 25.0))
    if rng.random() < 0.6:
        tags.append("baggy")
        words = ("arm", "thigh", "shin") if rng.random() < 0.7 else ("arm",)
        d += rng.uniform(0.02, 0.045) * _limb_weight(limbs, names, words, faces, n) * (0.6 + 0.4 * folds)
    if rng.random() < 0.7:
        tags.append("hair")
        head = limbs == names.index("head")
        back_top = head & ((normals[:, 2] > 0.2) | (normals[:, 1] > 0.3))
        w = np.clip(mesh_ops.laplacian_smooth(back_top.astype(float), mesh_ops.vertex_adjacency(faces, n), 6), 0.0, 1.0)
        d += rng.uniform(0.015, 0.04) * w
    gt_v, gt_f = [posed + d[:, None] * normals], [faces]
    garment = rng.random()
    if garment < 0.3:
        tags.append("skirt")
        sv, sf = _skirt(posed, limbs, names, rng, seed)
        gt_v.append(sv), gt_f.append(sf)
    elif garment < 0.55:
        tags.append("hood")
        hv, hf = _hood(posed, faces, limbs, names, rng)
        gt_v.append(hv), gt_f.append(hf)
    offsets = np.cumsum([0] + [len(v) for v in gt_v[:-1]])
    gt = np.concatenate(gt_v)
    gt_faces = np.concatenate([f + o for f, o in zip(gt_f, offsets)])
    triangles = scan_triangles or int(rng.choice(SCAN_SIZES))
    voxel = voxel_size_for_triangles(gt_v[0], faces, triangles)
    scan = virtual_scan(gt, gt_faces, voxel_size=voxel, depth_noise_std=rng.uniform(0.0005, 0.003), seed=seed)
    scan = _cut_holes(scan, rng, int(rng.integers(1, 5)))
    sv, sf = clean_mesh(scan.vertices, scan.faces, 1e-6 * voxel ** 2, 0.01)
    colors = clothing_colors(sv, (gt[:, 2].min(), gt[:, 2].max()), seed)
    scan = Scan(sv, sf, colors, scan.voxel_size, scan.truncation, scan.cameras, scan.seed)
    return RealisticSubject(params, gt, gt_faces, scan, tags)
