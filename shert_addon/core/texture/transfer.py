"""Colour textures in the result's fixed UV layout (SHERT section 5), pure numpy/embreex.

* :func:`transfer_texture` copies the scan's colour (per-vertex colours or an image
  texture) onto every texel of the result whose surface point lies on the scan.
* :func:`inpaint` fills the rest by push-pull (a classical stand-in for the paper's
  diffusion inpainting); :func:`texture_fill.seam_aware_fill` fills through the mesh
  instead (continuous across UV seams, no bleeding between islands), the default of
  :func:`texture_from_scan`.
* Lookups can be normal-checked (``normal_agreement``): a scan point counts only where
  the scan's surface faces the same way as the texel's, so a texel on the torso next to
  an arm does not take the arm's colour.

Colours are sRGB values in [0, 1] throughout (what files and colour pickers hold);
they are interpolated as stored, like Blender's vertex-colour and texture lookups.
Images follow :mod:`uvmap`: (H, W, C) arrays, row 0 = top (v = 1).
"""
from __future__ import annotations

import numpy as np

from ..mesh_ops import barycentrics_of_columns, vertex_normals
from ..inputs.scan import ScanData
from ..registration.targets import MeshTarget, nearest_along_normals
from .uvmap import UVRaster, dilate_pixel_mask, sample_bilinear

NEUTRAL_SKIN = np.array([0.80, 0.62, 0.52], dtype=np.float32)  # sRGB, a mid light skin tone


def neutral_texture(resolution: int, color=NEUTRAL_SKIN) -> np.ndarray:
    """(R, R, 3) float32 sRGB image of one flat colour (default :data:`NEUTRAL_SKIN`)."""
    rgb = np.asarray(color, dtype=np.float32).reshape(-1)[:3]
    return np.broadcast_to(rgb, (resolution, resolution, 3)).copy()


def _float_colors(values) -> np.ndarray:
    """RGB channels of colours (..., 3|4) as float32 in [0, 1] (integer input: / 255)."""
    a = np.asarray(values)
    rgb = a[..., :3]
    if np.issubdtype(a.dtype, np.integer):
        return rgb.astype(np.float32) / np.float32(255.0)
    return rgb.astype(np.float32)


def _scan_barycentrics(target: MeshTarget, face: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(K, 3) float64 clipped ``mesh_ops.triangle_barycentrics`` of points (K, 3) in scan faces
    (K,) of ``target``, gathering float64 coordinate columns instead of (K, 3, 3) triangles."""
    vt = np.ascontiguousarray(np.asarray(target.vertices, np.float64).T)
    out = np.empty((len(face), 3))
    # in chunks: ~40 float64 temporaries of a chunk stay in the allocator's reused memory,
    # where temporaries of all 600k texels at once cost a page fault per 4 kB (0.6-1 s here)
    for a in range(0, len(face), _CHUNK):
        b = min(a + _CHUNK, len(face))
        corners = np.ascontiguousarray(target.faces[face[a:b]].T)  # (3, k)
        tri = [[vt[c][corners[i]] for c in range(3)] for i in range(3)]
        p = np.asarray(points[a:b], np.float64)
        out[a:b] = barycentrics_of_columns([p[:, c] for c in range(3)], tri)
    return out


_CHUNK = 1 << 15  # points per chunk of elementwise texel work


def texel_surface(raster: UVRaster, vertices: np.ndarray, faces: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """3D point (T, 3) and unit smooth normal (T, 3) float32 of every covered texel of
    ``raster`` (order of ``raster.texels``), interpolated over the mesh (N, 3) / (M, 3)."""
    v = np.asarray(vertices, np.float32)
    vn = vertex_normals(v, np.asarray(faces)).astype(np.float32)
    points = raster.interpolate(faces, v)
    normals = raster.interpolate(faces, vn)
    normals /= np.maximum(np.sqrt(np.einsum("td,td->t", normals, normals)), 1e-20)[:, None]
    return points, normals


def _nearest_vertex_fallback(target: MeshTarget, points: np.ndarray, max_distance: float,
                             normals: np.ndarray | None = None, normal_agreement: float | None = None):
    """Scan points for query points (K, 3) whose normal rays missed: a ray toward the nearest
    scan vertex (k-d tree) hits the surface no farther than that vertex, so any hit within
    ``max_distance`` is a scan point that close (not always the closest one).
    With ``normal_agreement`` a hit counts only if cos(hit normal, query normal (K, 3)) >= it
    (|cos| on unoriented scans).
    Returns distance (K,) (inf where none), face (K,) int64 (-1), point (K, 3) float32.
    """
    gap, vid = target.vertex_tree.query(points, distance_upper_bound=max_distance, workers=-1)
    dist = np.full(len(points), np.inf)
    face = np.full(len(points), -1, np.int64)
    where = np.asarray(points, np.float32).copy()
    cand = np.flatnonzero(np.isfinite(gap))
    if cand.size:
        to_vertex = target.vertices[vid[cand]] - where[cand]
        length = np.linalg.norm(to_vertex, axis=1)
        ahead = length > 1e-9
        cand, to_vertex, length = cand[ahead], to_vertex[ahead], length[ahead]
        # scalar range: MeshTarget.cast cannot take a per-ray (K,) range (read-only buffer)
        t, f, ng = target.cast(where[cand], to_vertex / length[:, None], max_dist=max_distance)
        hit = (f >= 0) & (t <= length * 1.0001 + 1e-7)
        if normal_agreement is not None and normals is not None:
            cos = np.einsum("kd,kd->k", ng, np.asarray(normals, np.float32)[cand])
            cos = cos if getattr(target, "oriented", True) else np.abs(cos)
            hit &= cos >= normal_agreement
        c = cand[hit]
        dist[c], face[c] = t[hit], f[hit]
        where[c] += t[hit][:, None] * (to_vertex[hit] / length[hit][:, None])
    return dist, face, where


def locate_on_scan(points: np.ndarray, normals: np.ndarray, target: MeshTarget, max_distance: float,
                   vertex_fallback: bool = True, normal_agreement: float | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scan surface point of each query point (K, 3) with unit normal (K, 3).

    The shared +/-normal query (``targets.nearest_along_normals``, range ``max_distance``
    metres) takes the nearer hit; misses optionally fall back to a ray toward the nearest
    scan vertex (grazing surfaces, rims).  ``normal_agreement``: hits whose scan face normal
    makes cos < it with the query normal are dropped (|cos| on unoriented scans), on both
    paths.  Returns scan face (K,) int64 (-1 where nothing
    lies within max_distance), barycentrics (K, 3) float64 on that face and distance (K,)
    metres (inf where none).
    """
    p = np.asarray(points, np.float32)
    n = np.asarray(normals, np.float32)
    k = len(p)
    hits = nearest_along_normals(target, p, n, max_distance, normal_agreement=normal_agreement)
    face = hits.face
    dist = np.where(hits.valid, np.abs(hits.distance), np.inf).astype(np.float64)
    hit_point = p + hits.distance[:, None] * n
    miss = np.flatnonzero(~hits.valid)
    if vertex_fallback and miss.size:
        d, f, q = _nearest_vertex_fallback(target, p[miss], max_distance, n[miss], normal_agreement)
        ok = d <= max_distance
        dist[miss[ok]], face[miss[ok]], hit_point[miss[ok]] = d[ok], f[ok], q[ok]
    bary = np.zeros((k, 3))
    found = face >= 0
    bary[found] = _scan_barycentrics(target, face[found], hit_point[found])
    return face, bary, dist


def scan_colors_at(face: np.ndarray, bary: np.ndarray, scan_faces: np.ndarray, *,
                   scan_vertex_colors=None, scan_corner_uvs=None, scan_image=None) -> np.ndarray:
    """(K, 3) float32 sRGB scan colour at points given by scan face (K,) and barycentrics (K, 3).

    With ``scan_image`` (H, W, 3|4) and ``scan_corner_uvs`` (T, 3, 2): bilinear lookup at
    the interpolated UV (UVs outside [0, 1] wrap, as glTF's default REPEAT); else
    barycentric interpolation of ``scan_vertex_colors`` (S, 3|4).  Faces whose UVs are not
    finite give NaN.
    """
    face = np.asarray(face, np.int64)
    w = np.asarray(bary, np.float64)
    if scan_image is not None:
        uv = np.einsum("kc,kcd->kd", w, np.asarray(scan_corner_uvs, np.float64)[face])
        bad = ~np.isfinite(uv).all(axis=1)
        uv = np.where((uv < 0.0) | (uv > 1.0), np.mod(uv, 1.0), uv)
        uv[bad] = 0.0
        colors = sample_bilinear(_float_colors(scan_image), uv).astype(np.float32)
        colors[bad] = np.nan
        return colors
    colors = _float_colors(scan_vertex_colors)
    corner = np.ascontiguousarray(np.asarray(scan_faces)[face].T)  # (3, K) scan vertex ids
    w = np.ascontiguousarray(w.T)
    out = np.empty((len(face), colors.shape[-1]), np.float32)
    for c in range(colors.shape[-1]):  # a channel at a time: no (K, 3, C) gather
        ch = np.ascontiguousarray(colors[:, c])
        out[:, c] = w[0] * ch[corner[0]] + w[1] * ch[corner[1]] + w[2] * ch[corner[2]]
    return out


def transfer_texture(result_vertices: np.ndarray, faces: np.ndarray, corner_uvs: np.ndarray,
                     scan_vertices: np.ndarray, scan_faces: np.ndarray, *, scan_vertex_colors=None,
                     scan_corner_uvs=None, scan_image=None, resolution: int = 1024,
                     max_distance: float = 0.01, rim_texels: float = 1.5,
                     vertex_fallback: bool = True, target: MeshTarget | None = None,
                     normal_agreement: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The scan's colour in the result's UV layout.

    result_vertices (N, 3) metres lying on the scan, faces (M, 3), corner_uvs (M, 3, 2);
    scan (S, 3) / (T, 3) in the same frame with ``scan_vertex_colors`` (S, 3|4) or
    ``scan_image`` (H, W, 3|4) + ``scan_corner_uvs`` (T, 3, 2), all sRGB (the image wins
    when both are given).  A covered texel is known when a scan point lies within
    ``max_distance`` metres of its 3D point; known texels within ``rim_texels`` of an
    unknown covered texel are dropped (unreliable rim; island borders do not erode).
    Texels are located by rays along +/- their normal, then (``vertex_fallback``) toward
    the nearest scan vertex; scan faces with NaN UVs count as uncoloured.  ``normal_agreement``
    (cosine, e.g. 0.3): only scan points whose surface faces the texel's way (see
    :func:`locate_on_scan`).  ``target``: the
    scan's MeshTarget if the caller has one (its BVH is reused), else one is built.
    Returns texture (R, R, 3) float32 sRGB (zeros where unknown) and known (R, R) bool.
    """
    R = int(resolution)
    texture = np.zeros((R * R, 3), np.float32)
    known = np.zeros(R * R, bool)
    has_color = scan_image is not None or scan_vertex_colors is not None
    if scan_image is not None and scan_corner_uvs is None:
        raise ValueError("scan_image needs scan_corner_uvs")
    raster = UVRaster.from_uvs(corner_uvs, R)
    if not has_color or raster.texels.size == 0:
        return texture.reshape(R, R, 3), known.reshape(R, R)
    points, normals = texel_surface(raster, result_vertices, faces)
    target = target or MeshTarget(scan_vertices, scan_faces)
    face, bary, _ = locate_on_scan(points, normals, target, max_distance, vertex_fallback, normal_agreement)
    found = np.flatnonzero(face >= 0)
    colors = scan_colors_at(face[found], bary[found], scan_faces, scan_vertex_colors=scan_vertex_colors,
                            scan_corner_uvs=scan_corner_uvs, scan_image=scan_image)
    ok = np.isfinite(colors).all(axis=1)
    texture[raster.texels[found[ok]]] = np.clip(colors[ok], 0.0, 1.0)
    known[raster.texels[found[ok]]] = True
    known = known.reshape(R, R)
    if rim_texels > 0:
        known &= ~dilate_pixel_mask(raster.mask & ~known, rim_texels)
    texture = texture.reshape(R, R, 3)
    texture[~known] = 0.0
    return texture, known


# ----------------------------------------------------------------------------
# push-pull inpainting
# ----------------------------------------------------------------------------
def _sum2(a: np.ndarray) -> np.ndarray:
    """2x2 block sums over the first two axes of (H, W, ...) (odd sizes zero-padded)."""
    pad = [(0, a.shape[0] % 2), (0, a.shape[1] % 2)] + [(0, 0)] * (a.ndim - 2)
    a = np.pad(a, pad) if pad[0][1] or pad[1][1] else a
    h, w = a.shape[0] // 2, a.shape[1] // 2
    return a.reshape((h, 2, w, 2) + a.shape[2:]).sum(axis=(1, 3))


def _axis_taps(n_fine: int, n_coarse: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear-interpolation taps (i0, i1, f) along one axis from a half-resolution grid."""
    x = np.clip((np.arange(n_fine) + 0.5) / 2.0 - 0.5, 0.0, n_coarse - 1)
    i0 = np.minimum(np.floor(x).astype(np.int64), n_coarse - 1)
    return i0, np.minimum(i0 + 1, n_coarse - 1), (x - i0).astype(np.float32)


def _upsample(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear 2x upsampling of (h, w, C) to (shape[0], shape[1], C) (texel centres aligned)."""
    r0, r1, fr = _axis_taps(shape[0], image.shape[0])
    c0, c1, fc = _axis_taps(shape[1], image.shape[1])
    rows = image[r0] * (1 - fr)[:, None, None] + image[r1] * fr[:, None, None]
    return rows[:, c0] * (1 - fc)[None, :, None] + rows[:, c1] * fc[None, :, None]


def inpaint(texture: np.ndarray, known: np.ndarray, fill_color=None) -> np.ndarray:
    """Fill every unknown texel of texture (H, W, C) from the known ones (H, W) bool.

    Push-pull: known texels are averaged down a 2x pyramid (with their count as weight)
    to 1x1, then each level is blended back up, a coarse texel's mean weighted by the
    fraction of it that is known and the bilinearly upsampled coarser level filling the
    rest.  Known texels are kept exactly; a region of one constant known colour fills with
    that colour.  With no known texel the result is ``fill_color`` (default
    :data:`NEUTRAL_SKIN`, C = 3; else zeros) everywhere.  Returns float32 (H, W, C).
    """
    tex = np.asarray(texture, np.float32)
    squeeze = tex.ndim == 2
    tex = tex[..., None] if squeeze else tex
    known = np.asarray(known, bool)
    if not known.any():
        fill = NEUTRAL_SKIN if fill_color is None and tex.shape[2] == 3 else fill_color
        fill = np.zeros(tex.shape[2], np.float32) if fill is None else np.asarray(fill, np.float32)
        out = np.broadcast_to(fill.reshape(-1)[:tex.shape[2]], tex.shape).astype(np.float32)
        return out[..., 0] if squeeze else out
    w0 = known.astype(np.float32)
    levels = [(np.where(known[..., None], tex, 0.0).astype(np.float32), w0, np.ones_like(w0))]
    while max(levels[-1][1].shape) > 1:
        levels.append(tuple(_sum2(a) for a in levels[-1]))
    c, w, _ = levels[-1]
    out = c / np.maximum(w, 1e-30)[..., None]
    for c, w, area in reversed(levels[:-1]):
        frac = (w / np.maximum(area, 1e-30))[..., None]
        mean = c / np.maximum(w, 1e-30)[..., None]
        out = frac * mean + (1.0 - frac) * _upsample(out, w.shape)
    out[known] = tex[known]
    return out[..., 0] if squeeze else out


#: cos(scan normal, texel normal) a colour lookup needs by default (about 72 degrees)
NORMAL_AGREEMENT = 0.3
FILLS = ("seam", "pushpull")


def fill_unknown(texture: np.ndarray, known: np.ndarray, faces: np.ndarray, corner_uvs: np.ndarray,
                 n_vertices: int, fill: str = "seam", laplacian=None) -> np.ndarray:
    """Fill the unknown texels: ``"seam"`` (``texture_fill.seam_aware_fill``, through the
    mesh; ``laplacian``: the mesh's uniform Laplacian when the caller has it) or
    ``"pushpull"`` (:func:`inpaint`, in the atlas).  Returns (R, R, 3) float32."""
    if fill == "pushpull":
        return inpaint(texture, known)
    if fill != "seam":
        raise ValueError(f"unknown fill {fill!r}: use one of {FILLS}")
    from .fill import seam_aware_fill

    return seam_aware_fill(texture, known, faces, corner_uvs, n_vertices, laplacian=laplacian)


def prepare_texture_lookup(faces: np.ndarray, corner_uvs: np.ndarray, n_vertices: int, resolution: int,
                           target: MeshTarget | None = None) -> None:
    """Make now what :func:`texture_from_scan` of this layout (faces (M, 3), corner_uvs
    (M, 3, 2), ``n_vertices``) needs and does not depend on the result: the UV raster, its
    islands and padding sources, the texels' corners and weights, the median UV edge, and
    the scan ``target``'s vertex k-d tree (its fallback lookup). All memoised for the same
    arrays, so the texture later finds them; run it in a background thread while the
    registration works."""
    from .fill import mean_texel_edge

    raster = UVRaster.from_uvs(corner_uvs, int(resolution))
    raster.islands(faces, corner_uvs)
    raster.outside_source()
    raster.corner_vertices(faces)
    raster.bary_columns()
    raster.vertex_weight_totals(faces, n_vertices)
    mean_texel_edge(raster, corner_uvs)
    if target is not None:
        _ = target.vertex_tree  # built on first use: now, in this thread


def texture_from_scan(vertices: np.ndarray, faces: np.ndarray, corner_uvs: np.ndarray, scan: ScanData,
                      resolution: int = 1024, max_distance: float = 0.01, fill: str = "seam",
                      normal_agreement: float | None = NORMAL_AGREEMENT, laplacian=None
                      ) -> tuple[np.ndarray, np.ndarray, str]:
    """Full (R, R, 3) float32 sRGB texture of a mesh (vertices (N, 3) lying on ``scan``, in
    its frame; faces (M, 3); corner_uvs (M, 3, 2); ``laplacian``: its uniform Laplacian when
    the caller has it, for the fill): transferred where the scan lies within
    ``max_distance`` m and faces the same way (``normal_agreement``; the scan's own BVH is
    reused), filled elsewhere (:func:`fill_unknown`); neutral skin without scan colour.
    Returns (texture, known (R, R) bool, ``scan.colour_source()``)."""
    source = scan.colour_source()
    if source == "none":
        return neutral_texture(resolution), np.zeros((resolution, resolution), bool), source
    colours = dict(scan_image=scan.texture_image, scan_corner_uvs=scan.texture_uvs) if source == "image" \
        else dict(scan_vertex_colors=scan.colors)
    texture, known = transfer_texture(vertices, faces, corner_uvs, scan.vertices, scan.faces,
                                      resolution=resolution, max_distance=max_distance, target=scan.target,
                                      normal_agreement=normal_agreement, **colours)
    return fill_unknown(texture, known, faces, corner_uvs, len(vertices), fill, laplacian), known, source
