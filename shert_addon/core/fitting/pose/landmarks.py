"""MediaPipe Pose's landmark decoding around its model: raw landmarks -> normalized crop
coordinates with sigmoid visibility, refinement from the heatmap, letterbox removal and
projection from the rotated crop back to the image (tensors_to_pose_landmarks_and_
segmentation.pbtxt and pose_landmarks_and_segmentation_inverse_projection.pbtxt).
"""
from __future__ import annotations

import numpy as np
from scipy.special import expit

from .image_crop import NormalizedRect

INPUT_SIZE = 256
N_LANDMARKS = 39  # 33 body landmarks and auxiliary ones
# The graph asks for a 7-cell window, but the pinned wheel's Python solution
# (mediapipe 0.10.14 ``solutions.pose.Pose``) round-trips the expanded graph through Python
# protobuf without RefineLandmarksFromHeatmapCalculatorOptions registered, so the option's
# default, 9, is what runs; measured against it (tests/test_pose_runtime.py), 9 matches to
# < 0.1 px where 7 is up to 4 px off.
HEATMAP_KERNEL = 9
HEATMAP_MIN_CONFIDENCE = 0.5


def decode(raw: np.ndarray, input_size: int = INPUT_SIZE) -> np.ndarray:
    """(39, 4) landmarks (x, y normalized to the crop, z, visibility 0..1) from the model's
    (195,) output (x, y, z in input pixels, visibility and presence logits)."""
    r = np.asarray(raw, np.float32).reshape(N_LANDMARKS, 5)
    return np.stack([r[:, 0] / input_size, r[:, 1] / input_size, r[:, 2] / input_size, expit(r[:, 3])], 1)


def refine_from_heatmap(landmarks: np.ndarray, heatmap: np.ndarray, kernel: int = HEATMAP_KERNEL,
                        min_confidence: float = HEATMAP_MIN_CONFIDENCE) -> np.ndarray:
    """Landmarks (L, >=2) with x, y replaced by the sigmoid-weighted mean cell position
    (cell index / heatmap size) of the ``kernel``-wide window of ``heatmap`` (H, W, L)
    around each, where the window's peak confidence reaches ``min_confidence``; those
    outside the heatmap or not confident keep their place."""
    h, w, n = heatmap.shape
    out = np.array(landmarks, np.float64)
    col = np.trunc(out[:, 0] * w).astype(np.int64)  # C++ float -> int conversion truncates
    row = np.trunc(out[:, 1] * h).astype(np.int64)
    half = (kernel - 1) // 2
    offsets = np.arange(-half, half + 1)
    cols, rows = col[:, None] + offsets, row[:, None] + offsets  # (L, K)
    valid = ((cols >= 0) & (cols < w))[:, None, :] & ((rows >= 0) & (rows < h))[:, :, None]  # (L, K, K)
    conf = expit(heatmap[np.clip(rows, 0, h - 1)[:, :, None], np.clip(cols, 0, w - 1)[:, None, :],
                         np.arange(n)[:, None, None]].astype(np.float64))
    conf = np.where(valid, conf, 0.0)
    total = conf.sum(axis=(1, 2))
    peak = conf.max(axis=(1, 2))
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    refine = inside & (peak >= min_confidence) & (total > 0)
    safe = np.where(total > 0, total, 1.0)
    out[refine, 0] = ((conf * cols[:, None, :]).sum(axis=(1, 2)) / w / safe)[refine]
    out[refine, 1] = ((conf * rows[:, :, None]).sum(axis=(1, 2)) / h / safe)[refine]
    return out


def remove_letterbox(landmarks: np.ndarray, padding: tuple[float, float, float, float]) -> np.ndarray:
    """x, y of landmarks (L, >=2) in the crop without its letterbox padding (left, top,
    right, bottom), as fractions of the padded crop."""
    left, top, right, bottom = padding
    out = np.array(landmarks, np.float64)
    out[:, 0] = (out[:, 0] - left) / (1 - left - right)
    out[:, 1] = (out[:, 1] - top) / (1 - top - bottom)
    return out


def project(landmarks: np.ndarray, roi: NormalizedRect) -> np.ndarray:
    """x, y of landmarks (L, >=2) from crop coordinates (0..1) to normalized image
    coordinates: rotated by the ROI's rotation about the crop centre, scaled by its
    normalized size and moved to its centre (MediaPipe's LandmarkProjectionCalculator
    with a NORM_RECT, exact for square images)."""
    out = np.array(landmarks, np.float64)
    x, y = out[:, 0] - 0.5, out[:, 1] - 0.5
    c, s = np.cos(roi.rotation), np.sin(roi.rotation)
    out[:, 0] = (c * x - s * y) * roi.width + roi.x_center
    out[:, 1] = (s * x + c * y) * roi.height + roi.y_center
    return out
