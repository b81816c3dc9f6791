"""Rotated-rectangle crops of an image into a model's input tensor, as MediaPipe's
ImageToTensorCalculator does on the CPU: the region of interest is widened to the
tensor's aspect ratio (letterbox padding), its corners map to the tensor's corners, and
each tensor pixel samples the image bilinearly at its mapped position, with OpenCV's
fixed point (positions rounded to 1/32 pixel, the result rounded to uint8) and a zero or
replicated border.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SUBPIXEL = 32  # OpenCV's INTER_TAB_SIZE: sample positions are rounded to 1/32 pixel


@dataclass
class NormalizedRect:
    """A rotated rectangle in normalized image coordinates (x by the width, y by the
    height, 0..1): centre, size and rotation (radians, clockwise on screen)."""

    x_center: float
    y_center: float
    width: float
    height: float
    rotation: float = 0.0


def letterbox(rect: NormalizedRect, image_size: tuple[int, int], tensor_size: tuple[int, int]
              ) -> tuple[tuple[float, float, float, float, float], tuple[float, float, float, float]]:
    """The pixel rectangle (cx, cy, w, h, rotation) widened to the tensor's aspect ratio,
    and the padding it adds (left, top, right, bottom) as fractions of the widened size.
    image_size and tensor_size are (width, height)."""
    (iw, ih), (tw, th) = image_size, tensor_size
    cx, cy, w, h = rect.x_center * iw, rect.y_center * ih, rect.width * iw, rect.height * ih
    if w <= 0 or h <= 0:
        raise ValueError("the crop rectangle has no area")
    tensor_aspect, roi_aspect = th / tw, h / w
    if tensor_aspect > roi_aspect:
        pad = (1.0 - roi_aspect / tensor_aspect) / 2.0
        return (cx, cy, w, w * tensor_aspect, rect.rotation), (0.0, pad, 0.0, pad)
    pad = (1.0 - tensor_aspect / roi_aspect) / 2.0
    return (cx, cy, h / tensor_aspect, h, rect.rotation), (pad, 0.0, pad, 0.0)


def sample_positions(box: tuple[float, float, float, float, float], tensor_size: tuple[int, int]) -> np.ndarray:
    """(TH, TW, 2) image positions (x, y pixels) of the tensor pixels: the box's top-left
    corner goes to tensor (0, 0) and its bottom-right to (TW, TH)."""
    cx, cy, w, h, rotation = box
    tw, th = tensor_size
    c, s = np.cos(rotation), np.sin(rotation)
    u = np.arange(tw, dtype=np.float64) / tw - 0.5
    v = np.arange(th, dtype=np.float64) / th - 0.5
    x = cx + u[None, :] * w * c - v[:, None] * h * s
    y = cy + u[None, :] * w * s + v[:, None] * h * c
    return np.stack([x, y], axis=-1)


def bilinear_uint8(image: np.ndarray, positions: np.ndarray, border: str) -> np.ndarray:
    """Sample ``image`` (H, W, C) uint8 at ``positions`` (..., 2) (x, y pixels, pixel
    centres at integers) with OpenCV's 8-bit bilinear remap: positions rounded to 1/32,
    integer weights, result rounded half up. border "zero" (outside taps read 0) or
    "replicate" (outside taps read the nearest edge pixel). Returns (..., C) uint8."""
    if border not in ("zero", "replicate"):
        raise ValueError(f"border must be 'zero' or 'replicate', not {border!r}")
    h, w, c = image.shape
    fixed = np.rint(positions.reshape(-1, 2) * SUBPIXEL).astype(np.int64)
    x0, y0 = fixed[:, 0] >> 5, fixed[:, 1] >> 5
    fx, fy = (fixed[:, 0] & (SUBPIXEL - 1)).astype(np.int32), (fixed[:, 1] & (SUBPIXEL - 1)).astype(np.int32)
    planes = np.ascontiguousarray(image.transpose(2, 0, 1), np.int32).reshape(c, -1)  # (C, H * W): long rows
    if border == "zero":  # one black pixel appended: outside taps read it
        planes = np.concatenate([planes, np.zeros((c, 1), np.int32)], axis=1)

    def tap(yy, xx):
        index = np.clip(yy, 0, h - 1) * w + np.clip(xx, 0, w - 1)
        if border == "zero":
            index = np.where((yy >= 0) & (yy < h) & (xx >= 0) & (xx < w), index, h * w)
        return np.take(planes, index, axis=1)

    top = (SUBPIXEL - fx) * tap(y0, x0) + fx * tap(y0, x0 + 1)
    bottom = (SUBPIXEL - fx) * tap(y0 + 1, x0) + fx * tap(y0 + 1, x0 + 1)
    total = (SUBPIXEL - fy) * top + fy * bottom  # weights in 1/1024: exact, as OpenCV's 15-bit ones
    return np.ascontiguousarray(((total + 512) >> 10).astype(np.uint8).T).reshape(*positions.shape[:-1], c)


def crop_to_tensor(image: np.ndarray, rect: NormalizedRect, tensor_size: tuple[int, int],
                   value_range: tuple[float, float], border: str
                   ) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """The (1, TH, TW, 3) float32 input tensor of ``rect`` of ``image`` (H, W, 3) uint8,
    values mapped from 0..255 to ``value_range``, and the letterbox padding (left, top,
    right, bottom) it added. tensor_size is (width, height)."""
    box, padding = letterbox(rect, (image.shape[1], image.shape[0]), tensor_size)
    pixels = bilinear_uint8(image, sample_positions(box, tensor_size), border)
    lo, hi = value_range
    scale = np.float32((hi - lo) / 255.0)
    return (pixels.astype(np.float32) * scale + np.float32(lo))[None], padding
