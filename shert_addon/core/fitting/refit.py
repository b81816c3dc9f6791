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
import torch

from ..params import BodyParams, Pose
from .optimise import Adam, param_from_shape, shape_energy
from .priors import PosePrior


def refit_to_pairs(tbody, params: BodyParams, vertex_index: np.ndarray, points: np.ndarray,
                   normals: np.ndarray, **options) -> tuple[BodyParams, dict]:
    """:func:`_refit_to_pairs` with torch single-threaded, as ``fit_body`` runs (small
    tensors: on 2 cores, 2 OpenMP threads made these 60 steps 10-20x slower, 0.5 -> 5-14 s);
    the caller's thread count is restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _refit_to_pairs(tbody, params, vertex_index, points, normals, **options)
    finally:
        torch.set_num_threads(threads)


def _refit_to_pairs(tbody, params: BodyParams, vertex_index: np.ndarray, points: np.ndarray,
                    normals: np.ndarray, *, iters: int = 60, sigma_cm: float = 3.0,
                    stay_weight: float = 2.0) -> tuple[BodyParams, dict]:
    """Minimise robust point-to-plane distances between body vertices ``vertex_index`` (P,)
    and ``points`` (P, 3) (metres; ``normals`` (P, 3) unit, the planes' normals) over the
    body bones of the fit's last stage, the root, the translation and the shape.

    ``tbody``: the body's ``TorchBody``. Unpaired parts are held by the pose prior and a
    ``stay_weight`` pull toward the starting rotations (rad^2), so a limb inside an SNS hole
    does not drift. Returns (new params, {"start_cm", "end_cm"}: mean pair distance)."""
    body = tbody.body
    dt = tbody.dtype
    prior = PosePrior(body)
    root = int(np.flatnonzero(np.asarray(body.parents) < 0)[0])
    free = prior.stage_mask(1).copy()
    free[root] = True
    anny = body.name == "anny"
    shape0 = np.asarray(params.shape, dtype=np.float64)
    z0 = param_from_shape(anny, shape0)
    unique, inverse = np.unique(np.asarray(vertex_index, dtype=np.int64), return_inverse=True)
    pts = torch.as_tensor(np.asarray(points, dtype=np.float64), dtype=dt)
    nrm = torch.as_tensor(np.asarray(normals, dtype=np.float64), dtype=dt)
    inv = torch.as_tensor(inverse)
    # clothing: each bone's pairs may sit a common distance outside the body (its offset, >= 0)
    bone = np.asarray(body.skin_indices)[unique, np.argmax(np.asarray(body.skin_weights)[unique], axis=1)][inverse]
    groups, group_of = np.unique(bone, return_inverse=True)
    group_t = torch.as_tensor(group_of)
    base = torch.as_tensor(np.asarray(params.pose.rotations, dtype=np.float64), dtype=dt)
    mask = torch.as_tensor(free, dtype=dt)[:, None]
    var = torch.zeros_like(base, requires_grad=True)
    t = torch.tensor(np.asarray(params.pose.translation, dtype=np.float64), dtype=dt, requires_grad=True)
    z = torch.tensor(z0, dtype=dt, requires_grad=True)
    with torch.no_grad():
        x0, _ = tbody.pose(torch.as_tensor(shape0, dtype=dt) if not anny else torch.sigmoid(z), base, t, sub=unique)
        along0 = ((pts - x0[inv]) * nrm).sum(1) * 100.0
        start = np.array([float(torch.clamp(torch.median(along0[group_t == g]), min=0.0)) for g in range(len(groups))])
    offset = torch.tensor(np.sqrt(start), dtype=dt, requires_grad=True)  # cm, squared to stay >= 0
    opt = Adam([{"params": [var], "lr": 0.01}, {"params": [t], "lr": 0.002}, {"params": [z], "lr": 0.02},
                {"params": [offset], "lr": 0.05}],
               lambda i: 1.0 - 0.7 * i / max(iters, 1))
    shape_of = (lambda q: torch.sigmoid(q)) if anny else (lambda q: q)
    z_start = torch.as_tensor(z0, dtype=dt)
    dist_cm = []
    for it in range(iters + 1):
        rotations = base + mask * var
        x, _ = tbody.pose(shape_of(z), rotations, t, sub=unique)
        r = (x[inv] - pts) * 100.0 + (offset ** 2)[group_t, None] * nrm
        along = (r * nrm).sum(1)
        d2 = along ** 2 + 0.25 * ((r * r).sum(1) - along ** 2)
        with torch.no_grad():
            dist_cm.append(float(torch.sqrt((r * r).sum(1)).mean()))
        if it == iters:
            break
        data = (sigma_cm ** 2 * d2 / (d2 + sigma_cm ** 2)).mean()
        shape_reg = shape_energy(anny, shape_of(z))
        energy = (data + prior.energy(rotations) + stay_weight * (var ** 2).sum()
                  + 10.0 * ((z - z_start) ** 2).sum() + shape_reg)
        opt.zero_grad()
        energy.backward()
        opt.step()
    d64 = lambda a: a.detach().double().numpy().copy()  # noqa: E731
    new = BodyParams(params.body_model, d64(shape_of(z)), Pose(d64(base + mask * var), d64(t)))
    return new, {"start_cm": round(dist_cm[0], 3), "end_cm": round(dist_cm[-1], 3)}


__all__ = ["refit_to_pairs"]
