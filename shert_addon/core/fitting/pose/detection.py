"""MediaPipe Pose's person detector around its model: SSD anchors, box and keypoint
decoding, score threshold, weighted non-maximum suppression, letterbox removal, and the
detection -> region-of-interest step (alignment keypoints, rotation, square, margin).

Options are those of MediaPipe's pose_detection_cpu.pbtxt and pose_detection_to_roi.pbtxt.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import expit

from .image_crop import NormalizedRect

INPUT_SIZE = 224
STRIDES = (8, 16, 32, 32, 32)
ANCHORS_PER_CELL = 2  # aspect ratio 1 plus the interpolated scale (MediaPipe's default)
N_KEYPOINTS = 4  # 0: mid-hip, 1: full-body size / rotation, 2: mid-shoulder, 3: upper-body size / rotation
SCORE_CLIP = 100.0
NMS_IOU = 0.3
ROI_SCALE = 1.25
ROI_TARGET_ANGLE = np.pi / 2  # the mid-hip -> size-point vector points up in the crop


@dataclass
class Detection:
    """One person: score (0..1), box (xmin, ymin, xmax, ymax) and keypoints (4, 2) (x, y),
    normalized to the image (0..1)."""

    score: float
    box: np.ndarray
    keypoints: np.ndarray


def ssd_anchors(input_size: int = INPUT_SIZE, strides=STRIDES, per_cell: int = ANCHORS_PER_CELL) -> np.ndarray:
    """(A, 2) anchor centres (x, y) normalized to the input, in the model's output order:
    layers of equal stride merged, cells row-major, ``per_cell`` anchors per cell (the
    anchor size is fixed at 1)."""
    out = []
    layer = 0
    while layer < len(strides):
        last = layer
        while last < len(strides) and strides[last] == strides[layer]:
            last += 1
        cells = int(np.ceil(input_size / strides[layer]))
        ys, xs = np.mgrid[0:cells, 0:cells]
        centres = np.stack([(xs.ravel() + 0.5) / cells, (ys.ravel() + 0.5) / cells], 1)
        out.append(np.repeat(centres, per_cell * (last - layer), axis=0))
        layer = last
    return np.concatenate(out).astype(np.float32)


def decode(raw_boxes: np.ndarray, raw_scores: np.ndarray, anchors: np.ndarray, min_score: float,
           input_size: int = INPUT_SIZE) -> list[Detection]:
    """Detections from the model outputs raw_boxes (A, 12) (x, y, w, h and 4 keypoints
    x, y, in input pixels relative to the anchor) and raw_scores (A,) (logits): those with
    sigmoid(clipped score) >= ``min_score`` and a non-negative box, in anchor order."""
    raw = raw_boxes.astype(np.float32) / np.float32(input_size)
    centre = raw[:, 0:2] + anchors
    half = raw[:, 2:4] / 2
    boxes = np.concatenate([centre - half, centre + half], 1)
    keypoints = raw[:, 4:4 + 2 * N_KEYPOINTS].reshape(-1, N_KEYPOINTS, 2) + anchors[:, None, :]
    scores = expit(np.clip(raw_scores.astype(np.float32), -SCORE_CLIP, SCORE_CLIP))
    keep = np.flatnonzero((scores >= min_score) & (boxes[:, 2] >= boxes[:, 0]) & (boxes[:, 3] >= boxes[:, 1]))
    return [Detection(float(scores[i]), boxes[i], keypoints[i]) for i in keep]


def _iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Intersection over union of one box (4,) with boxes (K, 4) (xmin, ymin, xmax, ymax)."""
    lo, hi = np.maximum(box[:2], boxes[:, :2]), np.minimum(box[2:], boxes[:, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=1)
    union = np.prod(box[2:] - box[:2]) + np.prod(boxes[:, 2:] - boxes[:, :2], axis=1) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def weighted_nms(detections: list[Detection], iou_threshold: float = NMS_IOU) -> list[Detection]:
    """MediaPipe's WEIGHTED non-maximum suppression: by decreasing score, each remaining
    detection absorbs those overlapping it (IoU > threshold, itself included); box and
    keypoints become their score-weighted means, the score stays its own."""
    if not detections:
        return []
    order = sorted(range(len(detections)), key=lambda i: -detections[i].score)
    scores = np.array([d.score for d in detections])
    boxes = np.array([d.box for d in detections], np.float64)
    keypoints = np.array([d.keypoints for d in detections], np.float64)
    remaining = np.array(order)
    out = []
    while len(remaining):
        top = remaining[0]
        similar = _iou(boxes[top], boxes[remaining]) > iou_threshold
        similar[0] = True  # a box without area overlaps nothing, itself included: it stands alone
        members, w = remaining[similar], scores[remaining[similar]]
        box = (w[:, None] * boxes[members]).sum(0) / w.sum()
        kps = (w[:, None, None] * keypoints[members]).sum(0) / w.sum()
        out.append(Detection(float(scores[top]), box, kps))
        remaining = remaining[~similar]
    return out


def remove_letterbox(d: Detection, padding: tuple[float, float, float, float]) -> Detection:
    """The detection in the coordinates of the image before letterboxing; padding is
    (left, top, right, bottom) as fractions of the letterboxed image."""
    left, top, right, bottom = padding
    scale = np.array([1 - left - right, 1 - top - bottom])
    offset = np.array([left, top])
    box = np.concatenate([(d.box[:2] - offset) / scale, (d.box[2:] - offset) / scale])
    return Detection(d.score, box, (d.keypoints - offset) / scale)


def normalize_radians(angle: float) -> float:
    """``angle`` wrapped into [-pi, pi)."""
    return angle - 2 * np.pi * np.floor((angle + np.pi) / (2 * np.pi))


def detection_to_roi(d: Detection, image_size: tuple[int, int]) -> NormalizedRect:
    """The landmark model's region of interest from a detection: centred on the mid-hip
    keypoint, twice its distance to the size keypoint wide, turned so that vector points
    up, squared on its longer side (in pixels) and enlarged by ``ROI_SCALE``.
    image_size is (width, height)."""
    w, h = image_size
    (x0, y0), (x1, y1) = d.keypoints[0] * (w, h), d.keypoints[1] * (w, h)
    size = 2.0 * np.hypot(x1 - x0, y1 - y0)  # already square in pixels: its long side is itself
    rotation = normalize_radians(ROI_TARGET_ANGLE - np.arctan2(-(y1 - y0), x1 - x0))
    return NormalizedRect(x0 / w, y0 / h, size / w * ROI_SCALE, size / h * ROI_SCALE, rotation)
