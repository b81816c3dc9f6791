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
from dataclasses import dataclass, field
from typing import Callable, Optional, Union

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .mesh_ops import face_components, unique_edges, vertex_mask_from_faces

_F32 = np.float32


# --------------------------------------------------------------------------- targets

class MeshTarget:
    """Triangle-mesh target with one Embree BVH, built (and committed) once.

    vertices (V, 3) metres, faces (T, 3) int.  ``oriented`` says whether face
    winding is consistent (CCW seen from outside); if False, normal agreement
    tests use |cos|.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, oriented: bool = True):
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh

        t0 = time.perf_counter()
        self.vertices = np.ascontiguousarray(vertices, dtype=_F32)
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)
        self.oriented = oriented
        self._scene = rtcs.EmbreeScene()
        self._mesh = TriangleMesh(self._scene, self.vertices, self.faces)
        # Embree commits lazily on the first query: force it so build time is honest.
        self._scene.run(np.zeros((1, 3), _F32), np.array([[0, 0, 1]], _F32),
                        dists=np.zeros(1, _F32), output=1)
        self.build_time = time.perf_counter() - t0

    def cast(self, origins: np.ndarray, dirs: np.ndarray,
             max_dist: Optional[Union[float, np.ndarray]] = None):
        """Nearest hits of K rays in one batched call.

        origins, dirs (K, 3) (dirs unit); max_dist scalar or (K,) limits the
        search (much faster for misses).  Returns t (K,) float32 (inf on miss),
        face (K,) int32 (-1 on miss), unit geometric hit normal (K, 3) float32
        (outward for CCW faces, zero on miss).
        """
        o = np.ascontiguousarray(origins, dtype=_F32)
        d = np.ascontiguousarray(dirs, dtype=_F32)
        kw = {}
        if max_dist is not None:
            kw["dists"] = np.array(np.broadcast_to(
                np.asarray(max_dist, _F32), (len(o),)))
        res = self._scene.run(o, d, output=1, **kw)
        face = res["primID"]
        hit = face >= 0
        t = np.where(hit, res["tfar"], np.inf).astype(_F32, copy=False)
        ng = res["Ng"]
        ng /= np.maximum(np.sqrt(np.einsum("ij,ij->i", ng, ng)), 1e-30)[:, None]
        return t, face, ng

    def cast_pair(self, points: np.ndarray, normals: np.ndarray, query_range: float):
        """First hit along +n and -n of each point, within query_range.

        Returns t (2, N) unsigned distances (inf = none; row 0: +n, row 1: -n)
        and unit hit normals (2, N, 3).
        """
        n = len(points)
        o = np.concatenate([points, points]).astype(_F32, copy=False)
        nf = np.asarray(normals, dtype=_F32)
        d = np.concatenate([nf, -nf])
        t, _, ng = self.cast(o, d, max_dist=query_range)
        return t.reshape(2, n), ng.reshape(2, n, 3)


class SDFGrid:
    """Signed distance sampled on a regular grid, trilinearly interpolated.

    values (X, Y, Z) (negative inside, each size >= 2), origin (3,) = position
    of values[0,0,0], spacing float (metres).  Queries outside the grid are
    clamped to its border.
    """

    def __init__(self, values: np.ndarray, origin, spacing: float):
        self.values = np.ascontiguousarray(values, dtype=_F32)
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        self.spacing = float(spacing)
        self._flat = self.values.ravel()
        self._shape = np.array(self.values.shape)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(K,) interpolated SDF at points (K, 3)."""
        g = (np.asarray(points, np.float64) - self.origin) / self.spacing
        g = np.clip(g, 0.0, self._shape - 1.0)
        i0 = np.minimum(np.floor(g).astype(np.int64), self._shape - 2)
        f = (g - i0).astype(_F32)
        stride_x, stride_y = self._shape[1] * self._shape[2], self._shape[2]
        base = i0[:, 0] * stride_x + i0[:, 1] * stride_y + i0[:, 2]
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        out = np.zeros(len(g), _F32)
        for dx in (0, 1):
            wx = fx if dx else 1 - fx
            for dy in (0, 1):
                wxy = wx * (fy if dy else 1 - fy)
                for dz in (0, 1):
                    w = wxy * (fz if dz else 1 - fz)
                    out += w * self._flat[base + dx * stride_x + dy * stride_y + dz]
        return out


class ImplicitTarget:
    """Implicit target: constant-step ray marching of a signed distance.

    sdf: callable f(points (K, 3)) -> (K,) signed distance (negative inside) or
    an SDFGrid.  step (metres): marching step; None -> grid spacing for an
    SDFGrid, else query_range / 50.  chunk: max points evaluated per batch.
    """

    oriented = True

    def __init__(self, sdf: Union[Callable, SDFGrid], step: Optional[float] = None,
                 chunk: int = 2_000_000):
        self.sdf = sdf
        self.step = step
        self.chunk = int(chunk)

    def _step(self, query_range: float) -> float:
        if self.step is not None:
            return float(self.step)
        if isinstance(self.sdf, SDFGrid):
            return self.sdf.spacing
        return query_range / 50.0

    def _march(self, points, normals, ts):
        """SDF values (N, S) at points + ts[None, :, None] * normals, chunked."""
        n, s = len(points), len(ts)
        out = np.empty((n, s), _F32)
        rows = max(1, self.chunk // s)
        for a in range(0, n, rows):
            b = min(n, a + rows)
            q = points[a:b, None, :] + ts[None, :, None] * normals[a:b, None, :]
            out[a:b] = np.asarray(self.sdf(q.reshape(-1, 3)), _F32).reshape(b - a, s)
        return out

    def _gradient(self, x: np.ndarray, h: float) -> np.ndarray:
        """(K, 3) unit SDF gradient by central differences of half-width h."""
        off = np.concatenate([np.eye(3), -np.eye(3)]) * h
        f = np.asarray(self.sdf((x[:, None, :] + off[None]).reshape(-1, 3)), np.float64)
        f = f.reshape(len(x), 6)
        g = f[:, :3] - f[:, 3:]
        return (g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-30)).astype(_F32)

    def cast_pair(self, points: np.ndarray, normals: np.ndarray, query_range: float):
        """Nearest zero crossing along +n and -n within query_range.

        Returns t (2, N) unsigned distances (inf = none) and unit hit normals
        (2, N, 3) (SDF gradient).  Crossings are refined linearly between the
        bracketing samples; without a crossing the sample of smallest |sdf| is
        taken only if |sdf| < step.
        """
        step = self._step(query_range)
        k = max(1, int(np.floor(query_range / step + 1e-6)))
        ts = (np.arange(-k, k + 1) * step).astype(_F32)
        p = np.asarray(points, _F32)
        nrm = np.asarray(normals, _F32)
        f = self._march(p, nrm, ts)
        t = np.stack([_first_crossing(f[:, k:], step), _first_crossing(f[:, k::-1], step)])
        t[t > query_range] = np.inf
        ng = np.zeros((2,) + p.shape, _F32)
        for side, sign in ((0, 1.0), (1, -1.0)):
            ok = np.isfinite(t[side])
            x = p[ok] + (sign * t[side, ok])[:, None] * nrm[ok]
            ng[side, ok] = self._gradient(x, 0.5 * step)
        return t, ng


def _first_crossing(f: np.ndarray, step: float) -> np.ndarray:
    """Distance of the first sign change along rows of samples f (N, S) taken
    at 0, step, 2 step, ... (linear refinement); fallback: argmin |f| if
    |f| < step; inf otherwise.  (N,) float32."""
    neg = f < 0
    change = neg[:, :-1] != neg[:, 1:]
    has = change.any(axis=1)
    j = change.argmax(axis=1)
    rows = np.arange(len(f))
    fa, fb = f[rows, j], f[rows, j + 1]
    frac = fa / np.where(fa != fb, fa - fb, 1.0)
    t = (j + np.clip(frac, 0.0, 1.0)) * step
    jm = np.abs(f).argmin(axis=1)
    near = np.abs(f[rows, jm]) < step
    return np.where(has, t, np.where(near, jm * step, np.inf)).astype(_F32)


Target = Union[MeshTarget, ImplicitTarget]


# --------------------------------------------------------------------------- sampling

def sample_along_normals(target: Target, P: np.ndarray, NP: np.ndarray, query_range: float,
                         normal_agreement: Optional[float] = 0.0,
                         cast_mask: Optional[np.ndarray] = None):
    """Move each vertex along its normal to the nearest acceptable target hit.

    P, NP (N, 3) template vertices and unit normals; query_range metres.
    A hit is acceptable if within query_range and (unless normal_agreement is
    None) cos(hit normal, template normal) >= normal_agreement (|cos| for
    unoriented targets).  cast_mask (N,) bool: False -> not cast, invalid.
    Returns positions (N, 3) = P + d * NP, d (N,) float32 metres (0 where
    invalid), valid (N,) bool.
    """
    P = np.asarray(P)
    NP = np.asarray(NP)
    idx = None
    if cast_mask is not None:
        idx = np.flatnonzero(cast_mask)
        t, ng = target.cast_pair(P[idx], NP[idx], query_range)
        nsub = NP[idx]
    else:
        t, ng = target.cast_pair(P, NP, query_range)
        nsub = NP
    ok = np.isfinite(t) & (t <= query_range)
    if normal_agreement is not None:
        cos = np.einsum("snk,nk->sn", ng, nsub.astype(_F32, copy=False))
        if not getattr(target, "oriented", True):
            cos = np.abs(cos)
        ok &= cos >= normal_agreement
    t = np.where(ok, t, np.inf)
    use_neg = t[1] < t[0]
    dsub = np.where(use_neg, -t[1], t[0])
    vsub = np.isfinite(dsub)
    dsub = np.where(vsub, dsub, 0.0).astype(_F32)
    if idx is None:
        d, valid = dsub, vsub
    else:
        d = np.zeros(len(P), _F32)
        valid = np.zeros(len(P), bool)
        d[idx], valid[idx] = dsub, vsub
    return displace(P, NP, d), d, valid


def displace(V: np.ndarray, N: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(N, 3) float32 V + d[:, None] * N."""
    return (np.asarray(V, _F32) + d.astype(_F32)[:, None] * np.asarray(N, _F32))


# --------------------------------------------------------------------------- culling

def _tri_geometry(V: np.ndarray, faces_t: np.ndarray):
    """Per-face geometry from vertices V (N, 3) and transposed faces (3, M).

    Returns the unnormalised normal components (nx, ny, nz) (length = twice
    the area) and squared edge lengths (|v1-v0|^2, |v2-v1|^2, |v0-v2|^2), each
    (M,) float32.  Works on contiguous coordinate columns (about 2x faster
    than (M, 3) gathers and np.cross).
    """
    vt = np.ascontiguousarray(np.asarray(V, _F32).T)
    c = [[np.take(vt[k], faces_t[i]) for k in range(3)] for i in range(3)]
    e0 = [c[1][k] - c[0][k] for k in range(3)]
    e1 = [c[2][k] - c[1][k] for k in range(3)]
    e2 = [c[2][k] - c[0][k] for k in range(3)]
    n = (e0[1] * e2[2] - e0[2] * e2[1],
         e0[2] * e2[0] - e0[0] * e2[2],
         e0[0] * e2[1] - e0[1] * e2[0])
    sq = tuple(e[0] * e[0] + e[1] * e[1] + e[2] * e[2] for e in (e0, e1, e2))
    return n, sq


def _norm3(x, y, z):
    return np.sqrt(x * x + y * y + z * z)


def _transpose_faces(faces: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(faces, dtype=np.int32).T)


@dataclass
class FaceGeometry:
    """Per-face template quantities for culling, float32 (M,) arrays.

    unit_normal: tuple of the 3 normal components; area2: twice the area
    (m^2); edge_ratio: longest / shortest edge (inf for a zero edge).
    """
    unit_normal: tuple
    area2: np.ndarray
    edge_ratio: np.ndarray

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
        return cls(tuple(c * inv for c in n), area2, ratio.astype(_F32))

    def edge_threshold_sq(self, t_edge: float, relative: bool, tolerance: float):
        """Squared admissible sampled edge ratio: scalar, or (M,) if relative."""
        if not relative:
            return _F32(t_edge * t_edge)
        thr = np.maximum(_F32(t_edge), np.minimum(self.edge_ratio, 1e6) * _F32(tolerance))
        return thr * thr


def _cull_with(geom: FaceGeometry, sampled: np.ndarray, faces_t: np.ndarray,
               t_angle: float, t_area: float, edge_thr_sq) -> np.ndarray:
    """(M,) keep mask of sampled (N, 3) against precomputed template geometry.

    Invalid vertices must be NaN in sampled: every comparison with NaN is
    False, so their faces are culled without a separate gather.
    """
    (nx, ny, nz), (a, b, c) = _tri_geometry(sampled, faces_t)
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
    return _cull_with(geom, sampled, ft, t_angle, t_area, thr)


# --------------------------------------------------------------------------- components

class FaceAdjacency:
    """Edge adjacency of faces as a fixed CSR pattern, built once per topology.

    Faces sharing an edge are linked (non-manifold edges: chained).  Masking
    redirects links touching dropped faces to self-loops, so no re-sorting or
    np.unique is needed per call.
    """

    def __init__(self, faces: np.ndarray, face_edges: Optional[np.ndarray] = None):
        m = len(faces)
        self.n_faces = m
        if face_edges is None:
            _, face_edges = unique_edges(np.asarray(faces))
        e = face_edges.ravel()
        f = np.repeat(np.arange(m, dtype=np.int32), 3)
        order = np.argsort(e, kind="stable")
        e, f = e[order], f[order]
        same = e[1:] == e[:-1]
        a, b = f[:-1][same], f[1:][same]
        rows = np.concatenate([a, b, np.arange(m, dtype=np.int32)])
        cols = np.concatenate([b, a, np.arange(m, dtype=np.int32)])
        g = sp.csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(m, m))
        g.sum_duplicates()
        self.indptr = g.indptr
        self.indices = g.indices
        self.row = np.repeat(np.arange(m, dtype=g.indices.dtype), np.diff(g.indptr))
        self._data = np.ones(len(g.indices), np.int8)

    def labels(self, keep: np.ndarray) -> np.ndarray:
        """(M,) component labels of kept faces (dropped faces: singletons)."""
        link = keep[self.row] & keep[self.indices]
        cols = np.where(link, self.indices, self.row)
        g = sp.csr_matrix((self._data, cols, self.indptr), shape=(self.n_faces,) * 2)
        return connected_components(g, directed=False)[1]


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
    star space.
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
    face_edges (M, 3) from mesh_ops.unique_edges to skip recomputing them.  Holds the
    face adjacency and per-face geometry (FaceGeometry) in both spaces.
    """

    def __init__(self, faces, star_vertices, star_normals, posed_vertices=None, posed_normals=None,
                 face_edges=None):
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)
        self.faces_t = _transpose_faces(self.faces)
        self.n_vertices = len(star_vertices)
        self.star_vertices = np.asarray(star_vertices, _F32)
        self.star_normals = np.asarray(star_normals, _F32)
        self.star_geom = FaceGeometry.of(self.star_vertices, self.faces_t)
        self.adjacency = FaceAdjacency(self.faces, face_edges)
        self.posed_vertices = self.posed_normals = self.posed_geom = None
        if posed_vertices is not None:
            self.set_posed(posed_vertices, posed_normals)

    def set_posed(self, posed_vertices, posed_normals) -> None:
        """Replace the posed template (N, 3) and its unit normals (N, 3)."""
        self.posed_vertices = np.asarray(posed_vertices, _F32)
        self.posed_normals = np.asarray(posed_normals, _F32)
        self.posed_geom = FaceGeometry.of(self.posed_vertices, self.faces_t)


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
    thr = tpl.posed_geom.edge_threshold_sq(s.t_edge, s.edge_ratio_relative, s.edge_ratio_tolerance)
    keep = _cull_with(tpl.posed_geom, displace(P, NP, nan_d), tpl.faces_t, s.t_angle, s.t_area, thr)
    lap("cull_posed")
    if s.cull_canonical:
        thr = tpl.star_geom.edge_threshold_sq(s.t_edge, s.edge_ratio_relative,
                                              s.edge_ratio_tolerance)
        star = displace(tpl.star_vertices, tpl.star_normals, nan_d)
        keep &= _cull_with(tpl.star_geom, star, tpl.faces_t, s.t_angle, s.t_area, thr)
    lap("cull_star")
    keep = remove_small_components(F, keep, s.t_connect, tpl.adjacency)
    lap("components")
    vv = vertex_mask_from_faces(F, keep, len(P))
    d = np.where(vv, d, 0).astype(_F32)
    pos = displace(P, NP, d)
    lap("finalize")
    tm["total"] = sum(tm.values())
    return SNSResult(pos, d, keep, vv, ~vv, r, tm)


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


# --------------------------------------------------------------------------- benchmark

def uv_sphere(n_rings: int, n_segments: int, radius: float = 1.0):
    """UV sphere with single pole vertices: vertices ((n_rings-1)*n_segments+2, 3),
    faces (2*n_segments*(n_rings-1), 3) CCW outward."""
    th = np.linspace(0, np.pi, n_rings + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_segments, endpoint=False)
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    ring = np.stack([st * np.cos(ph), st * np.sin(ph),
                     np.broadcast_to(ct, (len(th), n_segments))], -1)
    V = np.concatenate([[[0, 0, 1]], ring.reshape(-1, 3), [[0, 0, -1]]]) * radius
    j = np.arange(n_segments)
    jn = (j + 1) % n_segments
    top = np.stack([np.zeros_like(j), 1 + j, 1 + jn], 1)
    nb = len(V) - 1
    last = 1 + (len(th) - 1) * n_segments
    bottom = np.stack([np.full_like(j, nb), last + jn, last + j], 1)
    i = np.arange(len(th) - 1)[:, None]
    a, b = 1 + i * n_segments + j, 1 + i * n_segments + jn
    c, dd = a + n_segments, b + n_segments
    quads = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                            np.stack([b, c, dd], -1).reshape(-1, 3)])
    return V, np.concatenate([top, quads, bottom]).astype(np.int64)


def bench_sns(n_template: int = 213_000, n_target_faces: int = 500_000, repeats: int = 3,
              seed: int = 0) -> dict:
    """Print and return stage timings (s) of SNS at production size.

    Template: unit UV sphere (~n_template vertices, ~2x faces); star copy =
    the same sphere stretched along z.  Target: noisy, bumpy sphere of radius
    ~1.03 with ~n_target_faces triangles and a cap cut away.
    """
    from .mesh_ops import vertex_normals

    rng = np.random.default_rng(seed)
    seg = int(np.sqrt(2 * n_template))
    P, F = uv_sphere(seg // 2 + 1, seg)
    NP = P / np.linalg.norm(P, axis=1, keepdims=True)
    S = P * np.array([1.0, 1.0, 1.3])
    NS = vertex_normals(S, F)
    tseg = int(np.sqrt(n_target_faces / 0.79))  # the cap cut removes ~21 % of the faces
    TV, TF = uv_sphere(tseg // 2 + 1, tseg)
    u = TV / np.linalg.norm(TV, axis=1, keepdims=True)
    TV = u * (1.03 + 0.01 * np.sin(7 * u[:, :1]) * np.cos(5 * u[:, 1:2])
              + rng.normal(0, 2e-4, (len(TV), 1)))
    TF = TF[TV[TF].mean(axis=1)[:, 2] < 0.8]
    t0 = time.perf_counter()
    tpl = SNSTemplate(F, S, NS, P, NP)
    t_tpl = time.perf_counter() - t0
    settings = SNSSettings(query_range=0.1)
    best = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        target = MeshTarget(TV, TF)
        res = run_sns(target, settings=settings, template=tpl)
        wall = time.perf_counter() - t0
        tm = dict(build_target=target.build_time, **res.timings, wall=wall)
        best = tm if best is None or wall < best["wall"] else best
    print(f"SNS bench: template {len(P)} v / {len(F)} f, target {len(TF)} f, "
          f"template precompute {t_tpl:.3f} s, valid {res.vertex_valid.mean():.3f}")
    for k, v in best.items():
        print(f"  {k:14s} {v * 1000:8.1f} ms")
    best["template_precompute"] = t_tpl
    return best


if __name__ == "__main__":
    bench_sns()
