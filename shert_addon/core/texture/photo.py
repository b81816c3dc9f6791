"""Colour from photographs: project calibrated images into the result's UV texture.

Cameras follow OpenCV's pinhole convention: camera frame x right, y down, z forward (into
the scene); ``K`` (3, 3) intrinsics in pixels, pixel (col, row) centred at integer (x, y);
``world_to_camera`` (4, 4) rigid transform from the result's frame (metres) to the camera.
Images are (H, W, 3|4) sRGB in [0, 1], row 0 = top (alpha < 0.5: background, not used).

For every covered texel (3D point p, normal n) and every view: the texel is used when it
faces the camera (cos = n . (c - p)/|c - p| > ``min_cos``), projects inside the image, and
a ray from p toward the camera centre c reaches it without hitting the mesh (Embree, the
occluder: by default the textured mesh itself, so a hand in front of a thigh hides it).
Each view's visible set loses a rim of ``rim_texels`` at its borders (silhouettes and
occlusion edges, where calibration errors paint the wrong surface) and its weight ramps
up over ``feather_rings`` vertex rings from the view's visibility border, measured on the
mesh so that both sides of a UV seam blend the views alike; the weight is (cos * f / z)^2, i.e. how many image
pixels the texel covers (viewing angle and resolution), and the views are blended as the
weighted mean.  Pure numpy / embreex.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from ..inputs.formats import CAMERAS
from ..inputs.json_checks import JSONFormatError, check_keys, has_bool
from ..mesh_ops import vertex_adjacency
from ..registration.targets import MeshTarget
from .transfer import texel_surface
from .uvmap import UVRaster, dilate_pixel_mask, sample_bilinear


CAMERA_KEYS = ("image", "width", "height", "fx", "fy", "cx", "cy", "K", "world_to_camera", "camera_to_world")


class CameraError(ValueError):
    """A malformed camera description (the message names the field)."""


@dataclass
class Camera:
    """K (3, 3) pixels; world_to_camera (4, 4) (OpenCV frame); image size width x height."""

    K: np.ndarray
    world_to_camera: np.ndarray
    width: int
    height: int

    @property
    def centre(self) -> np.ndarray:
        """(3,) camera centre in the world frame."""
        r, t = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        return -r.T @ t

    @property
    def focal(self) -> float:
        """Mean focal length in pixels."""
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (K, 2) (x = col, y = row) and depth z (K,) of world points (K, 3)."""
        p = np.asarray(points, np.float64) @ self.world_to_camera[:3, :3].T + self.world_to_camera[:3, 3]
        z = p[:, 2]
        zs = np.where(np.abs(z) > 1e-12, z, 1e-12)
        x = self.K[0, 0] * p[:, 0] / zs + self.K[0, 1] * p[:, 1] / zs + self.K[0, 2]
        y = self.K[1, 1] * p[:, 1] / zs + self.K[1, 2]
        return np.stack([x, y], axis=1), z


def _matrix(value, shape, name):
    a = np.asarray(value, np.float64)
    if a.shape != shape or not np.isfinite(a).all():
        raise CameraError(f"{name}: expected a finite {shape[0]}x{shape[1]} matrix (nested lists)")
    return a


def camera_from_dict(d: dict, where: str = "camera") -> Camera:
    """A :class:`Camera` from a JSON object: ``width``, ``height`` (pixels); intrinsics as
    ``K`` (3x3) or ``fx``, ``fy``, ``cx``, ``cy``; extrinsics as ``world_to_camera`` or
    ``camera_to_world`` (4x4, OpenCV camera frame: x right, y down, z forward)."""
    if not isinstance(d, dict):
        raise CameraError(f"{where}: expected an object")
    try:
        check_keys(d, CAMERA_KEYS, where)
    except JSONFormatError as exc:
        raise CameraError(str(exc)) from None
    bad = [k for k in CAMERA_KEYS[1:] if has_bool(d.get(k))]
    if bad:
        raise CameraError(f"{where}.{bad[0]}: expected numbers, got {json.dumps(d[bad[0]])}")
    try:
        w, h = int(d["width"]), int(d["height"])
    except (KeyError, TypeError, ValueError):
        raise CameraError(f"{where}.width/height: expected image size in pixels") from None
    if w <= 0 or h <= 0:
        raise CameraError(f"{where}.width/height: expected positive pixels")
    if "K" in d:
        K = _matrix(d["K"], (3, 3), f"{where}.K")
    else:
        try:
            fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
        except (KeyError, TypeError, ValueError):
            raise CameraError(f"{where}: expected K (3x3) or fx, fy, cx, cy (pixels)") from None
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CameraError(f"{where}: focal lengths must be positive (pixels)")
    if "world_to_camera" in d:
        m = _matrix(d["world_to_camera"], (4, 4), f"{where}.world_to_camera")
    elif "camera_to_world" in d:
        m = np.linalg.inv(_matrix(d["camera_to_world"], (4, 4), f"{where}.camera_to_world"))
    else:
        raise CameraError(f"{where}: expected world_to_camera or camera_to_world (4x4)")
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
        raise CameraError(f"{where}: the rotation part is not a rotation (OpenCV frame, no scale)")
    return Camera(K, m, w, h)


def read_cameras_json(path) -> list[tuple[str | None, Camera]]:
    """``{"format": "shert-cameras", "version": 1, "cameras": [{"image": "front.png",
    ...camera_from_dict fields...}, ...]}`` (format and version may be left out, or the whole
    file be the bare list) -> [(image path resolved beside the JSON, or None), Camera]."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CameraError(f"{path.name}: not a readable JSON file ({e})") from None
    try:
        if isinstance(data, dict):
            CAMERAS.check_json(data, path.name, JSONFormatError)
            check_keys(data, ("format", "version", "cameras"), path.name)
    except JSONFormatError as exc:
        raise CameraError(str(exc)) from None
    items = data.get("cameras") if isinstance(data, dict) else data
    if not isinstance(items, list) or not items:
        raise CameraError(f"{path.name}: expected {{\"cameras\": [ ... ]}} with at least one camera")
    out = []
    for i, d in enumerate(items):
        cam = camera_from_dict(d, f"cameras[{i}]")
        img = d.get("image")
        out.append((str(path.parent / img) if isinstance(img, str) else None, cam))
    return out


def _vertex_ramp(raster: UVRaster, seen_texels: np.ndarray, faces: np.ndarray, adjacency, rings: int) -> np.ndarray:
    """(T,) feather weight in [0, 1] of the covered texels from one view's visibility (T,) bool,
    defined on the mesh so both sides of a UV seam get the same: a vertex is clear when all
    of its texel weight is seen; the ramp is its ring distance to an unclear vertex / ``rings``
    (0 on and next to unclear vertices), interpolated over each texel's face."""
    n = adjacency.shape[0]
    total = raster.vertex_weight_totals(faces, n)
    seen_w = raster.vertex_weights(faces, n) @ np.asarray(seen_texels, np.float64)
    unclear = seen_w < 0.999 * total
    dist = np.where(unclear, 0.0, np.inf)
    front = unclear.copy()
    for r in range(1, rings + 2):
        front = (adjacency @ front.astype(np.float32) > 0) & ~np.isfinite(dist)
        dist[front] = r
        front = np.isfinite(dist)
    ramp_v = np.clip((dist - 1.0) / max(rings, 1), 0.0, 1.0)
    return raster.interpolate(faces, ramp_v[:, None])[:, 0]


def _view_weight(raster: UVRaster, points, normals, image, cam: Camera, occluder: MeshTarget,
                 min_cos: float, rim_texels: float, mesh: tuple, feather_rings: int):
    """One view: colour (T, 3) and weight (T,) of every covered texel (0 where unusable)."""
    R = raster.resolution
    c = cam.centre
    to_cam = c[None, :] - points.astype(np.float64)
    dist = np.linalg.norm(to_cam, axis=1)
    dirs = to_cam / np.maximum(dist, 1e-12)[:, None]
    cos = np.einsum("td,td->t", dirs, normals.astype(np.float64))
    pix, z = cam.project(points)
    h, w = image.shape[:2]
    sx, sy = w / cam.width, h / cam.height   # an image stored at another size than calibrated
    x, y = pix[:, 0] * sx, pix[:, 1] * sy
    ok = (cos > min_cos) & (z > 0) & (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
    idx = np.flatnonzero(ok)
    if idx.size:
        eps = 1e-4 + 1e-4 * dist[idx]
        origin = points[idx] + eps[:, None] * (normals[idx] + dirs[idx])
        t, face, _ = occluder.cast(origin.astype(np.float32), dirs[idx].astype(np.float32),
                                   max_dist=np.maximum(dist[idx] - 2 * eps, 0).astype(np.float32))
        ok[idx[face >= 0]] = False
    colors = np.zeros((len(points), 3), np.float32)
    idx = np.flatnonzero(ok)
    if idx.size:
        uv = np.stack([(x[idx] + 0.5) / w, 1.0 - (y[idx] + 0.5) / h], axis=1)
        img = np.asarray(image, np.float32)
        s = sample_bilinear(img, uv)
        if img.shape[2] == 4:
            ok[idx[s[:, 3] < 0.5]] = False
        colors[idx] = s[:, :3]
    seen = np.zeros(R * R, bool)
    seen[raster.texels[ok]] = True
    seen = seen.reshape(R, R)
    invisible = raster.mask & ~seen
    if rim_texels > 0:
        seen &= ~dilate_pixel_mask(invisible, rim_texels)
    keep = seen.reshape(-1)[raster.texels]
    weight = np.where(keep, (np.clip(cos, 0, 1) * cam.focal * max(sx, sy) / np.maximum(z, 1e-9)) ** 2, 0.0)
    if feather_rings > 0 and invisible.any():
        # a small floor keeps rim texels that only this view sees
        weight *= np.maximum(_vertex_ramp(raster, ok, mesh[0], mesh[1], feather_rings), 1e-3)
    return colors, weight


def project_photos(vertices: np.ndarray, faces: np.ndarray, corner_uvs: np.ndarray, views, resolution: int = 1024,
                   occluder: MeshTarget | None = None, min_cos: float = 0.1, rim_texels: float = 1.5,
                   feather_rings: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Blend photographs into the UV texture of a mesh (vertices (N, 3) m, faces (M, 3),
    corner_uvs (M, 3, 2)).  ``views``: [(image (H, W, 3|4) sRGB, :class:`Camera`)], cameras in
    the mesh's frame.  ``occluder``: what can hide a texel from a camera (default: this mesh).
    Returns texture (R, R, 3) float32 (zeros where no view sees it), known (R, R) bool and
    the summed view weight (R, R) float32 (see the module doc)."""
    R = int(resolution)
    raster = UVRaster.from_uvs(corner_uvs, R)
    texture = np.zeros((R * R, 3), np.float64)
    total = np.zeros(R * R, np.float64)
    if raster.texels.size and views:
        points, normals = texel_surface(raster, vertices, faces)
        occluder = occluder or MeshTarget(vertices, faces)
        faces = np.asarray(faces)
        mesh = (faces, vertex_adjacency(faces, len(vertices)))
        acc = np.zeros((raster.texels.size, 3))
        wsum = np.zeros(raster.texels.size)
        for image, cam in views:
            colors, weight = _view_weight(raster, points, normals, np.asarray(image, np.float32), cam, occluder,
                                          min_cos, rim_texels, mesh, feather_rings)
            acc += weight[:, None] * colors
            wsum += weight
        has = wsum > 0
        texture[raster.texels[has]] = acc[has] / wsum[has, None]
        total[raster.texels] = wsum
    known = (total > 0).reshape(R, R)
    return (np.clip(texture, 0, 1).astype(np.float32).reshape(R, R, 3), known,
            total.astype(np.float32).reshape(R, R))
