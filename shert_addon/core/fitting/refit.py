"""Refit the body to SNS correspondences: the fit half of fit <-> SNS alternation.

After a first SNS, every sampled base-mesh vertex of the sub-template (its first N0
vertices are the body's own) has a point on the scan that survived the normal, semantic
and culling tests. Those pairs reach 10 cm along the normals, farther than the fit's
gated nearest-point terms, and are semantic (a vertex of the forearm pairs with the
forearm's surface). Refitting pose (neck, head and wrists included), global rotation,
translation and shape to them moves misfitted parts toward their surface, so the next
SNS covers more. Works in the frame of the given parameters (metres, Z up).
"""
from __future__ import annotations

import numpy as np

from ..inputs.params import BodyParams, Pose
from .optimise import Adam, param_from_shape, robust_plane, shape_energy, shape_from_param
from .priors import PosePrior


def refit_to_pairs(dbody, params: BodyParams, vertex_index: np.ndarray, points: np.ndarray,
                   normals: np.ndarray, *, iters: int = 60, sigma_cm: float = 3.0,
                   stay_weight: float = 2.0, max_pairs: int | None = None) -> tuple[BodyParams, dict]:
    """Minimise robust point-to-plane distances between body vertices ``vertex_index`` (P,)
    and ``points`` (P, 3) (metres; ``normals`` (P, 3) unit, the planes' normals) over the
    body bones of the fit's last stage, the root, the translation and the shape.

    ``dbody``: the body's ``DiffBody``. Unpaired parts are held by the pose prior and a
    ``stay_weight`` pull toward the starting rotations (rad^2), so a limb inside an SNS hole
    does not drift. Returns (new params, {"start_cm", "end_cm"}: mean pair distance)."""
    body = dbody.body
    prior = PosePrior(body)
    free = prior.stage_mask(1).copy()
    free[dbody.root] = True
    anny = body.name == "anny"
    shape0 = np.asarray(params.shape, dtype=np.float64)
    z0 = param_from_shape(anny, shape0)
    vertex_index = np.asarray(vertex_index, dtype=np.int64)
    pick = slice(None)
    if max_pairs is not None and len(vertex_index) > max_pairs:
        pick = slice(None, None, -(-len(vertex_index) // int(max_pairs)))  # every k-th pair
    unique, inverse = np.unique(vertex_index[pick], return_inverse=True)
    pts = np.asarray(points, dtype=np.float64)[pick]
    nrm = np.asarray(normals, dtype=np.float64)[pick]
    # clothing: each bone's pairs may sit a common distance outside the body (its offset, >= 0)
    bone = np.asarray(body.skin_indices)[unique, np.argmax(np.asarray(body.skin_weights)[unique], axis=1)][inverse]
    groups, group_of = np.unique(bone, return_inverse=True)
    base = np.asarray(params.pose.rotations, dtype=np.float64)
    mask = free.astype(np.float64)[:, None]
    var = np.zeros_like(base)
    t = np.array(params.pose.translation, dtype=np.float64)
    z = z0.copy()
    start_shape = shape0 if not anny else shape_from_param(anny, z)[0]
    x0 = dbody.pose(start_shape, base, t, sub=unique).vertices
    along0 = ((pts - x0[inverse]) * nrm).sum(1) * 100.0
    start = np.array([max(float(np.median(along0[group_of == g])), 0.0) for g in range(len(groups))])
    offset = np.sqrt(start)  # cm, squared to stay >= 0
    opt = Adam([(var, 0.01), (t, 0.002), (z, 0.02), (offset, 0.05)], lambda i: 1.0 - 0.7 * i / max(iters, 1))
    n = len(pts)
    dist_cm = []
    for it in range(iters + 1):
        rotations = base + mask * var
        shape, dshape = shape_from_param(anny, z)
        tape = dbody.pose(shape, rotations, t, sub=unique)
        r = (tape.vertices[inverse] - pts) * 100.0 + (offset ** 2)[group_of, None] * nrm
        dist_cm.append(float(np.sqrt((r * r).sum(1)).mean()))
        if it == iters:
            moved = float(np.linalg.norm(tape.vertices - x0, axis=1).mean() * 100.0)
            break
        _, g_r = robust_plane(r, nrm, sigma_cm)
        g_r /= n
        w = 100.0 * g_r  # summed per vertex by bincount (np.add.at's sums, several times faster)
        g_x = np.stack([np.bincount(inverse, weights=w[:, c], minlength=len(unique)) for c in range(3)], axis=1)
        g_offset = 2.0 * offset * np.bincount(group_of, (g_r * nrm).sum(1), minlength=len(groups))
        g_shape, g_rot, g_t = dbody.backward(tape, g_x)
        _, g_prior = prior.energy(rotations)
        _, g_shape_reg = shape_energy(anny, shape)
        opt.step([mask * (g_rot + g_prior) + 2.0 * stay_weight * var, g_t,
                  (g_shape + g_shape_reg) * dshape + 20.0 * (z - z0), g_offset])
    new = BodyParams(params.body_model, shape_from_param(anny, z)[0], Pose(base + mask * var, t.copy()))
    return new, {"start_cm": round(dist_cm[0], 3), "end_cm": round(dist_cm[-1], 3), "moved_cm": round(moved, 3),
                 "pairs_used": int(len(pts))}


__all__ = ["refit_to_pairs"]
