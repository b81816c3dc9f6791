"""Hand closure: open hands or fists, chosen by the scan around each hand.

The fit keeps the fingers at rest (open hands). A capture with closed fists then gets
open template hands, which stick out of the scan and which the registration replaces
(template hands) with a seam at the wrist. Here each hand's closure (0 open .. 1 fist: the
four fingers curled at every joint, the thumb folded less) is chosen from a few
candidates by a two-way distance between the posed hand and the scan near it. anny rig
only (its finger bones curl about their local X axis); other bodies keep their hands.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..metrics.measures import sample_surface
from ..inputs.params import BodyParams, Pose

CURL_RAD = {"1": 1.1, "2": 1.4, "3": 0.9}  # per finger segment at closure 1 (knuckle, middle, tip)
THUMB_RAD = 0.5
CLOSURES = (0.0, 0.25, 0.5, 0.75, 1.0)
CLIP_M = 0.03  # distances are clipped here (the scan may have a hole at the hand)
MIN_GAIN_M = 0.002  # a closure must beat the open hand by this (mean distance) to be taken
MAX_COST_M = 0.025  # above: the scan does not show this hand clearly (under a skirt, in a hole): keep it open
HAND_SAMPLES = 3000  # scan points sampled on the faces around each hand


def curled(body, rotations: np.ndarray, side: str, closure: float) -> np.ndarray:
    """(J, 3) ``rotations`` with the fingers of hand ``side`` (".L" / ".R") curled by
    ``closure`` (0 open .. 1 fist); the other bones untouched."""
    rot = rotations.copy()
    for finger in range(2, 6):
        for seg, angle in CURL_RAD.items():
            name = f"finger{finger}-{seg}{side}"
            if name in body.bone_names:
                rot[body.bone_index(name)] = [closure * angle, 0.0, 0.0]
    for seg in ("2", "3"):
        name = f"finger1-{seg}{side}"
        if name in body.bone_names:
            rot[body.bone_index(name)] = [closure * THUMB_RAD, 0.0, 0.0]
    return rot


def fit_hand_closure(body, params: BodyParams, vertices: np.ndarray, faces: np.ndarray, seed: int = 0
                     ) -> tuple[BodyParams, dict[str, float]]:
    """Choose each hand's closure among ``CLOSURES`` against the scan (vertices (S, 3) metres
    in the frame of ``params``, faces (T, 3)), sampled densely on its faces around the hand.
    Cost: mean clipped distance from the hand's vertices to those samples plus from the
    samples within the hand's reach to the hand. Returns (params with the chosen closures,
    {"hand.L": closure, ...}); bodies without anny's finger bones come back unchanged, {}."""
    if body.name != "anny" or "finger2-1.L" not in body.bone_names:
        return params, {}
    vertices, faces = np.asarray(vertices, dtype=np.float64), np.asarray(faces)
    centroids = vertices[faces].mean(axis=1)
    labels = np.array([body.part_labels[k] for k in body.vertex_part])
    rotations = np.asarray(params.pose.rotations, dtype=np.float64).copy()
    open_hand = body.pose(params.shape, params.pose).vertices
    chosen = {}
    for side in (".L", ".R"):
        hand = np.flatnonzero(labels == f"hand{side}")
        if not len(hand):
            continue
        centre = open_hand[hand].mean(axis=0)
        reach = float(np.linalg.norm(open_hand[hand] - centre, axis=1).max())
        local = np.flatnonzero(np.linalg.norm(centroids - centre, axis=1) < reach + CLIP_M)
        if len(local) < 20:
            chosen[f"hand{side}"] = 0.0  # no scan at the hand: keep it open
            continue
        points, _ = sample_surface(vertices, faces[local], HAND_SAMPLES, seed)
        tree = cKDTree(points)
        costs = []
        for closure in CLOSURES:
            v = body.pose(params.shape, Pose(curled(body, rotations, side, closure), params.pose.translation)).vertices
            h = v[hand]
            d_body, _ = tree.query(h, k=1, distance_upper_bound=CLIP_M)
            near = points[np.linalg.norm(points - h.mean(axis=0), axis=1) < reach]
            d_scan = cKDTree(h).query(near, k=1, distance_upper_bound=CLIP_M)[0] if len(near) else np.zeros(1)
            costs.append(np.minimum(d_body, CLIP_M).mean() + np.minimum(d_scan, CLIP_M).mean())
        best = int(np.argmin(costs))
        if costs[0] - costs[best] < MIN_GAIN_M or costs[best] > MAX_COST_M:
            best = 0
        chosen[f"hand{side}"] = CLOSURES[best]
        rotations = curled(body, rotations, side, CLOSURES[best])
    return BodyParams(params.body_model, params.shape, Pose(rotations, params.pose.translation)), chosen


__all__ = ["curled", "fit_hand_closure"]
