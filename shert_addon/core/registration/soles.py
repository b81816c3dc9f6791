"""Flat soles where a kept shoe is cut off at the scan's floor.

A standing scan sees no sole: the virtual (or a real) scanner leaves the shoe open at the
floor, so the kept foot's sole and toes are holes and their biharmonic fill follows the
template's bare foot, crumpled by the toes and pushed centimetres below the floor. Here the
sole is made what a shoe's is: flat, on the plane of the lowest scan points under the foot
(the floor, along the up axis Z), and joined smoothly to the shoe's sampled sides:

1. ``sole_plane``: the lowest z of the scan's vertices within ``radius_m`` of the foot's
   samples (a foot in the air gets the plane of its own open rim); a foot whose samples
   do not come down to within ``touch_m`` of that plane is left alone (no cut sole there);
2. ``flatten_sole``: the completed vertices of the foot whose template normal faces down and
   that end below the plane or less than ``snap_m`` above it are fixed on the plane (their
   height only), and the offsets of the completed region around the foot are filled again,
   each axis biharmonically, between them and the samples; a completed vertex that still
   ends below the plane joins the sole, and the fill is redone (``rounds``); a completed
   vertex left below it at the end is lifted onto it. The positions
   are moved in 3-D (not along the normals, whose tilt would throw the toes sideways).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..mesh_ops import dilate_vertex_mask
from .completion import smooth_fill


@dataclass
class SoleSettings:
    """radius_m: scan vertices this near the foot's samples define its plane; max_seen: a foot
    whose down-facing vertices (template normal n_z < -``min_down``) are sampled over more than
    this share has a sole the scan saw (a bare foot) and is left alone; touch_m: the
    samples must come down to this near the plane (the shoe cut there); snap_m: a completed
    down-facing vertex this near above the plane is put on it; min_down: -n_z of a sole
    vertex's normal (snap_m 1.5 cm and min_down 0.3 flattened the bare toes too: twice the folded
    faces on held-out 100009, docs/benchmarks.md "Issue 23, fifth pass"); rings: the refilled region is the completed vertices within this many
    rings of the foot; rounds: fills redone with the vertices still below the plane added."""

    radius_m: float = 0.02
    max_seen: float = 0.5
    touch_m: float = 0.02
    snap_m: float = 0.005
    min_down: float = 0.5
    rings: int = 4
    rounds: int = 3
    horizontal: bool = True
    lift: bool = True


def sole_seen(sampled: np.ndarray, foot: np.ndarray, template_normals: np.ndarray,
              s: SoleSettings | None = None) -> bool:
    """Whether the scan saw the foot's (``foot`` (N,) bool) sole: more than ``max_seen`` of its
    down-facing vertices (``template_normals`` (N, 3)) ``sampled`` (N,) bool."""
    s = s or SoleSettings()
    down = foot & (template_normals[:, 2] < -s.min_down)
    return bool(down.any()) and float(sampled[down].mean()) > s.max_seen


def sole_plane(scan_vertices: np.ndarray, samples: np.ndarray, s: SoleSettings | None = None,
               tree=None) -> float | None:
    """z (metres) of the plane a cut shoe stands on: the lowest scan vertex (S, 3) within
    ``radius_m`` of the foot's sampled positions ``samples`` (K, 3); None when there are no
    samples or they stay farther than ``touch_m`` above it. ``tree``: a cKDTree of the scan."""
    from scipy.spatial import cKDTree

    s = s or SoleSettings()
    if len(samples) == 0:
        return None
    tree = tree if tree is not None else cKDTree(scan_vertices)
    near = tree.query_ball_point(samples, s.radius_m)
    idx = np.unique(np.concatenate([np.asarray(x, np.int64) for x in near])) if len(near) else np.zeros(0, np.int64)
    if not idx.size:
        return None
    plane = float(np.asarray(scan_vertices)[idx, 2].min())
    return plane if float(samples[:, 2].min()) - plane <= s.touch_m else None


def flatten_sole(final: np.ndarray, posed: np.ndarray, template_normals: np.ndarray, sampled: np.ndarray,
                 foot: np.ndarray, completed: np.ndarray, plane_z: float, laplacian: sp.csr_matrix,
                 adjacency: sp.csr_matrix, s: SoleSettings | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(positions (N, 3), sole (N,) bool): the result ``final`` (N, 3) with the completed sole
    of the foot ``foot`` (N,) bool on the plane z = ``plane_z``. The offsets from the posed
    template ``posed`` (N, 3) of the completed vertices within ``rings`` of the foot
    (``completed`` (N,) bool, not ``sampled``) are filled again, each axis biharmonically,
    from the offsets around them; the sole (completed foot vertices whose template normal,
    ``template_normals`` (N, 3), faces down and that end below ``snap_m`` above the plane, and
    any that the fill leaves below it) has its vertical offset fixed on the plane and its
    horizontal offsets free: it lies flat and widens with the shoe's sampled sides."""
    s = s or SoleSettings()
    final = np.asarray(final, np.float64)
    free = dilate_vertex_mask(foot, adjacency, s.rings) & completed & ~sampled
    sole = free & foot & (template_normals[:, 2] < -s.min_down) & (final[:, 2] < plane_z + s.snap_m)
    if not sole.any():
        return final, sole
    out = final.copy()
    base = posed  # offsets from the template (a fill of the positions keeps the bare toes all the same)
    offset = final - base
    for axis in (0, 1) if s.horizontal else ():  # the horizontal offsets: smooth between the sides (the sole widens with the shoe)
        out[:, axis] = base[:, axis] + smooth_fill(laplacian, offset[:, axis], ~free)
    for _ in range(max(int(s.rounds), 1)):
        values = np.where(sole, plane_z - base[:, 2], offset[:, 2])
        out[:, 2] = base[:, 2] + smooth_fill(laplacian, values, ~free | sole)
        below = free & ~sole & (out[:, 2] < plane_z - 1e-4)
        if not below.any():
            break
        sole |= below
    # what is still below (a shard the repair refilled among the samples, the last round's
    # overshoot: millimetres) is lifted onto the plane
    if s.lift:
        lift = dilate_vertex_mask(foot, adjacency, s.rings) & completed & (out[:, 2] < plane_z)
        out[lift, 2] = plane_z
    return out, sole
