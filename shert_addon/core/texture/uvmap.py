"""UV position maps: rasterise per-vertex / per-corner values into UV space and back.

Conventions
-----------
* ``faces`` (M, 3) int vertex indices; ``corner_uvs`` (M, 3, 2) float UVs per face
  corner (seams allowed: one vertex may carry several UVs), V axis up (v = 0 is
  the bottom of the texture).
* Images are arrays (R, R, C) (or (H, W, C) for lookups), **row 0 is the TOP** of
  the texture (v = 1).  Texel (row, col) has its centre at
  ``u = (col + 0.5) / W``, ``v = 1 - (row + 0.5) / H``; equivalently a UV maps to
  continuous texel coordinates ``col = u * W - 0.5``, ``row = (1 - v) * H - 0.5``.
  The Blender adapter flips rows when writing Blender images (whose row 0 is
  the bottom).
* Barycentrics (R, R, 3) weight the three corners of the covering face; empty
  texels have ``face_id == -1`` and zero barycentrics.
"""
from __future__ import annotations

import hashlib
import threading
import weakref
from collections import OrderedDict

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from ..cache import cache_dir, load_arrays, save_arrays
from ..mesh_ops import face_components

_CHUNK = 1 << 21          # candidate texels processed per vectorised chunk
_CACHE_SIZE = 4
_RASTER_CACHE: "OrderedDict[tuple, UVRaster]" = OrderedDict()


# ----------------------------------------------------------------------------
# rasterisation
# ----------------------------------------------------------------------------
def uv_to_texel(uv: np.ndarray, height: int, width: int | None = None) -> np.ndarray:
    """(..., 2) UVs -> (..., 2) continuous (col, row) texel coordinates (centres at integers)."""
    width = height if width is None else width
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([uv[..., 0] * width - 0.5, (1.0 - uv[..., 1]) * height - 0.5], axis=-1)


def _face_setup(pix: np.ndarray, resolution: int, tol: float):
    """Per-face bounding boxes (clipped, inclusive) and edge distance planes.

    ``pix`` (M, 3, 2) texel coordinates (col, row).  Returns ``lo`` (M, 2)
    int64 first (col, row) of the box, ``size`` (M, 2) int64 box extent (0 for
    degenerate / off-texture faces), ``planes`` (M, 3, 3): signed texel
    distance to the edge opposite corner i (positive inside) is
    ``planes[:, i] @ (col - lo_col, row - lo_row, 1)``, and ``heights`` (M, 3)
    the distance of corner i to that edge (barycentric = distance / height).
    """
    lo = _box_lo(pix, resolution, tol)
    local = pix - lo[:, None, :]
    a, b = local[:, [1, 2, 0]], local[:, [2, 0, 1]]
    e = b - a
    length = np.maximum(np.linalg.norm(e, axis=2), 1e-300)
    det = (local[:, 1, 0] - local[:, 0, 0]) * (local[:, 2, 1] - local[:, 0, 1]) \
        - (local[:, 1, 1] - local[:, 0, 1]) * (local[:, 2, 0] - local[:, 0, 0])
    sign = np.where(det < 0, -1.0, 1.0)[:, None] / length
    planes = np.stack([-e[..., 1] * sign, e[..., 0] * sign,
                       (e[..., 1] * a[..., 0] - e[..., 0] * a[..., 1]) * sign], axis=2)
    hi = np.clip(np.floor(pix.max(axis=1) + tol), -1, resolution - 1).astype(np.int64)
    size = np.maximum(hi - lo + 1, 0)
    size[np.abs(det) < 1e-12] = 0
    heights = np.abs(det)[:, None] / length
    return lo, size, planes, heights


def _box_lo(pix: np.ndarray, resolution: int, tol: float) -> np.ndarray:
    """(M, 2) int64 first texel (col, row) whose centre can be inside each face's box."""
    return np.clip(np.ceil(pix.min(axis=1) - tol), 0, resolution).astype(np.int64)


def _chunk_bounds(counts: np.ndarray, chunk: int) -> np.ndarray:
    """Face index boundaries (K+1,) splitting faces into runs of about ``chunk`` candidates."""
    block = (np.cumsum(counts) - counts) // chunk
    inner = np.flatnonzero(np.diff(block)) + 1
    return np.concatenate([[0], inner, [counts.size]]).astype(np.int64)


def _candidates(f0: int, f1: int, lo, size, planes, heights, resolution: int, tol: float):
    """Inside test of every candidate texel of faces ``f0:f1``.

    Returns hits: flat texel index (T,) int64, face (T,) int64, barycentrics
    (T, 3) float32 (clipped to >= 0 and renormalised), score (T,) signed texel
    distance to the nearest edge (larger = deeper inside).
    """
    w, h = size[f0:f1, 0], size[f0:f1, 1]
    n = w * h
    face = np.repeat(np.arange(f0, f1), n)
    k = np.arange(face.size) - np.repeat(np.cumsum(n) - n, n)
    r, c = np.divmod(k, np.repeat(w, n))
    p = planes[face]                                              # (T, 3, 3)
    dist = p[..., 0] * c[:, None] + p[..., 1] * r[:, None] + p[..., 2]
    score = dist.min(axis=1)
    keep = score >= -tol
    face, score = face[keep], score[keep]
    bary = np.maximum(dist[keep], 0.0) / heights[face]
    bary /= bary.sum(axis=1, keepdims=True)
    texel = (lo[face, 1] + r[keep]) * resolution + lo[face, 0] + c[keep]
    return texel, face, bary.astype(np.float32), score


def _resolve(texel, face, bary, score, best_face, best_bary, best_score) -> None:
    """Write hits into the flat best_* buffers; highest score wins, ties -> lowest face.

    Hits arrive face-ascending and earlier chunks hold lower faces, so strict
    ``>`` against the buffer keeps the lowest face on ties.
    """
    shared = np.bincount(texel, minlength=best_face.size)[texel] > 1
    order = np.lexsort((face[shared], -score[shared], texel[shared]))
    multi = np.flatnonzero(shared)[order]
    first = np.ones(multi.size, dtype=bool)
    first[1:] = texel[multi[1:]] != texel[multi[:-1]]
    pick = np.concatenate([np.flatnonzero(~shared), multi[first]])
    texel, face, bary, score = texel[pick], face[pick], bary[pick], score[pick]
    win = score > best_score[texel]
    t = texel[win]
    best_face[t], best_bary[t], best_score[t] = face[win], bary[win], score[win]


def rasterize_face_ids(corner_uvs: np.ndarray, resolution: int, tol: float = 1e-6
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise UV triangles: which face covers each texel centre.

    ``corner_uvs`` (M, 3, 2).  A texel is covered when its centre lies inside a
    triangle or within ``tol`` texels of it (so shared edges never crack).
    Overlaps: the face whose nearest edge is farthest from the centre (in
    texels) wins, ties go to the lowest face index.  Degenerate (zero UV area)
    faces cover nothing.  Returns ``face_id`` (R, R) int32 (-1 empty) and
    ``barycentrics`` (R, R, 3) float32 (corner weights, zeros where empty).
    """
    pix = uv_to_texel(np.asarray(corner_uvs, dtype=np.float64).reshape(-1, 3, 2), resolution)
    lo, size, planes, heights = _face_setup(pix, resolution, tol)
    n_tex = resolution * resolution
    best_face = np.full(n_tex, -1, dtype=np.int64)
    best_bary = np.zeros((n_tex, 3), dtype=np.float32)
    best_score = np.full(n_tex, -np.inf)
    bounds = _chunk_bounds(size[:, 0] * size[:, 1], _CHUNK)
    for f0, f1 in zip(bounds[:-1], bounds[1:]):
        if f1 <= f0:
            continue
        hits = _candidates(f0, f1, lo, size, planes, heights, resolution, tol)
        _resolve(*hits, best_face, best_bary, best_score)
    return (best_face.reshape(resolution, resolution).astype(np.int32),
            best_bary.reshape(resolution, resolution, 3))


def _digest(array: np.ndarray) -> tuple:
    """Hashable content key of an array (dtype, shape, blake2b of its bytes)."""
    a = np.ascontiguousarray(array)
    return a.dtype.str, a.shape, hashlib.blake2b(a.tobytes(), digest_size=16).hexdigest()


_DISK_CACHE_MIN_FACES = 50_000  # small layouts rasterise faster than they load


class UVRaster:
    """One rasterisation of a UV layout, reused by every map of that layout.

    Attributes: ``resolution`` R, ``face_id`` (R, R) int32 (-1 empty),
    ``barycentrics`` (R, R, 3) float32, ``mask`` (R, R) bool covered texels,
    ``texels`` (T,) int64 flat row-major indices of covered texels,
    ``texel_faces`` (T,) int64 and ``texel_bary`` (T, 3) float32 their face and
    weights.  Build with :meth:`from_uvs` (memoised) or directly.
    """

    def __init__(self, face_id: np.ndarray, barycentrics: np.ndarray):
        self.face_id = face_id
        self.barycentrics = barycentrics
        self.resolution = int(face_id.shape[0])
        self.mask = face_id >= 0
        self.texels = np.flatnonzero(self.mask)
        self.texel_faces = face_id.reshape(-1)[self.texels].astype(np.int64)
        self.texel_bary = barycentrics.reshape(-1, 3)[self.texels]
        self._islands: tuple | None = None
        self._outside: tuple | None = None
        self._memo: dict[str, tuple] = {}
        self.cache_path = None  # its .npz under cache_dir() when cached on disk (from_uvs)

    def memo(self, name: str, arrays: tuple, compute):
        """``compute()``, memoised here under ``name`` for the same array objects ``arrays``
        (a sub-template's faces and UVs, taken as read-only: compared by identity, not
        content); other arrays recompute and replace it."""
        held = self._memo.get(name)
        if held is not None and len(held[0]) == len(arrays) and all(r() is a for r, a in zip(held[0], arrays)):
            return held[1]
        value = compute()
        try:
            self._memo[name] = (tuple(weakref.ref(a) for a in arrays), value)
        except TypeError:  # not referenceable (lists): not memoised
            pass
        return value

    def bary_columns(self) -> np.ndarray:
        """(3, T) float32 ``texel_bary`` as contiguous columns (memoised)."""
        return self.memo("bary_columns", (), lambda: np.ascontiguousarray(self.texel_bary.T, dtype=np.float32))

    def interpolate(self, faces: np.ndarray, values: np.ndarray) -> np.ndarray:
        """(T, C) per-vertex ``values`` (N, C) interpolated at every covered texel over its
        face (``faces`` (M, 3)), in ``values``' dtype, one coordinate column at a time."""
        ci, w = self.corner_vertices(faces), self.bary_columns()
        values = np.asarray(values)
        w = w if values.dtype == np.float32 else w.astype(values.dtype)
        out = np.empty((len(self.texels), values.shape[1]), values.dtype)
        for c in range(values.shape[1]):
            col = np.ascontiguousarray(values[:, c])
            out[:, c] = w[0] * col[ci[0]] + w[1] * col[ci[1]] + w[2] * col[ci[2]]
        return out

    def corner_vertices(self, faces: np.ndarray) -> np.ndarray:
        """(3, T) int32: the three vertices of each covered texel's face (``faces`` (M, 3))."""
        return self.memo("corner_vertices", (faces,),
                         lambda: np.ascontiguousarray(np.asarray(faces)[self.texel_faces].T, dtype=np.int32))

    def vertex_weights(self, faces: np.ndarray, n_vertices: int):
        """(N, T) float64 sparse: texel t's barycentric weight on each vertex of its face, so
        ``W @ x`` (T,) sums texel values onto vertices."""
        def build():  # column t holds texel t's three corners: CSC straight from the arrays, no sort
            t = len(self.texels)
            return sp.csc_matrix((self.texel_bary.astype(np.float64).reshape(-1),
                                  self.corner_vertices(faces).T.reshape(-1), np.arange(0, 3 * t + 1, 3)),
                                 shape=(int(n_vertices), t))
        return self.memo(f"vertex_weights_{int(n_vertices)}", (faces,), build)

    def vertex_weight_totals(self, faces: np.ndarray, n_vertices: int) -> np.ndarray:
        """(N,) float64: the summed texel weight of each vertex (row sums of ``vertex_weights``)."""
        return self.memo(f"vertex_weight_totals_{int(n_vertices)}", (faces,),
                         lambda: np.asarray(self.vertex_weights(faces, n_vertices).sum(axis=1)).ravel())

    def islands(self, faces: np.ndarray, corner_uvs: np.ndarray) -> np.ndarray:
        """(M,) :func:`uv_islands` labels, memoised for the last (faces, corner_uvs) here,
        and by content in memory and (large layouts) on disk: ``cached_uv_islands``."""
        if self._islands is not None and self._islands[2]() is faces and self._islands[3]() is corner_uvs:
            return self._islands[1]  # the same array objects as last time (taken as read-only): no hashing
        key = tuple(_digest(a) for a in (faces, corner_uvs))
        if self._islands is None or self._islands[0] != key:
            labels = cached_uv_islands(faces, corner_uvs, key)
        else:
            labels = self._islands[1]
        try:
            self._islands = (key, labels, weakref.ref(faces), weakref.ref(corner_uvs))
        except TypeError:
            self._islands = (key, labels, lambda: None, lambda: None)
        return labels

    def outside_source(self) -> tuple[np.ndarray, np.ndarray]:
        """(texels outside every island (U,) int64 flat, the nearest covered texel of each
        (U,) int64 flat): what :func:`pad_islands` with ``n_pixels=None`` copies from, a
        function of ``mask`` alone (one distance transform of the atlas), computed once
        per raster."""
        if self._outside is None:
            path = None if self.cache_path is None else self.cache_path.with_name(self.cache_path.stem + "_outside.npz")
            z = load_arrays(path) if path is not None else None
            out = np.flatnonzero(~self.mask)
            if z is not None and z.get("source", np.zeros(0)).shape == out.shape:
                self._outside = (out, z["source"].astype(np.int64))
            elif not self.mask.any() or self.mask.all():
                self._outside = (np.zeros(0, np.int64), np.zeros(0, np.int64))
            else:
                _, (rows, cols) = ndimage.distance_transform_edt(~self.mask, return_indices=True)
                self._outside = (out, rows.reshape(-1)[out].astype(np.int64) * self.resolution
                                 + cols.reshape(-1)[out])
                if path is not None:
                    save_arrays(path, source=self._outside[1].astype(np.int32))
        return self._outside

    @classmethod
    def from_uvs(cls, corner_uvs: np.ndarray, resolution: int, use_cache: bool = True) -> "UVRaster":
        """Rasterise ``corner_uvs`` (M, 3, 2) at ``resolution``; memoised on (UV bytes, R) in
        memory and, for large layouts, on disk under ``cache.cache_dir()`` (thread-safe: a
        texture's lookup may be prepared in a background thread)."""
        with _RASTER_LOCK:
            return cls._from_uvs(corner_uvs, resolution, use_cache)

    @classmethod
    def _from_uvs(cls, corner_uvs: np.ndarray, resolution: int, use_cache: bool) -> "UVRaster":
        same = _RASTER_BY_ARRAY.get((id(corner_uvs), int(resolution)))
        if use_cache and same is not None and same[0]() is corner_uvs and same[1] in _RASTER_CACHE:
            _RASTER_CACHE.move_to_end(same[1])  # the very array of a recent call: no conversion, no hash
            return _RASTER_CACHE[same[1]]
        given = np.asarray(corner_uvs)
        # keyed on the float32 or float64 bytes as given (no float64 copy of float32 UVs to hash)
        key = (_digest(given if given.dtype in (np.float32, np.float64) else given.astype(np.float64)),
               int(resolution))
        if use_cache:
            _remember_array(corner_uvs, int(resolution), key)
        if use_cache and key in _RASTER_CACHE:
            _RASTER_CACHE.move_to_end(key)
            return _RASTER_CACHE[key]
        path = cache_dir() / f"uvraster_{key[0][2]}_{int(resolution)}.npz"
        on_disk = use_cache and len(given) >= _DISK_CACHE_MIN_FACES
        z = load_arrays(path) if on_disk else None
        if z is not None:
            raster = cls(z["face_id"], z["barycentrics"])
        else:
            raster = cls(*rasterize_face_ids(np.asarray(given, dtype=np.float64), resolution))
            if on_disk:
                save_arrays(path, face_id=raster.face_id, barycentrics=raster.barycentrics)
        raster.cache_path = path if on_disk else None
        if use_cache:
            _RASTER_CACHE[key] = raster
            while len(_RASTER_CACHE) > _CACHE_SIZE:
                _RASTER_CACHE.popitem(last=False)
        return raster


_RASTER_LOCK = threading.RLock()
_RASTER_BY_ARRAY: dict[tuple, tuple] = {}  # (id(corner_uvs), R) -> (weak reference, _RASTER_CACHE key)


def _remember_array(array, resolution: int, key: tuple) -> None:
    """Let a later ``from_uvs`` call with this same array object (a sub-template's UVs, taken
    as read-only) skip the float64 copy and the hash (~0.1 s for the anny sub-template)."""
    for k in [k for k, (ref, _) in _RASTER_BY_ARRAY.items() if ref() is None]:
        del _RASTER_BY_ARRAY[k]
    try:
        _RASTER_BY_ARRAY[(id(array), resolution)] = (weakref.ref(array), key)
    except TypeError:  # lists and other non-referenceable inputs: hashed every time
        pass


def clear_raster_cache() -> None:
    """Drop every memoised :class:`UVRaster` and UV island labelling."""
    _RASTER_CACHE.clear()
    _RASTER_BY_ARRAY.clear()
    _ISLAND_CACHE.clear()


_ISLAND_CACHE: "OrderedDict[tuple, np.ndarray]" = OrderedDict()


def cached_uv_islands(faces: np.ndarray, corner_uvs: np.ndarray, key: tuple | None = None,
                      use_cache: bool = True) -> np.ndarray:
    """:func:`uv_islands` memoised on the content of (faces, corner_uvs) (``key``: their
    ``_digest`` pair when the caller has it) in memory and, for layouts of at least
    ``_DISK_CACHE_MIN_FACES`` faces, on disk under ``cache.cache_dir()`` (the anny
    sub-template: 0.5-1.2 s to label, a few ms to load)."""
    key = key or tuple(_digest(a) for a in (faces, corner_uvs))
    if use_cache and key in _ISLAND_CACHE:
        _ISLAND_CACHE.move_to_end(key)
        return _ISLAND_CACHE[key]
    on_disk = use_cache and len(faces) >= _DISK_CACHE_MIN_FACES
    path = cache_dir() / f"uvislands_{key[0][2]}_{key[1][2]}.npz"
    z = load_arrays(path) if on_disk else None
    labels = z["labels"] if z is not None and z.get("labels", np.zeros(0)).shape == (len(faces),) else None
    if labels is None:
        labels = uv_islands(faces, corner_uvs)
        if on_disk:
            save_arrays(path, labels=labels)
    if use_cache:
        _ISLAND_CACHE[key] = labels
        while len(_ISLAND_CACHE) > _CACHE_SIZE:
            _ISLAND_CACHE.popitem(last=False)
    return labels


# ----------------------------------------------------------------------------
# maps
# ----------------------------------------------------------------------------
def _corner_values(values: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M, 3, C) corner values from per-vertex (N,) / (N, C) or per-corner (M, 3, C) values."""
    values = np.asarray(values)
    if values.ndim == 3:
        if values.shape[:2] != faces.shape:
            raise ValueError(f"per-corner values {values.shape} do not match faces {faces.shape}")
        return values
    values = values.reshape(values.shape[0], -1)
    return values[faces]


def rasterize(values: np.ndarray, faces: np.ndarray, raster: UVRaster
              ) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric UV map of per-vertex (N,)/(N, C) or per-corner (M, 3, C) values.

    Returns ``image`` (R, R, C) float32 (C = 1 for (N,) input; zeros where
    empty) and ``mask`` (R, R) bool covered texels.
    """
    corner = _corner_values(values, np.asarray(faces))
    R, C = raster.resolution, corner.shape[2]
    picked = corner[raster.texel_faces].astype(np.float64)               # (T, 3, C)
    texel_values = np.einsum("tk,tkc->tc", raster.texel_bary.astype(np.float64), picked)
    image = np.zeros((R * R, C), dtype=np.float32)
    image[raster.texels] = texel_values
    return image.reshape(R, R, C), raster.mask.copy()


def rasterize_vertex_mask(mask: np.ndarray, faces: np.ndarray, raster: UVRaster,
                          threshold: float | None = 0.5) -> np.ndarray:
    """UV image of a per-vertex bool mask (N,), interpolated over faces.

    The mask is rasterised as 0/1 barycentric weights: a texel's value is the
    summed weight of its face's masked corners (1 inside faces whose three
    vertices are masked, fading to 0 towards unmasked vertices, 0 on empty
    texels).  ``threshold=None`` returns that (R, R) float32 image; otherwise
    the (R, R) bool image ``value >= threshold`` (default 0.5: the texels
    nearer to masked than to unmasked corners).
    """
    image, _ = rasterize(np.asarray(mask, dtype=np.float32), faces, raster)
    value = image[..., 0]
    return value if threshold is None else value >= threshold


def pad_islands(image: np.ndarray, mask: np.ndarray, n_pixels: float | None = 2
                ) -> tuple[np.ndarray, np.ndarray]:
    """Fill empty texels near islands with the value of the nearest covered texel.

    ``image`` (H, W) or (H, W, C), ``mask`` (H, W) bool covered texels.  Empty
    texels whose Euclidean distance (in texels) to the nearest covered texel is
    ``<= n_pixels`` are filled; ``n_pixels=None`` fills every texel (textures).
    Nearest-texel ties follow scipy's ``distance_transform_edt``.  Returns the
    padded copy and its (H, W) bool mask.  With no covered texel, returns copies.
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any() or mask.all():
        return image.copy(), mask.copy()
    dist, (rows, cols) = ndimage.distance_transform_edt(~mask, return_indices=True)
    fill = ~mask if n_pixels is None else (~mask) & (dist <= n_pixels)
    out = image.copy()
    out[fill] = image[rows[fill], cols[fill]]
    return out, mask | fill


def dilate_pixel_mask(mask: np.ndarray, n_pixels: float) -> np.ndarray:
    """(H, W) bool mask grown by a Euclidean disc of radius ``n_pixels`` texels."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any() or n_pixels < 0:
        return mask.copy() if n_pixels >= 0 else np.zeros_like(mask)
    if n_pixels < _DISC_DILATION_MAX:
        # the same set: a texel is within n of a masked one iff one lies at an offset of the
        # disc {(i, j): i^2 + j^2 <= n^2}; dilating by it is ~10x cheaper than the transform
        r = int(np.floor(n_pixels))
        i, j = np.mgrid[-r:r + 1, -r:r + 1]
        return ndimage.binary_dilation(mask, structure=i * i + j * j <= n_pixels * n_pixels)
    return ndimage.distance_transform_edt(~mask) <= n_pixels


_DISC_DILATION_MAX = 4.0  # radii (texels) below which dilate_pixel_mask dilates by a disc


# ----------------------------------------------------------------------------
# lookups
# ----------------------------------------------------------------------------
def _bilinear_taps(height: int, width: int, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat texel indices (K, 4) int64 and weights (K, 4) float64 of bilinear lookups at uv (K, 2)."""
    xy = uv_to_texel(np.asarray(uv).reshape(-1, 2), height, width)
    x = np.clip(xy[:, 0], 0.0, width - 1)
    y = np.clip(xy[:, 1], 0.0, height - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), width - 1)
    y0 = np.minimum(np.floor(y).astype(np.int64), height - 1)
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    fx, fy = x - x0, y - y0
    idx = np.stack([y0 * width + x0, y0 * width + x1, y1 * width + x0, y1 * width + x1], axis=1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    return idx, w


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookups of ``image`` (H, W, C) or (H, W) at ``uv`` (K, 2).

    Same texel convention as the module (row 0 = top, centres at half texels);
    coordinates are clamped to the outermost texel centres.  Returns (K, C)
    (or (K,) for a 2-D image) in the image's float dtype (float32 at least).
    """
    img = np.asarray(image)
    flat = img.reshape(img.shape[0] * img.shape[1], -1)
    idx, w = _bilinear_taps(img.shape[0], img.shape[1], uv)
    out = np.einsum("kt,ktc->kc", w, flat[idx]).astype(np.result_type(img.dtype, np.float32))
    return out if img.ndim == 3 else out[:, 0]


def uv_islands(faces: np.ndarray, corner_uvs: np.ndarray) -> np.ndarray:
    """(M,) int64 UV island label per face: faces joined by an edge with equal UVs at both ends.

    Corners are "the same UV vertex" when they share the vertex index and their
    UVs agree to about 1e-6.
    """
    faces = np.asarray(faces)
    q = np.round(np.asarray(corner_uvs, dtype=np.float64).reshape(-1, 2) * 2.0 ** 20).astype(np.int64)
    vid = faces.reshape(-1).astype(np.int64)
    order = np.lexsort((q[:, 1], q[:, 0], vid))
    new = np.ones(vid.size, dtype=bool)
    new[1:] = (np.diff(vid[order]) != 0) | np.any(np.diff(q[order], axis=0) != 0, axis=1)
    uv_vertex = np.empty(vid.size, dtype=np.int64)
    uv_vertex[order] = np.cumsum(new) - 1
    return face_components(uv_vertex.reshape(faces.shape))


def _island_corner_samples(image, faces, corner_uvs, raster):
    """Corner samples (3M, C) using only texels of each corner's own UV island, and validity (3M,).

    Weights of the 2x2 bilinear footprint are restricted to texels whose
    covering face lies in the corner's island and renormalised; a corner with
    no such texel is invalid and gets the plain bilinear value.
    """
    if raster.face_id.shape != image.shape[:2]:
        raise ValueError("raster resolution does not match the image")
    island = raster.islands(faces, corner_uvs)
    texel_island = np.where(raster.face_id >= 0, island[np.maximum(raster.face_id, 0)], -1).reshape(-1)
    idx, w = _bilinear_taps(image.shape[0], image.shape[1], np.asarray(corner_uvs).reshape(-1, 2))
    own = texel_island[idx] == np.repeat(island, 3)[:, None]
    w_own = w * own
    total = w_own.sum(axis=1)
    valid = total > 1e-6
    w = np.where(valid[:, None], w_own / np.maximum(total, 1e-12)[:, None], w)
    flat = np.asarray(image, dtype=np.float64).reshape(image.shape[0] * image.shape[1], -1)
    return np.einsum("kt,ktc->kc", w, flat[idx]), valid


def resample_to_vertices(image: np.ndarray, faces: np.ndarray, corner_uvs: np.ndarray,
                         n_vertices: int, raster: UVRaster | None = None) -> np.ndarray:
    """Per-vertex values (N, C) float64 read back from a UV map (H, W, C) or (H, W).

    Samples bilinearly at every corner UV, then averages each vertex over all
    its corners (so a seam vertex averages its UV copies, each weighted by its
    number of corners).  Vertices referenced by no face get 0.  A 2-D image
    gives (N,).  Without ``raster``, pad the map first (:func:`pad_islands`)
    so lookups near island borders do not read empty texels; padding copies
    the *nearest* island, which in a tightly packed atlas may be another body
    part.  With ``raster`` (the :class:`UVRaster` the map was made with)
    lookups only use texels of the corner's own UV island, and corners whose
    footprint holds none (acute UV tips) are left out of the vertex average
    unless all of that vertex's corners are.
    """
    img = np.asarray(image)
    faces = np.asarray(faces)
    flat_faces = faces.reshape(-1)
    if raster is None:
        samples = sample_bilinear(img, np.asarray(corner_uvs).reshape(-1, 2)).astype(np.float64)
        weight = np.ones(flat_faces.size)
    else:
        samples, valid = _island_corner_samples(img, faces, corner_uvs, raster)
        n_valid = np.bincount(flat_faces, weights=valid, minlength=n_vertices)
        weight = (valid | (n_valid[flat_faces] == 0)).astype(np.float64)
    samples = samples.reshape(flat_faces.size, -1)
    counts = np.bincount(flat_faces, weights=weight, minlength=n_vertices)
    sums = np.stack([np.bincount(flat_faces, weights=samples[:, c] * weight, minlength=n_vertices)
                     for c in range(samples.shape[1])], axis=1)
    out = sums / np.maximum(counts, 1e-12)[:, None]
    return out if img.ndim == 3 else out[:, 0]
