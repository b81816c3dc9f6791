"""Blender camera objects and image files as calibrated photographs (core.photo_texture).

A camera's photograph is its first background image with an image (Camera properties >
Background Images), else the image file named by its custom property ``shert_image``.
Perspective cameras only; the intrinsics follow the camera's lens, sensor size and fit,
and shift, at the photograph's own pixel size (square pixels).
"""
from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from ..core.texture.photo import Camera, CameraError
from .material import image_pixels

IMAGE_PROPERTY = "shert_image"
_BLENDER_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # Blender camera: -Z forward, +Y up


def camera_image(cam_obj):
    """The Blender image a camera object carries (background image, else ``shert_image``), or None."""
    for bg in getattr(cam_obj.data, "background_images", ()):
        if bg.image is not None:
            return bg.image
    path = cam_obj.get(IMAGE_PROPERTY)
    if isinstance(path, str) and path:
        return load_image(bpy.path.abspath(path))
    return None


def load_image(path, check_existing: bool = True):
    """A Blender image of the file ``path`` (``check_existing``: reused if already loaded); a
    missing or unreadable file raises CameraError naming it."""
    p = Path(path)
    if not p.is_file():
        raise CameraError(f"{p}: image file not found")
    try:
        img = bpy.data.images.load(str(p), check_existing=check_existing)
    except RuntimeError as e:
        raise CameraError(f"{p}: not a readable image ({' '.join(str(e).split())[:120]})") from None
    if img.size[0] == 0 or img.size[1] == 0:
        if img.users == 0:
            bpy.data.images.remove(img)
        raise CameraError(f"{p}: not a readable image: Blender reads no pixels from it (use a PNG, JPEG, TIFF, "
                          "EXR or another format Blender opens)")
    return img


def check_image_file(path) -> None:
    """CameraError unless ``path`` is an image file Blender reads pixels from (nothing is kept)."""
    img = load_image(path, check_existing=False)
    bpy.data.images.remove(img)


def opencv_camera(cam_obj, width: int, height: int) -> Camera:
    """The :class:`Camera` (OpenCV frame, pixels) of Blender camera object ``cam_obj`` for an
    image of ``width`` x ``height`` pixels."""
    cam = cam_obj.data
    if cam.type != "PERSP":
        raise CameraError(f"{cam_obj.name}: only perspective cameras can project photographs")
    m = np.array(cam_obj.matrix_world, np.float64)
    scale = np.linalg.norm(m[:3, :3], axis=0)
    m[:3, :3] /= np.maximum(scale, 1e-12)
    world_to_camera = _BLENDER_TO_OPENCV @ np.linalg.inv(m)
    fit = cam.sensor_fit
    if fit == "AUTO":
        fit = "HORIZONTAL" if width >= height else "VERTICAL"
        sensor = cam.sensor_width
    else:
        sensor = cam.sensor_width if fit == "HORIZONTAL" else cam.sensor_height
    span = width if fit == "HORIZONTAL" else height
    f = cam.lens / sensor * span
    big = max(width, height)
    cx = (width - 1) / 2.0 - cam.shift_x * big
    cy = (height - 1) / 2.0 + cam.shift_y * big
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return Camera(K, world_to_camera, int(width), int(height))


def camera_view(cam_obj) -> tuple[np.ndarray, Camera]:
    """(photograph (H, W, 4) sRGB, row 0 = top; its Camera) of a camera object with an image."""
    img = camera_image(cam_obj)
    if img is None:
        raise CameraError(f"{cam_obj.name}: no photograph (add it as the camera's background image, or set "
                          f"its custom property {IMAGE_PROPERTY!r} to the image file)")
    px = image_pixels(img)
    return px, opencv_camera(cam_obj, px.shape[1], px.shape[0])


def image_file_pixels(path) -> np.ndarray:
    """(H, W, 4) sRGB pixels of an image file (row 0 = top); the Blender image is removed after."""
    img = load_image(path, check_existing=False)
    try:
        return image_pixels(img)
    finally:
        bpy.data.images.remove(img)
