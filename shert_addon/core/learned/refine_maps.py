"""Inputs of the refinement network (paper section 4), numpy + Embree only.

1. The complete registered mesh is Laplacian-smoothed on the sub-template topology: its
   displacement from the posed template (along the template normals) is smoothed, so the
   body itself does not shrink (:func:`smoothed_surface`). S_l, N_l: the smoothed surface
   and its vertex normals.
2. The TARGET (scan) is rendered by Embree ray casting from two orthographic cameras, front
   and back (:class:`OrthoView`, :func:`render_view`): depth, interpolated scan normals and,
   when the scan has vertex colours, colour.
3. Every vertex of S_l takes the pixel it projects to in each view (:func:`project_view`),
   but only if it is VISIBLE there: it faces the camera and the ray from the vertex (lifted
   1 mm along its normal) towards the camera hits no part of S_l; a vertex hidden behind an
   arm gets no feature from that view. Features per view: scan depth minus the vertex's
   depth along the view (units REFINE_SCALE), scan normal (3), colour (3).
4. Everything is averaged into the body's UV layout at the network resolution
   (``uvmaps.UVSampler``): :func:`refinement_input` gives the (29, R, R) network input.

The network predicts z (units REFINE_SCALE) per texel; refined S_r = S_l + N_l z.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..mesh_ops import laplacian_smooth, triangle_barycentrics, vertex_normals
from ..registration.targets import MeshTarget, nearest_along_normals
from .uvmaps import UVSampler

REFINE_SCALE = 0.01  # metres: z, the depth offsets and the ground truth are given in these units
MAX_OFFSET = 0.04  # metres: a scan pixel further than this (along the view) from a vertex is not that vertex's
N_VIEW_FEATURES = 8  # per view: visible share, depth offset, scan normal (3), colour (3)
N_REFINEMENT_INPUTS = 12 + 2 * N_VIEW_FEATURES + 1


@dataclass
class RefineContext:
    """What the refiner needs of the body, all in the scan's pose (metres, Z up): faces (M, 3),
    corner_uvs (M, 3, 2), adjacency (N, N) sparse, template (N, 3) the posed template,
    template_normals (N, 3), front (3,) unit horizontal direction the body faces."""

    faces: np.ndarray
    corner_uvs: np.ndarray
    adjacency: object
    template: np.ndarray
    template_normals: np.ndarray
    front: np.ndarray

    @property
    def n_vertices(self) -> int:
        return len(self.template)


class Refiner(Protocol):
    """What the pipeline's refinement stage calls (``refinement_net.LearnedRefiner``)."""

    name: str

    def refine(self, positions: np.ndarray, context: RefineContext, target: MeshTarget,
               colors: np.ndarray | None = None, iterations: int = 1) -> np.ndarray:
        """(N, 3) refined positions of the complete mesh ``positions`` (N, 3)."""
        ...


def facing_direction(template: np.ndarray, vertex_part: np.ndarray | None, part_labels) -> np.ndarray:
    """(3,) unit horizontal direction the body faces: from the head's centroid to the face's
    (labels "head", "face"), -Y when the labels are missing or the two coincide."""
    fallback = np.array([0.0, -1.0, 0.0])
    labels = list(part_labels or [])
    if vertex_part is None or "face" not in labels or "head" not in labels:
        return fallback
    face = vertex_part == labels.index("face")
    head = face | (vertex_part == labels.index("head"))
    if not face.any():
        return fallback
    v = template[face].mean(axis=0) - template[head].mean(axis=0)
    v[2] = 0.0
    n = np.linalg.norm(v)
    return v / n if n > 1e-4 else fallback


def smoothed_surface(context: RefineContext, positions: np.ndarray, iterations: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(S_l (N, 3), N_l (N, 3)): ``positions`` with their displacement from the posed template
    smoothed ``iterations`` times (``mesh_ops.laplacian_smooth``), and its vertex normals."""
    t, tn = context.template, context.template_normals
    d = np.einsum("ij,ij->i", np.asarray(positions, np.float64) - t, tn)
    s = t + laplacian_smooth(d, context.adjacency, iterations)[:, None] * tn
    return s, vertex_normals(s, context.faces)


@dataclass
class OrthoView:
    """An orthographic camera looking along ``direction`` (3,) (unit, into the scene), image
    axes ``right`` / ``up`` (3,); pixel (0, 0) is the top-left one, ``pixel`` metres wide;
    ``r0`` / ``u1``: the left / top image edges (m along right / up), ``s0``: the image
    plane's position along ``direction``; ``width`` x ``height`` pixels."""

    direction: np.ndarray
    right: np.ndarray
    up: np.ndarray
    r0: float
    u1: float
    s0: float
    pixel: float
    width: int
    height: int

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Origins (H W, 3) on the image plane (row-major) and the one direction (3,)."""
        cols = self.r0 + (np.arange(self.width) + 0.5) * self.pixel
        rows = self.u1 - (np.arange(self.height) + 0.5) * self.pixel
        o = (self.s0 * self.direction + cols[None, :, None] * self.right + rows[:, None, None] * self.up)
        return o.reshape(-1, 3), self.direction

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest pixel (col, row) int (K,) of (K, 3) points and their depth (K,) m from the plane."""
        col = np.floor((points @ self.right - self.r0) / self.pixel).astype(np.int64)
        row = np.floor((self.u1 - points @ self.up) / self.pixel).astype(np.int64)
        return col, row, points @ self.direction - self.s0


def make_views(points: np.ndarray, front: np.ndarray, pixel: float = 0.005, margin: float = 0.1
               ) -> tuple[OrthoView, OrthoView]:
    """Front and back orthographic views framing (K, 3) ``points`` (plus ``margin`` m): the
    front camera stands where the body faces (``front``) and looks back at it."""
    up = np.array([0.0, 0.0, 1.0])
    views = []
    for d in (-np.asarray(front, np.float64), np.asarray(front, np.float64)):
        d = d - up * (d @ up)
        d /= np.linalg.norm(d)
        right = np.cross(d, up)
        pr, pu, pd = points @ right, points @ up, points @ d
        r0, u1, s0 = pr.min() - margin, pu.max() + margin, pd.min() - margin
        w = int(np.ceil((pr.max() + margin - r0) / pixel))
        h = int(np.ceil((u1 - pu.min() + margin) / pixel))
        views.append(OrthoView(d, right, up, float(r0), float(u1), float(s0), float(pixel), w, h))
    return views[0], views[1]


@dataclass
class ViewImage:
    """One view of the target: depth (H, W) float32 m from the image plane (inf = no hit),
    normal (H, W, 3) float32 unit interpolated scan normals facing the camera (0 = no hit),
    color (H, W, 3) float32 0..1 or None (no colours)."""

    view: OrthoView
    depth: np.ndarray
    normal: np.ndarray
    color: np.ndarray | None


def render_view(target: MeshTarget, view: OrthoView, colors: np.ndarray | None = None,
                scan_normals: np.ndarray | None = None) -> ViewImage:
    """Ray-cast ``target`` (its Embree BVH) through every pixel of ``view``; ``colors`` (S, >=3)
    per target vertex (0..1) or None; ``scan_normals`` (S, 3) (default: its vertex normals)."""
    o, d = view.rays()
    t, face, _ = target.cast(o, np.broadcast_to(d, o.shape))
    hit = np.isfinite(t)
    h, w = view.height, view.width
    depth = np.where(hit, t, np.inf).astype(np.float32)
    normal = np.zeros((h * w, 3), np.float32)
    color = None if colors is None else np.zeros((h * w, 3), np.float32)
    if hit.any():
        v, f = target.vertices.astype(np.float64), target.faces[face[hit]]
        p = o[hit] + t[hit, None].astype(np.float64) * d
        bary = triangle_barycentrics(p, v[f])
        vn = vertex_normals(v, target.faces) if scan_normals is None else np.asarray(scan_normals, np.float64)
        n = np.einsum("kc,kcd->kd", bary, vn[f])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        n *= np.where(n @ d > 0, -1.0, 1.0)[:, None]  # towards the camera (an unoriented scan too)
        normal[hit] = n
        if colors is not None:
            c = np.asarray(colors, np.float64)[:, :3]
            color[hit] = np.einsum("kc,kcd->kd", bary, c[f])
    return ViewImage(view, depth.reshape(h, w), normal.reshape(h, w, 3),
                     None if color is None else color.reshape(h, w, 3))


def render_target(target: MeshTarget, context: RefineContext, colors: np.ndarray | None = None,
                  pixel: float = 0.005) -> tuple[ViewImage, ViewImage]:
    """Front and back renders of ``target`` framing the posed template (rendered once per target)."""
    return tuple(render_view(target, v, colors) for v in make_views(context.template, context.front, pixel))


def visible_in_view(view: OrthoView, points: np.ndarray, normals: np.ndarray, occluder: MeshTarget,
                    lift: float = 0.001) -> np.ndarray:
    """(K,) bool: points (K, 3) with unit normals (K, 3) that face the camera of ``view`` and
    whose ray towards the camera, from the point lifted ``lift`` m along its normal, hits
    nothing of ``occluder`` (the smoothed mesh): the z-buffer test as a ray test."""
    toward = -view.direction
    facing = normals @ toward > 0.02
    visible = np.zeros(len(points), bool)
    idx = np.flatnonzero(facing)
    if len(idx):
        o = points[idx] + lift * normals[idx]
        t, _, _ = occluder.cast(o, np.broadcast_to(toward, o.shape))
        visible[idx] = ~np.isfinite(t)
    return visible


def project_view(image: ViewImage, points: np.ndarray, normals: np.ndarray, occluder: MeshTarget
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex features (K, 7) float64 from one view (depth offset / REFINE_SCALE: positive
    where the scan lies deeper than the point, scan normal, colour; zero where invalid) and
    valid (K,) bool: visible (:func:`visible_in_view`), on a scan pixel, offset < MAX_OFFSET."""
    view = image.view
    col, row, depth = view.project(points)
    inside = (col >= 0) & (col < view.width) & (row >= 0) & (row < view.height)
    ci, ri = np.clip(col, 0, view.width - 1), np.clip(row, 0, view.height - 1)
    scan_depth = image.depth[ri, ci].astype(np.float64)
    offset = scan_depth - depth
    valid = inside & np.isfinite(scan_depth)
    valid &= np.abs(np.where(valid, offset, 0.0)) < MAX_OFFSET
    valid &= visible_in_view(view, points, normals, occluder)
    feat = np.zeros((len(points), 7))
    feat[:, 0] = np.where(valid, offset, 0.0) / REFINE_SCALE
    feat[:, 1:4] = image.normal[ri, ci]
    if image.color is not None:
        feat[:, 4:7] = image.color[ri, ci]
    feat[~valid] = 0.0
    return feat, valid


def refinement_input(sampler: UVSampler, context: RefineContext, smoothed: np.ndarray, smoothed_normals: np.ndarray,
                     images: tuple[ViewImage, ViewImage], occluder: MeshTarget | None = None) -> np.ndarray:
    """Network input (29, R, R) float32: smoothed positions (minus the template's bounding-box
    centre) and normals, posed template positions and normals (12), then per view (front,
    back): visible share 0..1, depth offset, scan normal (3), colour (3); last the UV coverage
    (1 inside an island). ``occluder``: the smoothed mesh's BVH (built when None)."""
    occluder = occluder or MeshTarget(smoothed, context.faces)
    t = context.template
    centre = 0.5 * (t.min(axis=0) + t.max(axis=0))
    geom, _ = sampler.to_uv(np.concatenate([smoothed - centre, smoothed_normals, t - centre,
                                            context.template_normals], axis=1))
    cov = sampler.coverage
    chans = [np.moveaxis(geom, -1, 0)]
    for image in images:
        feat, valid = project_view(image, smoothed, smoothed_normals, occluder)
        img, share = sampler.to_uv(feat, valid.astype(np.float64))
        vis = np.where(cov > 0, share / np.maximum(cov, 1e-6), 0.0)
        chans += [vis[None], np.moveaxis(img, -1, 0)]
    chans.append((cov > 0).astype(np.float32)[None])
    return np.concatenate(chans, axis=0).astype(np.float32)


def difference_mask(sampler: UVSampler) -> np.ndarray:
    """(R - 1, R - 1) float32: 1 where a texel and its right and lower neighbours are covered
    and lie in one UV island (finite differences there are derivatives of the surface)."""
    raster = sampler.coarse
    island = raster.islands(sampler.faces, sampler.corner_uvs)
    lab = np.where(raster.face_id >= 0, island[np.maximum(raster.face_id, 0)], -1)
    c, r, d = lab[:-1, :-1], lab[:-1, 1:], lab[1:, :-1]
    return ((c >= 0) & (c == r) & (c == d)).astype(np.float32)


def displacement_to(target: MeshTarget, points: np.ndarray, normals: np.ndarray, query_range: float = 0.05
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(z (K,) m signed along ``normals``, valid (K,) bool): the nearer hit of ``target`` along
    +/- each normal within ``query_range`` (the ground-truth displacement of a clean surface)."""
    hits = nearest_along_normals(target, points, normals, query_range)
    return hits.distance.astype(np.float64), hits.valid


def make_context(subtemplate, template_posed: np.ndarray) -> RefineContext:
    """The ``RefineContext`` of a sub-template (``core.subtemplate.SubTemplate``) posed as
    ``template_posed`` (N, 3)."""
    st = subtemplate
    t = np.asarray(template_posed, np.float64)
    return RefineContext(st.faces, st.corner_uvs, st.adjacency, t, vertex_normals(t, st.faces),
                         facing_direction(t, st.vertex_part, st.body.part_labels))
