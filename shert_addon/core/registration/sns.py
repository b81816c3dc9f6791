"""Semantic- and normal-based sampling (SNS), SHERT section 2.

Every sub-template vertex p (unit normal n) is moved along its normal onto the
target: the sampled surface is always ``P + d * NP`` with a scalar displacement
``d`` (metres, positive outward), never tangential motion.  Triangles whose
sampled shape differs too much from the template (normal flip, area growth,
slivers) are culled in posed and in canonical ("star") space, then small
edge-connected components are removed.  Vertices left without a kept triangle
are holes, to be filled later by UV-space completion.

Pure numpy / scipy / embreex; never imports bpy.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..mesh_ops import (face_components, face_geometry_columns, face_pairs, pair_cosines, shard_mask,
                        vertex_adjacency, vertex_mask_from_faces)
from .targets import Target, nearest_along_normals

_F32 = np.float32


# --------------------------------------------------------------------------- sampling

def sample_along_normals(target: Target, P: np.ndarray, NP: np.ndarray, query_range: float,
                         normal_agreement: Optional[float] = 0.0,
                         cast_mask: Optional[np.ndarray] = None):
    """Move each vertex along its normal to the nearest acceptable target hit
    (``targets.nearest_along_normals``; by default hits must face the template normal's way).

    P, NP (N, 3) template vertices and unit normals; query_range metres.
    Returns positions (N, 3) = P + d * NP, d (N,) float32 metres (0 where
    invalid), valid (N,) bool.
    """
    hits = nearest_along_normals(target, P, NP, query_range, normal_agreement, cast_mask)
    return displace(P, NP, hits.distance), hits.distance, hits.valid


def displace(V: np.ndarray, N: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(N, 3) float32 V + d[:, None] * N."""
    return (np.asarray(V, _F32) + d.astype(_F32)[:, None] * np.asarray(N, _F32))


# --------------------------------------------------------------------------- culling

_tri_geometry = face_geometry_columns


def _norm3(x, y, z):
    return np.sqrt(x * x + y * y + z * z)


def _transpose_faces(faces: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(faces, dtype=np.int32).T)


@dataclass
class FaceGeometry:
    """Per-face template quantities for culling, float32 (M,) arrays.

    unit_normal: tuple of the 3 normal components; area2: twice the area
    (m^2); edge_ratio: longest / shortest edge (inf for a zero edge);
    longest_sq: squared longest edge (m^2).
    """
    unit_normal: tuple
    area2: np.ndarray
    edge_ratio: np.ndarray
    longest_sq: np.ndarray
    _threshold: tuple | None = field(default=None, repr=False, compare=False)  # edge_threshold_sq's memo

    @classmethod
    def of(cls, V: np.ndarray, faces_t: np.ndarray) -> "FaceGeometry":
        """Geometry of V (N, 3) with transposed faces (3, M)."""
        n, sq = _tri_geometry(V, faces_t)
        area2 = _norm3(*n)
        inv = 1.0 / np.maximum(area2, _F32(1e-30))
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.sqrt(np.maximum(np.maximum(*sq[:2]), sq[2])
                            / np.minimum(np.minimum(*sq[:2]), sq[2]))
        ratio[~np.isfinite(ratio)] = np.inf
        return cls(tuple(c * inv for c in n), area2, ratio.astype(_F32), np.maximum(np.maximum(*sq[:2]), sq[2]))

    def edge_threshold_sq(self, t_edge: float, relative: bool, tolerance: float):
        """Squared admissible sampled edge ratio: scalar, or (M,) if relative (memoised for the
        last arguments: the star template's serves every scan)."""
        if not relative:
            return _F32(t_edge * t_edge)
        key = (float(t_edge), float(tolerance))
        if self._threshold is None or self._threshold[0] != key:
            thr = np.maximum(_F32(t_edge), np.minimum(self.edge_ratio, 1e6) * _F32(tolerance))
            self._threshold = (key, thr * thr)
        return self._threshold[1]


def _cull_with(geom: FaceGeometry, sampled_geometry, t_angle: float, t_area: float, edge_thr_sq) -> np.ndarray:
    """(M,) keep mask of the sampled faces' geometry (``_tri_geometry`` of the sampled
    vertices) against precomputed template geometry.

    Invalid vertices must be NaN in sampled: every comparison with NaN is
    False, so their faces are culled without a separate gather.
    """
    (nx, ny, nz), (a, b, c) = sampled_geometry
    area2 = _norm3(nx, ny, nz)
    ux, uy, uz = geom.unit_normal
    cos_area = nx * ux + ny * uy + nz * uz             # = area2 * cos(angle)
    keep = area2 > _F32(1e-7) * geom.area2 + _F32(1e-30)  # not degenerate
    keep &= cos_area >= _F32(np.cos(t_angle)) * area2  # angle <= t_angle
    keep &= area2 <= _F32(t_area) * geom.area2         # area ratio <= t_area
    longest = np.maximum(np.maximum(a, b), c)
    shortest = np.minimum(np.minimum(a, b), c)
    keep &= longest <= edge_thr_sq * shortest          # zero edge -> culled
    return keep


def _nan_invalid(V: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(N, 3) float32 copy of V with NaN rows where not valid."""
    out = np.array(V, dtype=_F32)
    out[~valid] = np.nan
    return out


def cull_faces(template_vertices: np.ndarray, sampled_vertices: np.ndarray, faces: np.ndarray,
               valid: np.ndarray, t_angle: float = 2.0, t_area: float = 3.0, t_edge: float = 3.0,
               edge_ratio_relative: bool = True, edge_ratio_tolerance: float = 2.0) -> np.ndarray:
    """(M,) bool keep mask of the SNS triangle culling.

    template_vertices, sampled_vertices (N, 3) share faces (M, 3); valid (N,).
    A face is culled if a vertex is invalid, the angle between sampled and
    template normals > t_angle (radians), area(sampled)/area(template) >
    t_area, the sampled triangle is degenerate (zero area or zero edge), or
    its longest/shortest edge ratio exceeds the edge threshold.

    Edge threshold: the paper uses the absolute t_edge, which always culls
    template slivers (ratio > t_edge already before sampling, common in body
    templates around the ears, fingers and mouth) and makes permanent holes
    there.  With edge_ratio_relative (default) the threshold is
    max(t_edge, edge_ratio_tolerance * template ratio): identical to the paper
    for well-shaped triangles (ratio <= t_edge / tolerance = 1.5 by default)
    while a sliver is culled only if sampling stretched its ratio by more than
    edge_ratio_tolerance.
    """
    ft = _transpose_faces(faces)
    geom = FaceGeometry.of(template_vertices, ft)
    thr = geom.edge_threshold_sq(t_edge, edge_ratio_relative, edge_ratio_tolerance)
    sampled = _nan_invalid(sampled_vertices, np.asarray(valid, bool))
    return _cull_with(geom, _tri_geometry(sampled, ft), t_angle, t_area, thr)


# --------------------------------------------------------------------------- components

class FaceAdjacency:
    """Edge adjacency of faces, built once per topology.

    ``pairs`` (P, 2): faces sharing an edge (non-manifold edges: chained; ``mesh_ops.face_pairs``,
    or given when the caller has them). ``labels`` links
    the kept faces of each pair in a graph whose rows are the pairs sorted by their first
    face, so the sparse matrix is made from the arrays without a sort per call.
    """

    def __init__(self, faces: np.ndarray, face_edges: Optional[np.ndarray] = None, pairs: Optional[np.ndarray] = None):
        m = len(faces)
        self.n_faces = m
        self.pairs = face_pairs(faces, face_edges) if pairs is None else np.asarray(pairs)
        order = np.lexsort((self.pairs[:, 1], self.pairs[:, 0]))
        self._first = np.ascontiguousarray(self.pairs[order, 0], dtype=np.int32)
        self._second = np.ascontiguousarray(self.pairs[order, 1], dtype=np.int32)

    def labels(self, keep: np.ndarray) -> np.ndarray:
        """(M,) component labels of kept faces (dropped faces: singletons)."""
        link = keep[self._first] & keep[self._second]
        first, second = self._first[link], self._second[link]
        indptr = np.zeros(self.n_faces + 1, np.int32)
        np.cumsum(np.bincount(first, minlength=self.n_faces), out=indptr[1:])
        g = sp.csr_matrix((np.ones(len(second), np.int8), second, indptr), shape=(self.n_faces,) * 2)
        return connected_components(g, directed=True, connection="weak")[1]


def remove_small_components(faces: np.ndarray, keep: np.ndarray, min_faces: int = 500,
                            adjacency: Optional[FaceAdjacency] = None) -> np.ndarray:
    """(M,) keep without edge-connected components (among kept faces) of fewer
    than min_faces faces.  adjacency: optional precomputed FaceAdjacency."""
    keep = np.asarray(keep, bool)
    if adjacency is None:
        kept = np.flatnonzero(keep)
        labels = np.full(len(keep), -1)
        if kept.size:
            labels[kept] = face_components(np.asarray(faces)[kept])
    else:
        labels = np.where(keep, adjacency.labels(keep), -1)
    sizes = np.bincount(labels[keep], minlength=1) if keep.any() else np.zeros(1, int)
    out = keep.copy()
    out[keep] = sizes[labels[keep]] >= min_faces
    return out


# --------------------------------------------------------------------------- pipeline

@dataclass
class SNSSettings:
    """SNS parameters.

    query_range_rel: ray range as a fraction of body height (paper: 0.1 scene
    units for a ~1.7 m body); query_range: absolute metres, overrides it.
    Height (if not given to run_sns) = extent of the posed template along
    up_axis (2 = Blender z-up).  t_angle radians; t_area, t_edge ratios;
    t_connect minimum component size (faces); normal_agreement: min cos between
    hit and template normals (None = off); edge_ratio_relative /
    edge_ratio_tolerance: see cull_faces; cull_canonical: repeat culling in
    star space; t_stretch: also make holes of shards (``mesh_ops.distorted_face_mask``:
    the longest edge stretched more than t_stretch x the template face's, or a fold
    against a neighbour; posed space): every vertex of a shard face is invalid (None = off).
    shard_holes: which vertices of a shard face become holes: "rings" every one (each fold a
    hole two rings wide), "outliers" only the one whose displacement is farthest from its
    sampled neighbours' mean (the shard face and that vertex's ring are dropped), and every
    other vertex of the face whose own such deviation is at least shard_outlier_ratio x it.
    """
    query_range_rel: float = 0.1 / 1.7
    query_range: Optional[float] = None
    up_axis: int = 2
    t_angle: float = 2.0
    t_area: float = 3.0
    t_edge: float = 3.0
    t_connect: int = 500
    normal_agreement: Optional[float] = 0.0
    edge_ratio_relative: bool = True
    edge_ratio_tolerance: float = 2.0
    cull_canonical: bool = True
    t_stretch: Optional[float] = 3.0
    shard_holes: str = "rings"
    shard_outlier_ratio: float = 1.0

    def range_for(self, P: np.ndarray, height: Optional[float] = None) -> float:
        """Ray range in metres for posed vertices P (N, 3)."""
        if self.query_range is not None:
            return float(self.query_range)
        if height is None:
            z = np.asarray(P)[:, self.up_axis]
            height = float(z.max() - z.min())
        return float(self.query_range_rel * height)


class SNSTemplate:
    """Everything SNS needs that depends only on the template, built once.

    faces (M, 3); star vertices / unit normals (N, 3); optional posed vertices
    / unit normals (N, 3) (set_posed to change them per scan); optional
    face_edges (M, 3) from mesh_ops.unique_edges to skip recomputing them, or the
    ``adjacency`` (FaceAdjacency of these faces) itself.  Holds the face adjacency and
    per-face geometry (FaceGeometry) in both spaces.
    """

    def __init__(self, faces, star_vertices, star_normals, posed_vertices=None, posed_normals=None,
                 face_edges=None, adjacency: Optional["FaceAdjacency"] = None):
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)
        self.faces_t = _transpose_faces(self.faces)
        self.n_vertices = len(star_vertices)
        self.star_vertices = np.asarray(star_vertices, _F32)
        self.star_normals = np.asarray(star_normals, _F32)
        self.star_geom = FaceGeometry.of(self.star_vertices, self.faces_t)
        self.adjacency = adjacency if adjacency is not None else FaceAdjacency(self.faces, face_edges)
        self.posed_vertices = self.posed_normals = self.posed_geom = None
        if posed_vertices is not None:
            self.set_posed(posed_vertices, posed_normals)

    def vertex_adjacency(self):
        """(N, N) sparse 0/1 vertex adjacency, built on first use."""
        if getattr(self, "_vertex_adjacency", None) is None:
            self._vertex_adjacency = vertex_adjacency(self.faces, self.n_vertices)
        return self._vertex_adjacency

    def set_posed(self, posed_vertices, posed_normals) -> None:
        """Replace the posed template (N, 3) and its unit normals (N, 3)."""
        self.posed_vertices = np.asarray(posed_vertices, _F32)
        self.posed_normals = np.asarray(posed_normals, _F32)
        self.posed_geom = FaceGeometry.of(self.posed_vertices, self.faces_t)
        self.posed_pair_cos = pair_cosines(self.posed_geom.unit_normal, self.adjacency.pairs)


@dataclass
class SNSResult:
    """positions (N, 3) posed sampled vertices (template position at holes);
    displacement (N,) metres along the template normal (0 at holes);
    face_keep (M,); vertex_valid (N,) (in a kept face); hole_mask (N,) =
    ~vertex_valid; query_range metres; timings seconds per stage."""
    positions: np.ndarray
    displacement: np.ndarray
    face_keep: np.ndarray
    vertex_valid: np.ndarray
    hole_mask: np.ndarray
    query_range: float
    timings: dict = field(default_factory=dict)
    culled_by_size: float = 0.0  # share of the faces left by culling that ``t_connect`` dropped
    hit: Optional[np.ndarray] = None  # (N,) bool rays that hit the target before any culling


def run_sns(target: Target, posed_vertices=None, posed_normals=None, star_vertices=None,
            star_normals=None, faces=None, settings: Optional[SNSSettings] = None, *,
            cast_mask: Optional[np.ndarray] = None, height: Optional[float] = None,
            template: Optional[SNSTemplate] = None) -> SNSResult:
    """Full SNS: sample -> cull posed -> cull star (S + d NS) -> drop small
    components -> vertex validity.

    Pass the arrays, or a prebuilt ``template`` (reused across scans; posed
    arrays given here replace its posed copy unless they are the same objects).
    """
    s = settings or SNSSettings()
    tm = {}
    clock = time.perf_counter()

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        tm[name] = now - clock
        clock = now

    tpl = _resolve_template(template, posed_vertices, posed_normals, star_vertices,
                            star_normals, faces)
    lap("template")
    P, NP, F = tpl.posed_vertices, tpl.posed_normals, tpl.faces
    r = s.range_for(P, height)
    _, d, valid = sample_along_normals(target, P, NP, r, s.normal_agreement, cast_mask)
    lap("sample")
    nan_d = np.where(valid, d, np.nan).astype(_F32)  # NaN culls faces of invalid vertices
    star_keep = None
    if s.cull_canonical:
        # the star-space cull runs beside the posed one (numpy releases the GIL in its loops): it does
        # not need the shard test, since every face with a shard vertex is dropped anyway below
        star_keep = _CULL_THREAD.submit(_cull_star, tpl, nan_d, s)  # nan_d is not written after this
    thr = tpl.posed_geom.edge_threshold_sq(s.t_edge, s.edge_ratio_relative, s.edge_ratio_tolerance)
    sampled = _tri_geometry(displace(P, NP, nan_d), tpl.faces_t)
    keep = _cull_with(tpl.posed_geom, sampled, s.t_angle, s.t_area, thr)
    lap("cull_posed")
    if s.t_stretch is not None:  # shards: their vertices become holes, so completion redoes them
        with np.errstate(invalid="ignore"):
            shard = shard_mask(tpl.posed_geom.longest_sq, tpl.posed_pair_cos, sampled[0], sampled[1],
                               tpl.adjacency.pairs, s.t_stretch)
        if s.shard_holes == "outliers":
            shard_vertices = shard_outlier_vertices(tpl, shard, nan_d, s.shard_outlier_ratio)
        else:
            shard_vertices = vertex_mask_from_faces(F, shard, len(P))
        ft = tpl.faces_t
        keep &= ~(shard_vertices[ft[0]] | shard_vertices[ft[1]] | shard_vertices[ft[2]])
    lap("cull_distortion")
    if star_keep is not None:
        keep &= star_keep.result()
    lap("cull_star")  # what is left of it after the posed cull
    before = int(keep.sum())
    keep = remove_small_components(F, keep, s.t_connect, tpl.adjacency)
    culled_by_size = 1.0 - int(keep.sum()) / max(before, 1)
    lap("components")
    vv = vertex_mask_from_faces(F, keep, len(P))
    d = np.where(vv, d, 0).astype(_F32)
    pos = displace(P, NP, d)
    lap("finalize")
    tm["total"] = sum(tm.values())
    return SNSResult(pos, d, keep, vv, ~vv, r, tm, culled_by_size, valid)


def shard_outlier_vertices(tpl: "SNSTemplate", shard: np.ndarray, nan_d: np.ndarray,
                           ratio: float = 1.0) -> np.ndarray:
    """(N,) bool: of each shard face (``shard`` (M,) bool), the vertex whose displacement
    ``nan_d`` (N,) metres (NaN = not sampled) is farthest from the mean of its sampled
    neighbours' (a vertex with none counts as farthest), and the face's others that are at
    least ``ratio`` x as far."""
    adj = tpl.vertex_adjacency()
    ok = np.isfinite(nan_d)
    d0 = np.where(ok, nan_d, 0.0).astype(np.float64)
    count = adj @ ok.astype(np.float64)
    mean = (adj @ d0) / np.maximum(count, 1.0)
    dev = np.where(ok & (count > 0), np.abs(d0 - mean), np.inf)
    corners = tpl.faces[shard]  # (K, 3)
    dev_c = dev[corners]
    top = dev_c.max(axis=1, keepdims=True)
    with np.errstate(invalid="ignore"):
        pick = (dev_c >= ratio * top) | np.isinf(dev_c) & np.isinf(top)
    pick[np.arange(len(corners)), np.argmax(dev_c, axis=1)] = True
    out = np.zeros(tpl.n_vertices, bool)
    out[corners[pick]] = True
    return out


_CULL_THREAD = ThreadPoolExecutor(1, thread_name_prefix="shert-sns-cull")


def _cull_star(tpl: SNSTemplate, nan_d: np.ndarray, s: SNSSettings) -> np.ndarray:
    """(M,) keep mask of the culling in star space: the star template displaced by ``nan_d``."""
    thr = tpl.star_geom.edge_threshold_sq(s.t_edge, s.edge_ratio_relative, s.edge_ratio_tolerance)
    star = displace(tpl.star_vertices, tpl.star_normals, nan_d)
    return _cull_with(tpl.star_geom, _tri_geometry(star, tpl.faces_t), s.t_angle, s.t_area, thr)


def _resolve_template(template, P, NP, S, NS, F) -> SNSTemplate:
    """Reuse or build the SNSTemplate for run_sns."""
    if template is None:
        if any(x is None for x in (P, NP, S, NS, F)):
            raise ValueError("run_sns needs the template arrays or a prebuilt template")
        return SNSTemplate(F, S, NS, P, NP)
    if P is not None and P is not template.posed_vertices:
        template.set_posed(P, NP)
    if template.posed_vertices is None:
        raise ValueError("template has no posed vertices")
    return template
