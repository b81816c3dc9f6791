"""The dressed family: anny bodies in MakeHuman's artist-made CC0 suits, shoes, hats and hair
(``makehuman.py``), in the poses of performance captures (``capture_poses.py``), scanned
by the virtual scanner. Made to check the pipeline on clothes no generator of ours shaped.

Consecutive seeds cycle through the poses; the outfit, the shape, the pose's variation,
fists (half of the subjects) and the scan are drawn by seed.

Each garment is bound to the body through its ``.mhclo`` (evaluated on the subject's rest
body with the hm08 helper shells carried along), skinned with the body's own weights
(mapped through the binding), and posed with it. Body faces whose corners the garments'
``delete_verts`` all list are removed; body, suit, shoes and hair or hat become one mesh,
which is scanned (ring of depth cameras, TSDF: only the outer surface survives) at 10k-1M
triangles with 0.5-3 mm depth noise and a few cut-out holes. The scan keeps the body's frame (metres,
Z up, facing -Y); ``fit_bench.raw_transform`` adds yaw, tilt, units and up axis.

**Split.** Development and held-out sets differ in their subjects (seeds: ``SPLIT_SEEDS``)
and in their garments (``HELD_OUT``: 4 of 12 suits, including the only skirt, 1 of 3 shoe
meshes, 3 of 10 hair styles, one of the two hats). A seed's split decides both, so no
held-out garment is ever drawn for a development subject. The split is fixed here; change it
only with a new set of held-out seeds.

Ground truth: the body parameters, the garment-free posed body and its joints, the dressed
surface, and what the subject wears. Deterministic by seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..core.body import lbs
from ..core.body.base import BodyModel, Pose
from ..core.inputs.params import BodyParams
from .capture_poses import POSES, capture_pose
from .makehuman import Wardrobe, load_wardrobe
from .realistic import _cut_holes, fist_pose
from .subjects import Subject, posed_subdivided_body
from .synthetic import Scan, clean_mesh, virtual_scan, voxel_size_for_triangles

SPLIT_SEEDS = {"dev": (0, 100_000), "heldout": (100_000, 200_000)}  # [first, last) seed of each split
HELD_OUT = {
    "suit": ("female_elegantsuit01", "female_sportsuit01", "male_casualsuit01", "male_casualsuit05"),
    "shoes": ("shoes03",),  # shoes01/04 and shoes02/05/06 share their meshes: shoes03 is the third mesh
    "hair": ("bob02", "ponytail01", "short03"),
    "hat": ("fedora_cocked",),
}
SKIRTS = ("female_elegantsuit01",)
SCAN_SIZES = (10_000, 30_000, 100_000, 300_000, 1_000_000)  # triangles
SCAN_SIZE_P = (0.15, 0.25, 0.3, 0.2, 0.1)
PART_NAMES = ("skin", "suit", "shoes", "hair", "hat")


@dataclass
class DressedSubject(Subject):
    """A ``Subject`` (params, dressed surface gt_vertices / gt_faces, scan) plus the
    garment-free posed body ``body_vertices`` (N, 3) (the body model's own mesh), its
    ``joints`` (J, 3), ``outfit`` {kind: garment name}, ``pose`` (a ``POSES`` name), the
    ``split``, ``tags`` and the per-vertex part of the dressed surface (``PART_NAMES``)."""

    body_vertices: np.ndarray = None
    joints: np.ndarray = None
    outfit: dict = field(default_factory=dict)
    pose: str = ""
    split: str = "dev"
    tags: list[str] = field(default_factory=list)
    gt_parts: np.ndarray = None


def split_of(seed: int) -> str:
    for name, (lo, hi) in SPLIT_SEEDS.items():
        if lo <= seed < hi:
            return name
    raise ValueError(f"seed {seed} is in no split of the dressed family: {SPLIT_SEEDS}")


def garment_pool(wardrobe: Wardrobe, kind: str, split: str) -> list[str]:
    """The garments of one kind a split draws from (sorted names)."""
    held = set(HELD_OUT.get(kind, ()))
    names = wardrobe.names(kind)
    missing = held - set(names)
    if missing:
        raise ValueError(f"held-out {kind} not in the assets: {sorted(missing)}")
    return [n for n in names if (n in held) == (split == "heldout")]


def draw_outfit(wardrobe: Wardrobe, split: str, rng) -> dict:
    """{kind: name}: one suit, shoes (9 in 10), and hair (7 in 10) or a hat (2 in 10)."""
    outfit = {"suit": str(rng.choice(garment_pool(wardrobe, "suit", split)))}
    if rng.random() < 0.9:
        outfit["shoes"] = str(rng.choice(garment_pool(wardrobe, "shoes", split)))
    head = rng.random()
    if head < 0.7:
        outfit["hair"] = str(rng.choice(garment_pool(wardrobe, "hair", split)))
    elif head < 0.9:
        outfit["hat"] = str(rng.choice(garment_pool(wardrobe, "hat", split)))
    return outfit


def draw_shape(body: BodyModel, outfit: dict, rng) -> np.ndarray:
    """Random anny phenotypes of an adult; gender (anny: 0 male, 1 female) from the suit's name."""
    shape = np.clip(0.5 + rng.uniform(-0.35, 0.35, size=len(body.shape_names)), 0.0, 1.0)
    names = body.shape_names
    shape[names.index("age")] = rng.uniform(0.45, 0.9)
    suit = outfit["suit"]
    gender = (0.0, 0.35) if suit.startswith("male_") else (0.65, 1.0) if suit.startswith("female_") else (0.0, 1.0)
    shape[names.index("gender")] = rng.uniform(*gender)
    return shape


def garment_skinning(garment_weights: sp.csr_matrix, body: BodyModel) -> sp.csr_matrix:
    """(G, J) skinning weights of garment vertices from their map onto body vertices (G, N):
    negative binding weights dropped, rows renormalised, then the body's weights blended."""
    m = garment_weights.copy()
    m.data = np.maximum(m.data, 0.0)
    m = sp.diags(1.0 / np.maximum(np.asarray(m.sum(axis=1)).ravel(), 1e-12)) @ m
    return (m @ lbs.skin_matrix(body.skin_indices, body.skin_weights, body.n_bones)).tocsr()


def skin_with(weights: sp.csr_matrix, vertices: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """LBS of rest vertices (G, 3) with sparse weights (G, J) and skinning transforms (J, 4, 4)."""
    a = np.asarray(weights @ transforms[:, :3, :].reshape(len(transforms), 12)).reshape(-1, 3, 4)
    return np.einsum("gij,gj->gi", a[:, :, :3], vertices) + a[:, :, 3]


def dress(body: BodyModel, wardrobe: Wardrobe, params: BodyParams, outfit: dict):
    """The dressed surface of a posed body: (vertices (V, 3), faces (F, 3), parts (V,) into
    ``PART_NAMES``), the body subdivided once with the faces its garments hide removed."""
    sub, posed = posed_subdivided_body(body, params)
    rest = body.rest_vertices(params.shape)
    hm08 = wardrobe.carrier.evaluate(rest)
    _, skinning = lbs.forward_kinematics(body.rest_frames(params.shape), body.parents, params.pose.matrices(),
                                         params.pose.translation)
    hidden = np.zeros(len(hm08), bool)
    verts, faces, parts = [], [], []
    for kind, name in outfit.items():
        g = wardrobe.garments[name]
        hidden[g.binding.delete] = True
        gv = skin_with(garment_skinning(g.anny_weights, body), g.rest_vertices(hm08), skinning)
        verts.append(gv), faces.append(g.faces), parts.append(np.full(len(gv), PART_NAMES.index(kind)))
    body_hidden = hidden[wardrobe.carrier.anny_to_hm08][body.faces].all(axis=1)  # faces whose corners all hide
    keep = np.repeat(~body_hidden, 4)  # base face k is subdivided faces 4k .. 4k+3
    verts.insert(0, posed), faces.insert(0, sub.faces[keep]), parts.insert(0, np.zeros(len(posed), np.int64))
    offsets = np.cumsum([0] + [len(v) for v in verts[:-1]])
    return (np.concatenate(verts), np.concatenate([f + o for f, o in zip(faces, offsets)]),
            np.concatenate(parts))


def _part_colours(parts: np.ndarray, rng) -> np.ndarray:
    """(K, 3) float32 RGB of a random outfit palette (skin, suit, shoes, hair, hat) at ``parts``."""
    palette = np.array([rng.choice([[0.87, 0.68, 0.56], [0.62, 0.44, 0.32], [0.95, 0.8, 0.7], [0.4, 0.28, 0.2]]),
                        rng.uniform(0.1, 0.9, 3), rng.uniform(0.05, 0.3, 3),
                        rng.choice([[0.1, 0.07, 0.05], [0.45, 0.3, 0.15], [0.85, 0.75, 0.5]]), rng.uniform(0.1, 0.5, 3)])
    return palette[parts].astype(np.float32)


def make_dressed_subject(body: BodyModel, seed: int, scan_triangles: int | None = None,
                         wardrobe: Wardrobe | None = None) -> DressedSubject:
    """One subject of the dressed family (see the module docstring); its split is its seed's."""
    from scipy.spatial import cKDTree

    if body.name != "anny":
        raise ValueError("the dressed family dresses the anny body (MakeHuman garments bind to its mesh)")
    split = split_of(seed)
    wardrobe = wardrobe or load_wardrobe(body)
    rng = np.random.default_rng(seed + 515_151)
    outfit = draw_outfit(wardrobe, split, rng)
    shape = draw_shape(body, outfit, rng)
    pose_name = POSES[seed % len(POSES)]  # consecutive seeds go through every pose
    params = BodyParams(body.name, shape, Pose(capture_pose(body, shape, pose_name, rng), np.zeros(3)))
    tags = [pose_name] + [k for k in ("hair", "hat") if k in outfit] + ([] if "shoes" in outfit else ["barefoot"])
    if rng.random() < 0.5:
        params, tags = fist_pose(body, params), tags + ["fists"]
    if outfit["suit"] in SKIRTS:
        tags.append("skirt")
    gt, gt_faces, parts = dress(body, wardrobe, params, outfit)
    lift = rng.uniform(0.12, 0.35) if pose_name == "jump" else 0.0
    params.pose.translation = np.array([0.0, 0.0, lift - gt[:, 2].min()])  # on the floor (or above it)
    gt = gt + params.pose.translation
    posed = body.pose(params.shape, params.pose)
    drawn = rng.choice(SCAN_SIZES, p=SCAN_SIZE_P)  # drawn either way: the rest of the subject stays the same
    triangles = int(scan_triangles or drawn)
    voxel = voxel_size_for_triangles(posed.vertices, body.faces, triangles)
    scan = virtual_scan(gt, gt_faces, voxel_size=voxel, depth_noise_std=rng.uniform(0.0005, 0.003), seed=seed,
                        colors=False)
    scan = _cut_holes(scan, rng, int(rng.integers(0, 4))) if rng.random() < 0.8 else scan
    sv, sf = clean_mesh(scan.vertices, scan.faces, 1e-6 * voxel ** 2, 0.01)
    nearest = cKDTree(gt).query(sv)[1]
    scan = Scan(sv, sf, _part_colours(parts[nearest], rng), scan.voxel_size, scan.truncation, scan.cameras, seed)
    return DressedSubject(params, gt, gt_faces, scan, posed.vertices, posed.joints, outfit, pose_name, split,
                          tags, parts)
