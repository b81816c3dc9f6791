"""Signed distance grids as registration targets: read / write the ``.npz`` grid format,
turn a triangle mesh into a grid, and a grid back into a mesh (for fitting and reports).

Grid file (``.npz``): ``values`` (X, Y, Z) float signed distance in metres, negative
inside, Z up, in the body's frame; plus either ``bounds`` (2, 3) = the positions of
``values[0, 0, 0]`` and ``values[-1, -1, -1]`` (grid points, not cell faces; the spacing
must be the same on all axes) or ``origin`` (3,) = position of ``values[0, 0, 0]`` with
``voxel_size`` (scalar metres); and the format's name ``format`` = "shert-sdf-grid" with
``format_version`` = 1 (``formats.SDF_GRID``: written by ``save_sdf_npz``; a grid file without
them, as other tools write it, is read as version 1).

Pure numpy / scipy / embreex / scikit-image; never imports bpy.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..registration.targets import MeshTarget, SDFGrid
from .formats import SDF_GRID


class SDFError(ValueError):
    """An SDF grid cannot be used (message says what to fix)."""


def load_sdf_npz(path: str | Path) -> SDFGrid:
    """Read a grid file (see the module docstring) into an ``SDFGrid``."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError) as exc:
        raise SDFError(f"cannot read SDF grid {path}: {exc}") from None
    SDF_GRID.check_npz(arrays, f"SDF grid {path.name}", SDFError)
    values = arrays.get("values")
    if values is None or values.ndim != 3 or min(values.shape) < 2:
        raise SDFError(f"SDF grid {path.name}: needs 'values' of shape (X, Y, Z), each >= 2")
    if not np.isfinite(values).all():
        raise SDFError(f"SDF grid {path.name}: 'values' has NaN or infinite entries")
    if not (values < 0).any() or not (values > 0).any():
        raise SDFError(f"SDF grid {path.name}: no sign change (negative inside, positive outside): no surface")
    shape = np.array(values.shape, np.float64)
    if "bounds" in arrays:
        bounds = arrays["bounds"].astype(np.float64).reshape(2, 3)
        steps = (bounds[1] - bounds[0]) / (shape - 1)
        if (steps <= 0).any() or np.ptp(steps) > 1e-3 * steps.max():
            raise SDFError(f"SDF grid {path.name}: 'bounds' give spacings {np.round(steps, 6).tolist()}: "
                           "the grid must be regular (one voxel size on all axes) with bounds[1] > bounds[0]")
        origin, spacing = bounds[0], float(steps.mean())
    elif "origin" in arrays and ("voxel_size" in arrays or "spacing" in arrays):
        origin = arrays["origin"].astype(np.float64).reshape(3)
        spacing = float(np.asarray(arrays.get("voxel_size", arrays.get("spacing"))).reshape(-1)[0])
        if not spacing > 0:
            raise SDFError(f"SDF grid {path.name}: voxel_size must be > 0")
    else:
        raise SDFError(f"SDF grid {path.name}: give 'bounds' (2, 3) or 'origin' (3,) and 'voxel_size'")
    return SDFGrid(values, origin, spacing)


def save_sdf_npz(path: str | Path, grid: SDFGrid) -> None:
    """Write ``grid`` in the format ``load_sdf_npz`` reads (origin + voxel_size, format and version)."""
    np.savez_compressed(path, **SDF_GRID.npz_header(), values=grid.values, origin=grid.origin,
                        voxel_size=np.float64(grid.spacing))


def grid_points(origin: np.ndarray, spacing: float, shape) -> list[np.ndarray]:
    """The three axis coordinate vectors of a grid (metres)."""
    return [origin[i] + spacing * np.arange(shape[i]) for i in range(3)]


def _crossings_below(target: MeshTarget, axes: list[np.ndarray], axis: int, max_layers: int) -> np.ndarray:
    """(X, Y, Z) int: per grid point, how many surface crossings a ray along +``axis``
    from below the grid passes before reaching it (repeated casts on the mesh's ``target``,
    all columns at once)."""
    o_ax = [a for a in range(3) if a != axis]
    u, v = np.meshgrid(axes[o_ax[0]], axes[o_ax[1]], indexing="ij")
    n_col = u.size
    start = axes[axis][0] - 1.0
    origins = np.zeros((n_col, 3), np.float32)
    origins[:, o_ax[0]], origins[:, o_ax[1]], origins[:, axis] = u.ravel(), v.ravel(), start
    direction = np.zeros((n_col, 3), np.float32)
    direction[:, axis] = 1.0
    pos = np.full((n_col, max_layers), np.inf)
    alive = np.arange(n_col)
    offset = np.zeros(n_col)
    used = 0
    for layer in range(max_layers):
        o = origins[alive].copy()
        o[:, axis] += offset[alive]
        tfar, face, _ = target.cast(o, direction[alive])
        ok = face >= 0
        alive = alive[ok]
        if not len(alive):
            break
        t = offset[alive] + tfar[ok].astype(np.float64)
        pos[alive, layer] = start + t
        offset[alive] = t + 1e-6
        used = layer + 1
    coords = axes[axis]
    count = np.zeros((n_col, len(coords)), np.int8)
    for layer in range(used):  # a few layers: loop over layers, arrays over points
        count += pos[:, layer, None] < coords[None, :]
    count = count.reshape(len(axes[o_ax[0]]), len(axes[o_ax[1]]), len(coords))
    order = np.argsort([o_ax[0], o_ax[1], axis])
    return np.transpose(count, order)


def mesh_to_sdf(vertices: np.ndarray, faces: np.ndarray, voxel_size: float = 0.005, margin: float = 0.12,
                band_voxels: float = 2.0, max_layers: int = 32) -> SDFGrid:
    """Signed distance grid of a triangle mesh (V, 3) metres / (F, 3).

    Sign: inside where the parity of ray crossings is odd along at least two of the three
    axes (Embree; a vote that tolerates small holes of an open scan). Magnitude: exact
    point-triangle distance (to the nearest of the 6 triangles with the nearest centroids)
    within ``band_voxels`` of the surface, the Euclidean distance
    transform of the surface voxels beyond (only the zero crossing and its neighbourhood
    matter to ray marching). ``margin`` (m) pads the mesh's bounding box; keep it >= the
    SNS query range. Returns an ``SDFGrid`` of spacing ``voxel_size``.
    """
    from scipy import ndimage

    from ..metrics.measures import sample_surface

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    lo = v.min(axis=0) - margin - 0.37 * voxel_size  # odd offset: grid rays miss mesh edges
    shape = np.ceil((v.max(axis=0) + margin - lo) / voxel_size).astype(int) + 1
    axes = grid_points(lo, voxel_size, shape)
    target = MeshTarget(v, f)
    votes = sum(_crossings_below(target, axes, a, max_layers) % 2 for a in range(3))
    inside = votes >= 2

    n_samples = int(4 * np.ceil(_area(v, f) / voxel_size ** 2))
    pts, _ = sample_surface(v, f, max(n_samples, 1000))
    seed = np.zeros(shape, bool)
    ijk = np.clip(np.rint((pts - lo) / voxel_size).astype(np.int64), 0, shape - 1)
    seed[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    dist = ndimage.distance_transform_edt(~seed) * voxel_size
    band = dist <= band_voxels * voxel_size
    idx = np.flatnonzero(band)
    i, j, k = np.unravel_index(idx, shape)
    q = np.stack([axes[0][i], axes[1][j], axes[2][k]], axis=1)
    exact = _near_distance(q, v, f)
    dist = np.maximum(dist, band_voxels * voxel_size).ravel()
    dist[idx] = exact
    values = np.where(inside.ravel(), -dist, dist).reshape(shape)
    return SDFGrid(values.astype(np.float32), lo, voxel_size)


def _near_distance(points: np.ndarray, v: np.ndarray, f: np.ndarray, k: int = 6, chunk: int = 200_000
                   ) -> np.ndarray:
    """(K,) distance from points (K, 3) to the nearest of the ``k`` triangles whose centroids
    are nearest (exact for points near a mesh of regular triangles; what a surface band needs)."""
    from scipy.spatial import cKDTree

    from ..metrics.measures import point_triangle_closest

    tri = v[f]
    _, cand = cKDTree(tri.mean(axis=1)).query(points, k=k, workers=-1)
    out = np.empty(len(points))
    for a in range(0, len(points), chunk):
        p, c = points[a:a + chunk, None, :], cand[a:a + chunk]
        _, d2 = point_triangle_closest(p, tri[c, 0], tri[c, 1], tri[c, 2])
        out[a:a + chunk] = np.sqrt(d2.min(axis=1))
    return out


def _area(v: np.ndarray, f: np.ndarray) -> float:
    return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


def sdf_to_mesh(grid: SDFGrid) -> tuple[np.ndarray, np.ndarray]:
    """The zero level set of ``grid`` as a mesh (marching cubes): V (N, 3) float64 metres,
    F (M, 3) int64, counter-clockwise seen from outside (SDF increasing outward)."""
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(grid.values, 0.0, spacing=(grid.spacing,) * 3, allow_degenerate=False)
    verts = verts.astype(np.float64) + grid.origin
    faces = faces.astype(np.int64)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:  # negative volume: inward winding
        faces = faces[:, ::-1].copy()
    return verts, faces
