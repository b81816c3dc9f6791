"""Loose garments that hide the body: detection of a skirt or dress on an upright scan.

A skirt shows in horizontal cross-sections between the knees and the hips as one outline
whose convex hull is larger than the waist's, where trousers (even baggy) give one
outline per leg, each smaller than it. Detection works on surface samples of a scan in metres,
Z up (the fitter's frame and the registration's). What follows from it is a setting
(``RegistrationSettings.garment``): "garment" (the default) fits and registers the legs under
it from the body model and keeps the skirt as a garment mesh on the rig (``garment_mesh``);
"template" the legs alone (the skirt is dropped); "follow" samples the garment like any
surface (the paper's behaviour: legs balloon into the skirt).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull

from ..body.limbs import limb_mask, vertex_limbs

CELL_M = 0.01  # cross-section raster
SLICE_M = 0.02  # slice spacing (each slice takes points within half of it)
BAND = (0.26, 0.42)  # searched heights (fractions of the height above the lowest point): below the
# crotch, where legs always make separate outlines unless they touch
WAIST = (0.56, 0.64)
NEIGHBOUR_SLICES = 2  # a band slice is the union of the outlines this many slices either side
DETECT = "detect"  # a caller's "not looked for yet" (None is "looked for: none")
AREA_RATIO = 1.5  # a skirt slice's hull area > this x the waist's (seen: skirts 3-5x, hips 1.1-1.4x)
# a tight (pencil) skirt, 0.9-2.2x the waist (the held-out dressed skirt; one thigh 0.15-0.75x, baggy
# trousers 0.5-0.85x below their crotch, which is at 0.39-0.48 of the height; the skirt's hem at 0.34-0.35): docs/benchmarks.md issue 23 item 6
TIGHT_RATIO, TIGHT_JUMP, TIGHT_SLICES, TIGHT_HEM_MAX = 0.8, 2.5, 3, 0.37
THIGH_UPRIGHT = 0.7  # ... kept only on a body whose thighs are within ~45 deg of vertical (a crouch's are not)
# ... and not where a slice above its hem still shows two leg loops (baggy trousers fused below the crotch: one
# outline, but two enclosed holes of similar size, one per leg; a tight skirt's ring encloses one): cells, share
LEG_LOOP_CELLS, LEG_LOOP_BALANCE = 40, 0.5


@dataclass
class SkirtBand:
    """A detected skirt: heights z_bottom (the hem) .. z_top (metres), and per slice the
    filled outline on a raster (slices (K, H, W) bool, slice k at ``z0 + k * SLICE_M``,
    cell (i, j) at ``origin + (i, j) * CELL_M``) to tell garment samples from a hand."""

    z_bottom: float
    z_top: float
    z0: float
    origin: np.ndarray
    slices: np.ndarray
    tight: bool = False  # found by the tight-skirt rule (``_tight_hem``): checked against the fitted legs

    def contains(self, points: np.ndarray, margin_cells: int = 2) -> np.ndarray:
        """(P,) bool: points (P, 3) on or inside the garment (within ``margin_cells``)."""
        p = np.asarray(points, np.float64)
        k = np.rint((p[:, 2] - self.z0) / SLICE_M).astype(np.int64)
        ij = np.rint((p[:, :2] - self.origin) / CELL_M).astype(np.int64)
        in_plane = np.zeros((3, 3, 3), bool)
        in_plane[1] = ndimage.generate_binary_structure(2, 1)  # grow within each slice only
        grown = ndimage.binary_dilation(self.slices, in_plane, iterations=margin_cells) if margin_cells \
            else self.slices
        ok = (k >= 0) & (k < len(self.slices)) & (ij >= 0).all(1) & (ij[:, 0] < self.slices.shape[1]) & \
            (ij[:, 1] < self.slices.shape[2]) & (p[:, 2] >= self.z_bottom - SLICE_M) & (p[:, 2] <= self.z_top)
        out = np.zeros(len(p), bool)
        out[ok] = grown[k[ok], ij[ok, 0], ij[ok, 1]]
        return out


def _filled_outline(points_2d: np.ndarray, origin: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the convex hull of the largest connected outline of a slice's points
    (robust to gaps: a ring with a hole still spans its hull; two separate legs do not)."""
    grid = np.zeros(shape, bool)
    ij = np.rint((points_2d - origin) / CELL_M).astype(np.int64)
    ok = (ij >= 0).all(1) & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1])
    grid[ij[ok, 0], ij[ok, 1]] = True
    grid = ndimage.binary_closing(grid, iterations=1, border_value=0)
    labels, n = ndimage.label(grid, structure=np.ones((3, 3), bool))
    out = np.zeros(shape, bool)
    if n == 0:
        return out
    sizes = np.bincount(labels.ravel())[1:]
    cells = np.argwhere(labels == (1 + int(np.argmax(sizes))))
    if len(cells) < 4 or np.linalg.matrix_rank(cells - cells.mean(0)) < 2:
        out[cells[:, 0], cells[:, 1]] = True
        return out
    lo, hi = cells.min(0), cells.max(0) + 1
    box = np.stack(np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij"), -1).reshape(-1, 2)
    inside = _in_convex_polygon(box, cells[ConvexHull(cells).vertices])
    out[box[inside, 0], box[inside, 1]] = True
    return out


def _in_convex_polygon(points: np.ndarray, hull: np.ndarray) -> np.ndarray:
    """(P,) bool: integer points (P, 2) inside or on the convex polygon ``hull`` (H, 2) int,
    vertices in order (either direction). Exact integer cross products: the cells that a
    Delaunay triangulation of the hull's ``find_simplex`` took (boundary included), without
    its per-call setup (0.1-140 ms per slice here against 0.1 ms)."""
    p = np.asarray(points, np.int64)
    a = np.asarray(hull, np.int64)
    b = np.roll(a, -1, axis=0)
    side = (b[:, 0] - a[:, 0])[None] * (p[:, 1, None] - a[None, :, 1]) \
        - (b[:, 1] - a[:, 1])[None] * (p[:, 0, None] - a[None, :, 0])  # (P, H)
    return (side >= 0).all(axis=1) | (side <= 0).all(axis=1)


def detect_skirt(vertices: np.ndarray, faces: np.ndarray, n_points: int = 40_000, seed: int = 0
                 ) -> SkirtBand | None:
    """A skirt or dress on an upright person's scan (vertices (S, 3) metres, Z up; faces
    (T, 3)), or None.

    Samples the scan densely between 20 % and 70 % of its height, slices it every 2 cm
    between 26 % and 42 %; a slice is "skirt" when the hull of its largest outline exceeds
    1.5x the waist's (median of 5 slices at 56-64 %). At least half of them (and 3) make a
    skirt, whose band runs from the lowest skirt slice (the hem) up to the hips; so does a
    tight skirt's one outline from a hem below 37 % (``_tight_hem``)."""
    from ..metrics.measures import sample_surface

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    if len(f) < 100:
        return None
    z_min, height = float(v[:, 2].min()), float(np.ptp(v[:, 2]))
    if height < 1.0:  # a partial or a child's scan: not judged
        return None
    mid = v[:, 2][f].mean(axis=1)
    band = f[(mid > z_min + 0.2 * height) & (mid < z_min + 0.7 * height)]
    if len(band) < 100:
        return None
    p, _ = sample_surface(v, band, n_points, seed)
    origin = p[:, :2].min(axis=0) - 3 * CELL_M
    shape = tuple(np.ceil((p[:, :2].max(axis=0) - origin) / CELL_M).astype(int) + 4)

    def outline(z: float) -> np.ndarray:
        sel = np.abs(p[:, 2] - z) <= SLICE_M / 2
        return _filled_outline(p[sel, :2], origin, shape)

    waist = float(np.median([outline(z_min + f * height).sum() for f in np.linspace(*WAIST, 5)]))
    if waist == 0:
        return None
    zs = np.arange(z_min + BAND[0] * height, z_min + BAND[1] * height, SLICE_M)
    outlines = [outline(z) for z in zs]
    ratio = np.array([o.sum() for o in outlines]) / waist
    skirt = ratio > AREA_RATIO
    if skirt.sum() >= max(3, 0.5 * len(skirt)):
        a = int(np.argmax(skirt))  # the lowest skirt slice: the hem
    else:
        a = _tight_hem(ratio, zs, z_min + TIGHT_HEM_MAX * height)
        if a is None or any(_two_leg_loops(p[np.abs(p[:, 2] - z) <= SLICE_M / 2, :2], origin, shape)
                            for z in zs[a + 1:]):
            return None
    tight = not skirt.sum() >= max(3, 0.5 * len(skirt))
    z_top = z_min + BAND[1] * height + 0.06  # the garment joins the body at the hips
    top = int(np.ceil((z_top - zs[a]) / SLICE_M)) + 1
    stack = [outlines[k] if k < len(outlines) else outline(zs[a] + (k - a) * SLICE_M) for k in range(a, a + top)]
    # each slice with its neighbours within 4 cm: a slice whose largest outline is only part of
    # a wide skirt (a panel apart) does not cut the band into strips
    slices = ndimage.maximum_filter1d(np.stack(stack).astype(np.uint8), size=2 * NEIGHBOUR_SLICES + 1, axis=0) > 0
    return SkirtBand(float(zs[a]), float(z_top), float(zs[a]), origin, slices, tight)


def _two_leg_loops(points_2d: np.ndarray, origin: np.ndarray, shape: tuple[int, int]) -> bool:
    """A slice's points (P, 2) enclose two holes of similar size (``LEG_LOOP_CELLS`` cells or
    more, the smaller at least ``LEG_LOOP_BALANCE`` x the larger): two legs, even where their
    outlines touch (baggy trousers), where a skirt's one ring encloses one hole."""
    grid = np.zeros(shape, bool)
    ij = np.rint((points_2d - origin) / CELL_M).astype(np.int64)
    ok = (ij >= 0).all(1) & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1])
    grid[ij[ok, 0], ij[ok, 1]] = True
    grid = ndimage.binary_closing(grid, iterations=1, border_value=0)
    background, _ = ndimage.label(~grid)  # 4-connected: a hole is closed by a diagonal wall
    sizes = np.bincount(background.ravel())
    outside = np.unique(np.concatenate([background[0], background[-1], background[:, 0], background[:, -1]]))
    sizes[outside] = 0
    sizes[0] = 0  # the outline itself
    holes = np.sort(sizes[sizes >= LEG_LOOP_CELLS])[::-1]
    return len(holes) >= 2 and holes[1] >= LEG_LOOP_BALANCE * holes[0]


def _tight_hem(ratio: np.ndarray, zs: np.ndarray, z_max: float) -> int | None:
    """The hem slice of a tight (pencil) skirt, or None: one outline of at least
    ``TIGHT_RATIO`` x the waist's from a hem no higher than ``z_max`` up to the top of the
    band (at least ``TIGHT_SLICES``), its median ``TIGHT_JUMP`` x the legs' 4 cm below the
    hem (trousers stay two outlines up to the crotch; baggy ones widen gradually)."""
    low = np.flatnonzero(ratio <= TIGHT_RATIO)
    a = int(low[-1]) + 1 if len(low) else 0
    if a < 2 or len(ratio) - a < TIGHT_SLICES or zs[a] > z_max:
        return None
    return a if np.median(ratio[a:]) > TIGHT_JUMP * ratio[a - 2] else None


_THIGH_BONES = {"anny": (("upperleg01.L", "lowerleg01.L"), ("upperleg01.R", "lowerleg01.R")),
                "smplx": (("left_hip", "left_knee"), ("right_hip", "right_knee"))}


def upright_thighs(body, params, min_cos: float = THIGH_UPRIGHT) -> bool:
    """Both thighs of the body posed by ``params`` within ~45 deg of vertical (hip above
    knee): a standing or walking person, not a crouch, whose horizontal thighs make one
    outline low down like a tight skirt (seen: a crouching man in trousers)."""
    pairs = _THIGH_BONES.get(body.name)
    if pairs is None or any(b not in body.bone_names for pair in pairs for b in pair):
        return True
    joints = body.pose(params.shape, params.pose).joints
    for hip, knee in pairs:
        d = joints[body.bone_index(hip)] - joints[body.bone_index(knee)]
        if d[2] < min_cos * np.linalg.norm(d):
            return False
    return True


def legs_under(band, subtemplate: SubTemplate, params: BodyParams) -> np.ndarray | None:
    """(N,) bool: the sub-template vertices a detected skirt or dress (``garments.SkirtBand``)
    hides, legs and hips inside its outline (arms and hands beside it stay sampled), or None."""
    st = subtemplate
    posed = st.pose(params.shape, params.pose).vertices
    limbs, names = vertex_limbs(st.body.bone_names, st.skin_indices, st.skin_weights)
    arms = limb_mask(limbs, names, ("arm", "hand"))
    hidden = ~arms & band.contains(posed, margin_cells=4)
    return hidden if hidden.any() else None


class SkirtPolicy:
    """What a detected skirt or dress (``band``; None: none) does to a registration: the
    sub-template's legs and hips inside it are not sampled (``legs_under``) but taken from the
    body model, and SNS casts onto the scan without the garment's faces (built once)."""

    def __init__(self, band, scan_vertices: np.ndarray, scan_faces: np.ndarray, oriented: bool = True):
        self.band, self.vertices, self.faces, self.oriented = band, scan_vertices, scan_faces, oriented
        self._without = None

    def sample(self, registrar, target, params, progress=None, complete: bool = True):
        """``registrar.register`` of ``params`` onto ``target``, the garment's legs left out
        (``complete`` False: ``registrar.sample``, the pass before its completion)."""
        from .targets import MeshTarget

        exclude = None if self.band is None else legs_under(self.band, registrar.subtemplate, params)
        if exclude is None:
            r = registrar.sample(target, params, progress)
        else:
            if self._without is None:
                on_garment = self.band.contains(self.vertices[self.faces].mean(axis=1), margin_cells=2)
                self._without = MeshTarget(self.vertices, self.faces[~on_garment], oriented=self.oriented)
            r = registrar.sample(self._without, params, progress, exclude)
            r.garment = "skirt"
        return r.completed(progress) if complete else r
