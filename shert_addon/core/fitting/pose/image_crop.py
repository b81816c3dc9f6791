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
    "replicate" (outside taps read the nearest edge pixel). Returns (C, ...) uint8:
    channels first."""
    if border not in ("zero", "replicate"):
        raise ValueError(f"border must be 'zero' or 'replicate', not {border!r}")
    h, w, c = image.shape
    fixed = np.rint(positions.reshape(-1, 2) * SUBPIXEL).astype(np.int32)
    x0, y0 = fixed[:, 0] >> 5, fixed[:, 1] >> 5
    fx, fy = fixed[:, 0] & (SUBPIXEL - 1), fixed[:, 1] & (SUBPIXEL - 1)
    flat = image.reshape(-1)
    if border == "zero":  # one black pixel appended: outside taps read it
        flat = np.concatenate([flat, np.zeros(c, np.uint8)])
    channel = np.arange(c, dtype=np.int32)[:, None]
    cols = [np.clip(x0 + k, 0, w - 1) for k in (0, 1)]
    rows = [np.clip(y0 + k, 0, h - 1) * w for k in (0, 1)]
    if border == "zero":
        col_in = [(x0 + k >= 0) & (x0 + k < w) for k in (0, 1)]
        row_in = [(y0 + k >= 0) & (y0 + k < h) for k in (0, 1)]

    def tap(i, j):  # (C, N) values of the tap i rows, j columns down-right of (y0, x0)
        pixel = rows[i] + cols[j]
        if border == "zero":
            pixel = np.where(row_in[i] & col_in[j], pixel, h * w)
        return np.take(flat, pixel * c + channel).astype(np.int32)

    top = (SUBPIXEL - fx) * tap(0, 0) + fx * tap(0, 1)
    bottom = (SUBPIXEL - fx) * tap(1, 0) + fx * tap(1, 1)
    total = (SUBPIXEL - fy) * top + fy * bottom  # weights in 1/1024: exact, as OpenCV's 15-bit ones
    return ((total + 512) >> 10).astype(np.uint8).reshape(c, *positions.shape[:-1])


def crop_to_tensor(image: np.ndarray, rect: NormalizedRect, tensor_size: tuple[int, int],
                   value_range: tuple[float, float], border: str
                   ) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """The (1, TH, TW, 3) float32 input tensor of ``rect`` of ``image`` (H, W, 3) uint8,
    values mapped from 0..255 to ``value_range``, and the letterbox padding (left, top,
    right, bottom) it added. tensor_size is (width, height)."""
    box, padding = letterbox(rect, (image.shape[1], image.shape[0]), tensor_size)
    planes = bilinear_uint8(image, sample_positions(box, tensor_size), border)  # (3, TH, TW)
    lo, hi = value_range
    tensor = np.empty((1, tensor_size[1], tensor_size[0], planes.shape[0]), np.float32)
    np.multiply(planes.transpose(1, 2, 0), np.float32((hi - lo) / 255.0), out=tensor[0])
    tensor += np.float32(lo)
    return tensor, padding
