"""Virtual scanner: realistic synthetic scans of a body mesh.

A ring of perspective depth cameras renders the body with Embree, the noisy
depth maps are fused into a truncated signed distance field (TSDF) and the zero
level set is extracted with marching cubes.  Voxels no camera observed produce
no surface, so holes appear where a real scanner cannot see (soles, armpits,
crotch).  Also: clothing-like displacement, a procedural clothing colour, rigid
transforms, and an analytic stick-figure test body.

Conventions: metres, Z up, body facing -Y, vertices (N, 3), faces (M, 3)
counter-clockwise seen from outside.  Cameras use the OpenCV frame (x right,
y down, z forward); ``rotation`` maps world to camera: p_cam = R (p - c).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ..core import mesh_ops
from ..core.registration.targets import MeshTarget

# Triangles per (area / voxel^2) of marching cubes on a body-like surface,
# calibrated on the stick figure (see voxel_size_for_triangles).
TRIANGLES_PER_AREA_VOXEL = 2.75


# --------------------------------------------------------------------------
# Implicit test bodies
# --------------------------------------------------------------------------

def implicit_mesh(sdf, lower, upper, resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed mesh of the zero level set of ``sdf`` ((K, 3) -> (K,), negative inside)
    sampled on a grid of spacing ``resolution`` (m) over the box [lower, upper].
    Returns V (N, 3) float64 and F (M, 3) int64, outward oriented."""
    from skimage.measure import marching_cubes

    lower = np.asarray(lower, float) - 2 * resolution
    upper = np.asarray(upper, float) + 2 * resolution
    # odd offset so grid points never lie exactly on flat parts of the surface
    lower = lower - 0.37 * resolution
    shape = np.ceil((upper - lower) / resolution).astype(int) + 1
    axes = [lower[i] + resolution * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    values = sdf(grid).reshape(shape).astype(np.float32)
    verts, faces, _, _ = marching_cubes(values, 0.0, spacing=(resolution,) * 3,
                                        allow_degenerate=False)
    verts = verts.astype(np.float64) + lower
    return verts, orient_outward(verts, faces.astype(np.int64))


def _capsule_sdf(points: np.ndarray, a, b, radius: float, scale=(1.0, 1.0, 1.0)) -> np.ndarray:
    """(K,) signed distance to the capsule a-b (radius m), optionally in axis-scaled space."""
    s = np.asarray(scale, float)
    p, a, b = points * s, np.asarray(a, float) * s, np.asarray(b, float) * s
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-20), 0.0, 1.0)
    return np.linalg.norm(p - a - t[:, None] * ab, axis=1) - radius


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum with blend radius k (m)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _stick_figure_capsules() -> list[tuple]:
    """(a, b, radius, scale) of the stick-figure capsules, 1.73 m tall, A-pose."""
    parts = [((0, 0, 0.97), (0, 0, 1.30), 0.13, (0.75, 1.0, 1.0)),      # torso
             ((-0.09, 0, 0.92), (0.09, 0, 0.92), 0.11, (1, 1.1, 1)),     # pelvis
             ((-0.17, 0, 1.38), (0.17, 0, 1.38), 0.06, (1, 1, 1)),       # shoulders
             ((0, 0, 1.38), (0, 0, 1.52), 0.05, (1, 1, 1)),              # neck
             ((0, -0.01, 1.62), (0, -0.01, 1.63), 0.105, (1, 1, 0.9))]   # head
    for sx in (-1.0, 1.0):
        parts += [((sx * 0.19, 0, 1.40), (sx * 0.30, 0, 1.12), 0.045, (1, 1, 1)),   # upper arm
                  ((sx * 0.30, 0, 1.12), (sx * 0.38, -0.02, 0.87), 0.038, (1, 1, 1)),  # forearm
                  ((sx * 0.38, -0.02, 0.87), (sx * 0.40, -0.03, 0.79), 0.042, (1, 1, 1)),  # hand
                  ((sx * 0.10, 0, 0.90), (sx * 0.11, 0, 0.48), 0.07, (1, 1, 1)),    # thigh
                  ((sx * 0.11, 0, 0.48), (sx * 0.12, 0, 0.09), 0.05, (1, 1, 1)),    # shin
                  ((sx * 0.12, 0.03, 0.02), (sx * 0.13, -0.14, 0.02), 0.05, (1, 1, 1))]  # foot
    return parts


def stick_figure_sdf(points: np.ndarray) -> np.ndarray:
    """(K,) approximate signed distance (m) of the stick-figure test body at (K, 3)
    points: smooth union of capsules, cut flat by the floor z = 0 (flat soles)."""
    d = None
    for a, b, r, s in _stick_figure_capsules():
        c = _capsule_sdf(points, a, b, r, s)
        d = c if d is None else _smooth_min(d, c, 0.025)
    return np.maximum(d, -points[:, 2])


def stick_figure_mesh(resolution: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Closed human-like TEST body (1.73 m, A-pose, standing on z = 0 with flat soles,
    facing -Y) meshed at ``resolution`` m. Returns V (N, 3), F (M, 3)."""
    return implicit_mesh(stick_figure_sdf, (-0.5, -0.25, 0.0), (0.5, 0.2, 1.75), resolution)


# --------------------------------------------------------------------------
# Mesh helpers
# --------------------------------------------------------------------------

def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces (M, 3) flipped if needed so the signed volume about the centroid is positive
    (assumes the mesh is consistently oriented, possibly with holes)."""
    v = vertices[faces] - vertices.mean(axis=0)
    volume = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum()
    return faces[:, ::-1].copy() if volume < 0 else faces


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, min_area: float = 1e-12,
               min_component_fraction: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Drop degenerate faces (repeated index or area < min_area m^2), components with fewer
    than ``min_component_fraction`` of the largest one's faces, and unused vertices."""
    f = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])]
    f = f[mesh_ops.face_areas(vertices, f) > min_area]
    if len(f):
        labels = mesh_ops.face_components(f)
        counts = np.bincount(labels)
        f = f[counts[labels] >= min_component_fraction * counts.max()]
    used = mesh_ops.vertex_mask_from_faces(f, np.ones(len(f), bool), len(vertices))
    remap = np.cumsum(used) - 1
    return vertices[used], remap[f]


def apply_transform(vertices: np.ndarray, rotation=None, translation=None, scale: float = 1.0) -> np.ndarray:
    """(N, 3) points scale * R @ p + t (R (3, 3), t (3,), both optional)."""
    out = np.asarray(vertices, float) * scale
    if rotation is not None:
        out = out @ np.asarray(rotation, float).T
    if translation is not None:
        out = out + np.asarray(translation, float)
    return out


def random_rigid_transform(seed: int, max_angle_deg: float = 180.0,
                           max_translation: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Random rotation (3, 3) (axis uniform, angle <= max_angle_deg) and translation (3,) (m)."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(-max_angle_deg, max_angle_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    return rotation, rng.uniform(-max_translation, max_translation, size=3)


# --------------------------------------------------------------------------
# Clothing: displacement and colour
# --------------------------------------------------------------------------

def _fourier_field(points: np.ndarray, rng, n_waves: int, wavelengths) -> np.ndarray:
    """(K,) sum of random plane waves with wavelengths (m) in the given range, in [-1, 1]."""
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k = dirs * (2 * np.pi / rng.uniform(*wavelengths, size=n_waves))[:, None]
    phase = rng.uniform(0, 2 * np.pi, size=n_waves)
    return np.cos(points @ k.T + phase).sum(axis=1) / n_waves


def clothing_displacement(vertices: np.ndarray, faces: np.ndarray, seed: int = 0,
                          amplitude: float = 0.01, n_bumps: int = 30, n_waves: int = 12,
                          wavelengths=(0.15, 0.6), smooth_iterations: int = 10) -> np.ndarray:
    """(N,) smooth displacement (m) along vertex normals, in [0, amplitude]: low-frequency
    folds (random plane waves) plus loose-garment bulges (Gaussian bumps), smoothed with
    ``smooth_iterations`` Laplacian steps. Deterministic by seed.
    Ground-truth clothed surface: V + d[:, None] * mesh_ops.vertex_normals(V, F)."""
    rng = np.random.default_rng(seed)
    v = np.asarray(vertices, float)
    folds = 0.5 * (1 + _fourier_field(v, rng, n_waves, wavelengths))
    centres = v[rng.integers(0, len(v), size=n_bumps)]
    widths = rng.uniform(0.04, 0.15, size=n_bumps)
    heights = rng.uniform(0.3, 1.0, size=n_bumps)
    bumps = np.zeros(len(v))
    for c, w, h in zip(centres, widths, heights):  # loop over bumps; vectorised over vertices
        bumps += h * np.exp(-0.5 * ((v - c) ** 2).sum(axis=1) / w ** 2)
    d = 0.6 * folds + np.minimum(bumps, 1.0)
    d = mesh_ops.laplacian_smooth(d, mesh_ops.vertex_adjacency(faces, len(v)), smooth_iterations)
    d -= d.min()
    return amplitude * d / max(d.max(), 1e-12)


def clothing_colors(points: np.ndarray, z_range, seed: int = 0) -> np.ndarray:
    """(K, 3) float32 RGB in [0, 1] of a procedural outfit at (K, 3) points (m): shoes,
    striped trousers, patterned shirt and skin by height bands of the body spanning
    ``z_range`` = (z_min, z_max), plus smooth colour noise. A pure function of position,
    so ground truth and scan colours agree."""
    rng = np.random.default_rng(seed + 7919)
    p = np.asarray(points, float)
    t = (p[:, 2] - z_range[0]) / max(z_range[1] - z_range[0], 1e-9)
    palette = rng.uniform(0.15, 0.85, size=(4, 3))
    palette[3] = (0.87, 0.68, 0.56)  # skin
    band = np.digitize(t, [0.05, 0.48, 0.82])
    rgb = palette[band]
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * p[:, 2] / 0.04)
    checks = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * p[:, 0] / 0.05) * np.sin(2 * np.pi * p[:, 2] / 0.05))
    pattern = np.select([band == 1, band == 2], [stripes, checks], 0.0)
    rgb = rgb * (0.8 + 0.2 * pattern[:, None])
    rgb += 0.05 * _fourier_field(p, rng, 8, (0.05, 0.3))[:, None]
    return np.clip(rgb, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------
# Cameras and depth rendering
# --------------------------------------------------------------------------

@dataclass
class Camera:
    """Pinhole camera: position (3,) m, rotation (3, 3) world->camera (OpenCV axes),
    focal length and principal point in pixels, image width x height."""
    position: np.ndarray
    rotation: np.ndarray
    focal: float
    width: int
    height: int
    cx: float
    cy: float

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates u, v (K,) and depth z (K,) (m) of world points (K, 3)."""
        pc = (points - self.position.astype(points.dtype)) @ self.rotation.T.astype(points.dtype)
        z = pc[:, 2]
        zs = np.where(z > 1e-6, z, 1e-6)
        return self.focal * pc[:, 0] / zs + self.cx, self.focal * pc[:, 1] / zs + self.cy, z


def look_at(position, target) -> np.ndarray:
    """(3, 3) world->camera rotation looking from position at target, world Z up."""
    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def ring_cameras(vertices: np.ndarray, n_cameras: int = 8, camera_heights=(0.2, 0.55, 0.95),
                 distance: float | None = None, pixel_size: float = 0.004,
                 image_size: tuple[int, int] | None = None) -> list[Camera]:
    """``n_cameras`` per ring, one ring per height (fraction of body height above its lowest
    point; rings staggered in azimuth), at ``distance`` m (default 1.3 x body height) from
    the vertical body axis, looking at the bounding-box centre. Image size (width, height)
    is fitted to the body when None (focal from ``pixel_size``, the pixel footprint in m at
    the body); otherwise the focal is chosen so the body fits the given image."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    centre, tall = 0.5 * (lo + hi), hi[2] - lo[2]
    distance = 1.3 * tall if distance is None else distance
    poses = []
    for ring, h in enumerate(camera_heights):
        for az in 2 * np.pi * (np.arange(n_cameras) + 0.5 * (ring % 2)) / n_cameras:
            pos = np.array([centre[0] + distance * np.sin(az), centre[1] - distance * np.cos(az),
                            lo[2] + h * tall])
            poses.append((pos, look_at(pos, centre)))
    # normalised image-plane extents of the body over all cameras
    ext = 0.0
    for pos, rot in poses:
        pc = (vertices - pos) @ rot.T
        ext = np.maximum(ext, np.abs(pc[:, :2] / pc[:, 2:3]).max(axis=0))
    ext = ext * 1.02
    if image_size is None:
        focal = distance / pixel_size
        width, height = (2 * np.ceil(focal * ext) + 4).astype(int)
    else:
        width, height = image_size
        focal = float(np.min((np.array([width, height]) - 4) / (2 * ext)))
    return [Camera(p, r, float(focal), int(width), int(height), width / 2.0, height / 2.0)
            for p, r in poses]


def _body_window(cam: Camera, vertices: np.ndarray) -> tuple[int, int, int, int]:
    """Pixel window (u0, u1, v0, v1), exclusive ends, covering the body's projection."""
    u, v, _ = cam.project(vertices)
    u0, v0 = np.maximum(np.floor([u.min(), v.min()]).astype(int) - 2, 0)
    u1 = int(min(np.ceil(u.max()) + 3, cam.width))
    v1 = int(min(np.ceil(v.max()) + 3, cam.height))
    return int(u0), u1, int(v0), v1


def render_depth(target: MeshTarget, cam: Camera, vertices: np.ndarray, rng, noise_std: float,
                 min_cos: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth image (H, W) float32 (z along the optical axis, m; 0 = no return), weight image
    (H, W) float32 (|cos| between ray and surface normal) and the observed noisy points
    (P, 3) world m. Grazing returns (|cos| < min_cos) are dropped, as real sensors do.
    One batched query of the body's ``target`` over the body window."""
    u0, u1, v0, v1 = _body_window(cam, vertices)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    d_cam = np.stack([(uu.ravel() + 0.5 - cam.cx) / cam.focal,
                      (vv.ravel() + 0.5 - cam.cy) / cam.focal,
                      np.ones(uu.size)], axis=1)
    dirs = np.ascontiguousarray(d_cam @ cam.rotation, np.float32)  # camera z component = 1
    origins = np.ascontiguousarray(np.broadcast_to(cam.position, dirs.shape), np.float32)
    tfar, face, ng = target.cast(origins, dirs)
    cos = np.abs((ng * dirs).sum(1)) / np.maximum(
        np.linalg.norm(ng, axis=1) * np.linalg.norm(dirs, axis=1), 1e-20)
    valid = (face >= 0) & (cos >= min_cos)
    z = tfar[valid].astype(np.float64)
    z += rng.normal(0.0, noise_std, size=z.size) if noise_std > 0 else 0.0
    depth = np.zeros((cam.height, cam.width), np.float32)
    weight = np.zeros_like(depth)
    rows, cols = vv.ravel()[valid], uu.ravel()[valid]
    depth[rows, cols], weight[rows, cols] = z, cos[valid]
    points = cam.position + z[:, None] * dirs[valid].astype(np.float64)
    return depth, weight, points


# --------------------------------------------------------------------------
# TSDF fusion
# --------------------------------------------------------------------------

@dataclass
class Scan:
    """A synthetic scan: own topology, metres. vertices (S, 3) float64, faces (T, 3) int64,
    colors (S, 3) float32 or None; plus how it was made."""
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    voxel_size: float
    truncation: float
    cameras: list[Camera] = field(default_factory=list)
    seed: int = 0


@dataclass
class _Grid:
    """Voxel grid: voxel centre (i, j, k) is at origin + voxel * (i, j, k)."""
    origin: np.ndarray
    voxel: float
    shape: tuple[int, int, int]

    def centres(self, flat_index: np.ndarray) -> np.ndarray:
        """(K, 3) float32 centres of flat voxel indices."""
        ijk = np.stack(np.unravel_index(flat_index, self.shape), axis=1)
        return (self.origin + self.voxel * ijk).astype(np.float32)


def _make_grid(vertices: np.ndarray, voxel: float, margin: float) -> _Grid:
    """Grid over the bounding box of vertices plus margin (m)."""
    lo = vertices.min(axis=0) - margin
    shape = np.ceil((vertices.max(axis=0) + margin - lo) / voxel).astype(int) + 1
    return _Grid(lo, voxel, tuple(int(s) for s in shape))


def _band(grid: _Grid, points: list[np.ndarray], radius_vox: int) -> np.ndarray:
    """Flat indices of voxels within radius_vox (Chebyshev) of any observed point."""
    occupied = np.zeros(grid.shape, np.uint8)
    for p in points:
        ijk = np.rint((p - grid.origin) / grid.voxel).astype(np.int64)
        ijk = ijk[np.all((ijk >= 0) & (ijk < grid.shape), axis=1)]
        occupied[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = 1
    band = ndimage.maximum_filter(occupied, size=2 * radius_vox + 1)
    return np.flatnonzero(band)


def _integrate(centres: np.ndarray, cameras, depths, weights, trunc: float):
    """Weighted TSDF sums for (K, 3) voxel centres: (sum w * tsdf, sum w), both (K,)."""
    acc_d = np.zeros(len(centres), np.float32)
    acc_w = np.zeros(len(centres), np.float32)
    for cam, depth, weight in zip(cameras, depths, weights):
        u, v, z = cam.project(centres)
        ui, vi = np.floor(u).astype(np.int32), np.floor(v).astype(np.int32)
        inside = (z > 0) & (ui >= 0) & (ui < cam.width) & (vi >= 0) & (vi < cam.height)
        idx = np.flatnonzero(inside)
        d = depth[vi[idx], ui[idx]]
        sdf = d - z[idx]
        ok = (d > 0) & (sdf > -trunc)
        idx, sdf = idx[ok], sdf[ok]
        w = weight[vi[idx], ui[idx]]
        acc_d[idx] += w * np.minimum(sdf, trunc) / trunc
        acc_w[idx] += w
    return acc_d, acc_w


def fuse_tsdf(grid: _Grid, cameras, depths, weights, band: np.ndarray, trunc: float,
              chunk: int = 1_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Dense TSDF volume (grid.shape) float32 in [-1, 1] (1 where unknown) and observed mask,
    integrating only the band voxels, in chunks of ``chunk`` voxels."""
    volume = np.ones(grid.shape, np.float32).ravel()
    mask = np.zeros(volume.size, bool)
    for start in range(0, len(band), chunk):
        idx = band[start:start + chunk]
        acc_d, acc_w = _integrate(grid.centres(idx), cameras, depths, weights, trunc)
        seen = acc_w > 0
        volume[idx[seen]] = acc_d[seen] / acc_w[seen]
        mask[idx[seen]] = True
    return volume.reshape(grid.shape), mask.reshape(grid.shape)


def _cube_mask(mask: np.ndarray) -> np.ndarray:
    """Marching-cubes mask: True at the upper corner (i+1, j+1, k+1) of every cube whose 8
    corners are all observed (skimage 0.26 tests that corner only)."""
    cube = mask[1:, 1:, 1:].copy()
    for o in np.ndindex(2, 2, 2):
        cube &= mask[o[0]:mask.shape[0] - 1 + o[0], o[1]:mask.shape[1] - 1 + o[1],
                     o[2]:mask.shape[2] - 1 + o[2]]
    out = np.zeros_like(mask)
    out[1:, 1:, 1:] = cube
    return out


def _extract(volume: np.ndarray, mask: np.ndarray, grid: _Grid):
    """Marching cubes of the zero level set, only in cubes whose 8 corners are observed;
    faces touching an edge with an unobserved end are dropped as a safeguard."""
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(volume, 0.0, mask=_cube_mask(mask), allow_degenerate=False)
    lo = np.floor(verts + 1e-4).astype(np.int64)
    hi = np.minimum(np.ceil(verts - 1e-4).astype(np.int64), np.array(mask.shape) - 1)
    ok = mask[lo[:, 0], lo[:, 1], lo[:, 2]] & mask[hi[:, 0], hi[:, 1], hi[:, 2]]
    faces = faces[ok[faces].all(axis=1)]
    return verts.astype(np.float64) * grid.voxel + grid.origin, faces.astype(np.int64)


# --------------------------------------------------------------------------
# Public scanner
# --------------------------------------------------------------------------

def virtual_scan(vertices: np.ndarray, faces: np.ndarray, *, n_cameras: int = 8,
                 camera_heights=(0.2, 0.55, 0.95), camera_distance: float | None = None,
                 image_size: tuple[int, int] | None = None, pixel_size: float | None = None,
                 voxel_size: float = 0.005, depth_noise_std: float = 0.001, seed: int = 0,
                 truncation: float | None = None, min_component_fraction: float = 0.01,
                 colors: bool = True) -> Scan:
    """Scan a body mesh V (N, 3), F (M, 3) (m) like a multi-camera depth scanner.

    ``n_cameras`` per ring at ``camera_heights`` (fractions of body height), depth noise
    ``depth_noise_std`` m (Gaussian, along the optical axis), TSDF on ``voxel_size`` m voxels
    with ``truncation`` m (default 3 voxels). Image size (width, height) is fitted to the
    body when None, with pixel footprint ``pixel_size`` m (default 0.8 voxel). Unobserved
    space yields holes. Returns a cleaned, outward-oriented Scan (own topology)."""
    v = np.asarray(vertices, float)
    trunc = 3 * voxel_size if truncation is None else truncation
    pixel = 0.8 * voxel_size if pixel_size is None else pixel_size
    cams = ring_cameras(v, n_cameras, camera_heights, camera_distance, pixel, image_size)
    target = MeshTarget(v, faces)
    rng = np.random.default_rng(seed)
    rendered = [render_depth(target, cam, v, rng, depth_noise_std) for cam in cams]
    del target
    depths, weights, points = (list(x) for x in zip(*rendered))
    grid = _make_grid(v, voxel_size, trunc + 2 * voxel_size)
    band = _band(grid, points, int(np.ceil(trunc / voxel_size)))
    del points, rendered
    volume, mask = fuse_tsdf(grid, cams, depths, weights, band, trunc)
    del depths, weights, band
    sv, sf = _extract(volume, mask, grid)
    del volume, mask
    sv, sf = clean_mesh(sv, sf, 1e-6 * voxel_size ** 2, min_component_fraction)
    sf = orient_outward(sv, sf)
    rgb = clothing_colors(sv, (v[:, 2].min(), v[:, 2].max()), seed) if colors else None
    return Scan(sv, sf, rgb, voxel_size, trunc, cams, seed)


def voxel_size_for_triangles(vertices: np.ndarray, faces: np.ndarray, target_triangles: int) -> float:
    """Voxel size (m) for which virtual_scan yields about ``target_triangles`` triangles:
    triangles ~ TRIANGLES_PER_AREA_VOXEL * surface area / voxel^2 (calibrated empirically)."""
    area = float(mesh_ops.face_areas(np.asarray(vertices, float), faces).sum())
    return float(np.sqrt(TRIANGLES_PER_AREA_VOXEL * area / target_triangles))


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> None:
    """Binary little-endian PLY (vertices (S, 3), faces (T, 3)) with vertex colours (S, 3|4) in
    [0, 1] (None: grey), as a capture rig exports it."""
    rgb = np.full((len(vertices), 3), 200, np.uint8) if colors is None else \
        (np.clip(np.asarray(colors)[:, :3], 0, 1) * 255).astype(np.uint8)
    vert = np.zeros(len(vertices), dtype=[("p", "<f4", (3,)), ("c", "u1", (3,))])
    vert["p"], vert["c"] = vertices, rgb
    face = np.zeros(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"], face["v"] = 3, faces
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(vertices)}\n"
            "property float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\n"
            f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as fh:
        fh.write(head.encode())
        fh.write(vert.tobytes())
        fh.write(face.tobytes())
