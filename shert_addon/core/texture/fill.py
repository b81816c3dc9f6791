"""Seam-aware filling of unseen texels, and the seam / colour metrics that judge a fill.

Push-pull in UV space (``texture.inpaint``) fills an unseen texel from whatever lies near
it *in the atlas*: a neighbouring, unrelated UV island bleeds in, and the two sides of a
UV seam are filled independently, so the seam shows.  :func:`seam_aware_fill` fills on the
mesh instead, whose vertices are shared across seams:

1. every vertex gets the mean colour of the known texels around it (barycentric weights);
   it counts as seen when at least half of its texel weight is known;
2. the unseen vertices are solved harmonically (L x = 0) from the seen ones over the mesh
   edges (3D adjacency: continuous across seams; islands that are not joined on the mesh
   never exchange colour);
3. unseen texels take that vertex field, interpolated over their face, plus the detail
   (known colour - field) of the nearest known texel of the same UV island, fading out
   over a few texels so the fill meets the known colour without a step;
4. texels outside every island take the nearest covered texel (for texture filtering).

Shapes: texture (R, R, 3) float sRGB in [0, 1], known (R, R) bool, faces (M, 3),
corner_uvs (M, 3, 2); images follow :mod:`uvmap` (row 0 = top).  Pure numpy / scipy.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.csgraph import connected_components

from ..mesh_ops import uniform_laplacian, unique_edges
from ..registration.sparse_solve import solve_spd
from .uvmap import UVRaster

NEUTRAL = np.array([0.80, 0.62, 0.52], np.float32)  # = texture.NEUTRAL_SKIN (no import cycle)


def texel_vertex_colors(texture: np.ndarray, known: np.ndarray, raster: UVRaster, faces: np.ndarray,
                        n_vertices: int, min_known: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex mean colour (N, C) float64 of the known texels of its faces, weighted by
    the texels' barycentric weight on that vertex, and seen (N,) bool: the known share of
    the vertex's covered-texel weight is >= ``min_known``."""
    faces = np.asarray(faces)
    col = np.asarray(texture).reshape(raster.resolution ** 2, -1)[raster.texels].astype(np.float64)
    k = np.asarray(known, bool).reshape(-1)[raster.texels]
    weights = raster.vertex_weights(faces, n_vertices)  # (N, T), memoised per layout
    total = raster.vertex_weight_totals(faces, n_vertices)
    wk = weights @ k.astype(np.float64)
    sums = weights @ (col * k[:, None])
    colors = sums / np.maximum(wk, 1e-12)[:, None]
    seen = (wk > 1e-9) & (wk >= min_known * np.maximum(total, 1e-12))
    return colors, seen


def harmonic_vertex_fill(faces: np.ndarray, n_vertices: int, colors: np.ndarray, seen: np.ndarray,
                         fill_color=None, laplacian: sp.csr_matrix | None = None) -> np.ndarray:
    """(N, C) colours: ``colors`` on seen vertices, the harmonic interpolant (uniform graph
    Laplacian, one sparse factorisation for all channels) on the others.  Unseen mesh
    components with no seen vertex get ``fill_color`` (default: the mean seen colour, or
    neutral skin when nothing is seen). ``laplacian``: the mesh's uniform Laplacian (N, N)
    when the caller has it (a sub-template caches its own)."""
    colors = np.asarray(colors, np.float64)
    out = colors.copy()
    free = ~np.asarray(seen, bool)
    c = colors.shape[1]
    if fill_color is None:
        fill_color = colors[~free].mean(axis=0) if (~free).any() else NEUTRAL[:c]
    fill = np.broadcast_to(np.asarray(fill_color, np.float64).reshape(-1)[:c], (c,))
    if not free.any():
        return out
    lap = uniform_laplacian(np.asarray(faces), n_vertices) if laplacian is None else laplacian.tocsr()
    rows = lap[free]  # sliced once
    a = rows[:, free].tocsc()
    to_seen = rows[:, ~free]
    rhs = -(to_seen @ colors[~free])
    n_comp, labels = connected_components(a, directed=False)
    touches = np.zeros(n_comp, bool)
    boundary = np.asarray(abs(to_seen).sum(axis=1)).ravel() > 0
    touches[labels[boundary]] = True
    # isolated vertices (in no face) and components without a seen vertex: pinned to ``fill``
    diag = a.diagonal()
    pinned = ~touches[labels] | (diag <= 0)
    if pinned.any():
        a = (a + sp.diags(pinned.astype(np.float64))).tocsc()
        rhs[pinned] = fill
    out[free] = solve_spd(a, rhs, symmetric_superlu=False)
    return out


def mean_texel_edge(raster: UVRaster, corner_uvs: np.ndarray) -> float:
    """Median length of the faces' UV edges in texels (how far apart vertices are in the atlas),
    memoised on ``raster`` for the same ``corner_uvs`` array."""
    def median():
        uv = np.asarray(corner_uvs, np.float64) * raster.resolution
        du, dv = uv[:, :, 0] - uv[:, [1, 2, 0], 0], uv[:, :, 1] - uv[:, [1, 2, 0], 1]
        e = np.sqrt(du * du + dv * dv).ravel()
        e = e[e > 0]
        return float(np.median(e)) if e.size else 1.0
    return raster.memo("mean_texel_edge", (corner_uvs,), median)


def seam_aware_fill(texture: np.ndarray, known: np.ndarray, faces: np.ndarray, corner_uvs: np.ndarray,
                    n_vertices: int, raster: UVRaster | None = None, fade_texels: float | None = None,
                    fill_color=None, pad: bool = True, laplacian: sp.csr_matrix | None = None) -> np.ndarray:
    """Fill the unknown texels of ``texture`` (R, R, C) through the mesh (see the module doc).

    ``known`` (R, R) bool; faces (M, 3) index ``n_vertices`` vertices; corner_uvs (M, 3, 2)
    the layout ``texture`` is in (``raster``: its :class:`UVRaster`, else built).
    ``fade_texels``: how far the known texels' detail reaches into the fill (default: the
    median UV edge length in texels, at least 2).  ``pad``: fill the texels outside every
    island with the nearest covered texel.  ``laplacian``: the mesh's uniform Laplacian when
    the caller has it.  Known texels are kept exactly.  Returns
    float32 (R, R, C).
    """
    tex = np.asarray(texture, np.float32)
    R = tex.shape[0]
    raster = raster or UVRaster.from_uvs(corner_uvs, R)
    known = np.asarray(known, bool) & raster.mask
    faces = np.asarray(faces)
    colors, seen = texel_vertex_colors(tex, known, raster, faces, n_vertices)
    field = harmonic_vertex_fill(faces, n_vertices, colors, seen, fill_color, laplacian)
    out = tex.reshape(R * R, -1).copy()
    t = raster.texels
    fill = np.flatnonzero(~known.reshape(-1)[t])  # positions in t of the unknown covered texels

    def field_at(i):  # the vertex field interpolated at texels t[i]
        return np.einsum("tk,tkc->tc", raster.texel_bary[i].astype(np.float64), field[faces[raster.texel_faces[i]]])

    base = field_at(fill)
    fade = max(2.0, mean_texel_edge(raster, corner_uvs)) if fade_texels is None else float(fade_texels)
    if known.any() and fade > 0 and fill.size:
        # detail of the nearest known texel (same island only), fading with distance; computed at
        # the unknown texels and their sources only (known texels keep their colour)
        island = raster.islands(faces, corner_uvs)
        dist, (rows, cols) = ndimage.distance_transform_edt(~known, return_indices=True)
        u = t[fill]
        src = rows.reshape(-1)[u].astype(np.int64) * R + cols.reshape(-1)[u]
        at = np.searchsorted(t, src)  # sources are known, hence covered: in t
        residual = out[src] - field_at(at)
        same = island[raster.texel_faces[at]] == island[raster.texel_faces[fill]]
        w = np.where(same, np.exp(-dist.reshape(-1)[u] / fade), 0.0)
        base = base + w[:, None] * residual
    out[t[fill]] = base
    out = np.clip(out, 0.0, 1.0)
    if pad:  # = pad_islands(out, raster.mask, None), its distance transform done once per raster
        outside, src = raster.outside_source()
        out[outside] = out[src]
    return out.reshape(tex.shape).astype(np.float32, copy=False)


# ----------------------------------------------------------------------------
# metrics
# ----------------------------------------------------------------------------
def seam_edges(faces: np.ndarray, corner_uvs: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """(S, 5) int64 (face a, corner i, face b, corner j0, corner j1) for every mesh edge shared
    by two faces whose UVs differ at either end: edge (i, i+1) of a is edge (j0, j1) of b
    (same vertices, same order)."""
    faces = np.asarray(faces)
    uv = np.asarray(corner_uvs, np.float64)
    _, face_edges = unique_edges(faces)
    e = face_edges.reshape(-1)
    order = np.argsort(e, kind="stable")
    es = e[order]
    pair = np.flatnonzero(es[1:] == es[:-1])
    fa, ca = np.divmod(order[pair], 3)
    fb, cb = np.divmod(order[pair + 1], 3)
    va0 = faces[fa, ca]
    vb0 = faces[fb, cb]
    # b runs the edge the other way for consistent winding; match the ends by vertex id
    jb0 = np.where(vb0 == va0, cb, (cb + 1) % 3)
    jb1 = np.where(vb0 == va0, (cb + 1) % 3, cb)
    d0 = np.abs(uv[fa, ca] - uv[fb, jb0]).max(axis=1)
    d1 = np.abs(uv[fa, (ca + 1) % 3] - uv[fb, jb1]).max(axis=1)
    seam = (d0 > tol) | (d1 > tol)
    return np.stack([fa, ca, fb, jb0, jb1], axis=1)[seam]


def _inset_uv(uv_edge: np.ndarray, uv_opposite: np.ndarray, t: np.ndarray, inset: float) -> np.ndarray:
    """Points at fractions t (K,) along UV edges (K, 2, 2), moved ``inset`` (UV units) toward
    the face's opposite corner (K, 2) so a lookup reads the face's own island."""
    p = uv_edge[:, 0] + t[:, None] * (uv_edge[:, 1] - uv_edge[:, 0])
    d = uv_opposite - p
    return p + d * np.minimum(1.0, inset / np.maximum(np.linalg.norm(d, axis=1), 1e-12))[:, None]


def seam_discontinuity(texture: np.ndarray, faces: np.ndarray, corner_uvs: np.ndarray,
                       samples: int = 3, inset_texels: float = 1.0, texel_mask: np.ndarray | None = None
                       ) -> dict:
    """Colour jump across UV seams of ``texture`` (R, R, C) sRGB in [0, 1].

    Along every seam edge (:func:`seam_edges`), ``samples`` points per edge are looked up
    (nearest texel) on both sides, each ``inset_texels`` inside its own face; the jump is
    the mean over channels of |side a - side b|.  ``texel_mask`` (R, R) bool: only samples
    whose two texels are both in it (e.g. unseen texels).  Returns dict(mean, p95) in 8-bit
    levels (x 255) and n samples."""
    tex = np.asarray(texture, np.float64)
    R = tex.shape[0]
    uv = np.asarray(corner_uvs, np.float64)
    s = seam_edges(faces, uv)
    if not len(s):
        return dict(mean=0.0, p95=0.0, n=0)
    t = (np.arange(samples) + 0.5) / samples
    fa, ca, fb, jb0, jb1 = (np.repeat(s[:, i], samples) for i in range(5))
    tt = np.tile(t, len(s))
    inset = inset_texels / R
    pa = _inset_uv(np.stack([uv[fa, ca], uv[fa, (ca + 1) % 3]], 1), uv[fa, (ca + 2) % 3], tt, inset)
    other = 3 - jb0 - jb1
    pb = _inset_uv(np.stack([uv[fb, jb0], uv[fb, jb1]], 1), uv[fb, other], tt, inset)

    def texel(p):
        col = np.clip(np.floor(p[:, 0] * R), 0, R - 1).astype(np.int64)
        row = np.clip(np.floor((1.0 - p[:, 1]) * R), 0, R - 1).astype(np.int64)
        return row * R + col

    ia, ib = texel(pa), texel(pb)
    flat = tex.reshape(R * R, -1)
    jump = np.abs(flat[ia] - flat[ib]).mean(axis=1) * 255.0
    if texel_mask is not None:
        m = np.asarray(texel_mask, bool).reshape(-1)
        jump = jump[m[ia] & m[ib]]
    if not jump.size:
        return dict(mean=0.0, p95=0.0, n=0)
    return dict(mean=float(jump.mean()), p95=float(np.percentile(jump, 95)), n=int(jump.size))


def colour_errors(texture: np.ndarray, truth: np.ndarray, known: np.ndarray, covered: np.ndarray) -> dict:
    """Mean absolute colour error (8-bit levels, mean over channels) of ``texture`` against
    ``truth`` (both (R, R, C) sRGB in [0, 1]) on seen (``known``) and unseen (covered, not
    known) texels, with their counts."""
    err = np.abs(np.asarray(texture, np.float64) - np.asarray(truth, np.float64)).mean(axis=2) * 255.0
    known, covered = np.asarray(known, bool), np.asarray(covered, bool)
    seen, unseen = covered & known, covered & ~known
    return dict(seen=float(err[seen].mean()) if seen.any() else 0.0,
                unseen=float(err[unseen].mean()) if unseen.any() else 0.0,
                n_seen=int(seen.sum()), n_unseen=int(unseen.sum()))
