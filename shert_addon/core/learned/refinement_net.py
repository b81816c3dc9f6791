"""The refinement network (paper section 4): a U-Net in the body's UV layout that predicts a
scalar displacement z along the smoothed normal, S_r = S_l + N_l z (``refine_maps``).

Training target (per texel, units REFINE_SCALE): z* = the signed distance along N_l from S_l
to the clean ground-truth surface, with a loss region where that distance was found.
Loss (:func:`refine_loss`): masked MSE(z - z*) + ``NORMAL_WEIGHT`` * mean(1 - cos(N_r, N*)),
where N_r / N* are the normals of the displaced position maps S_l + N_l z and S_l + N_l z*,
taken by finite differences in UV (inside one island, :func:`refine_maps.difference_mask`).

Iterations (:class:`LearnedRefiner`): each one smooths the current mesh again (the network
was trained on smoothed inputs, and smoothing suppresses the noise that the previous
prediction kept), re-projects the target's renders onto it with a fresh visibility test and
predicts again. The renders come from the target, so they are made once per target.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..registration.targets import MeshTarget
from . import require_torch
from ..mesh_ops import laplacian_smooth
from .refine_maps import (N_REFINEMENT_INPUTS, REFINE_SCALE, RefineContext, refinement_input, render_target,
                          smoothed_surface)
from .uvmaps import UVSampler

KIND = "refinement"
DEFAULT_CONFIG = {"in_channels": N_REFINEMENT_INPUTS, "out_channels": 1, "width": 16, "levels": 4,
                  "resolution": 128, "smooth_iterations": 40, "z_smooth_iterations": 15}
NORMAL_WEIGHT = 2.0


def build_net(config: dict):
    """A fresh ``unet.UNet`` for ``config`` (DEFAULT_CONFIG keys)."""
    from .weights import build_unet

    return build_unet(config)


def targets_from(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Training targets (B, 7, R, R) float32: z* (B, R, R) stacked with the smoothed positions
    and normals the input ``x`` (B, C, R, R) already carries (channels 0-5), which the normal
    term needs to build the displaced position maps."""
    return np.concatenate([np.asarray(z, np.float32)[:, None], x[:, :6]], axis=1)


def _fd_normals(p):
    """(B, 3, R - 1, R - 1) unit normals of a position map (B, 3, R, R) by forward differences."""
    torch = require_torch()
    du = p[:, :, :-1, 1:] - p[:, :, :-1, :-1]
    dv = p[:, :, 1:, :-1] - p[:, :, :-1, :-1]
    n = torch.cross(du, dv, dim=1)
    return n / torch.clamp(n.norm(dim=1, keepdim=True), min=1e-12)


def refine_loss(pred, target, region, normal_weight: float = NORMAL_WEIGHT):
    """Loss of predictions ``pred`` (B, 1, R, R) against ``target`` (B, 7, R, R) from
    :func:`targets_from`; ``region`` (B, 2, R, R): channel 0 the texels with a ground truth,
    channel 1 (its top-left (R-1)^2 used) where finite differences are valid. Per sample:
    sum(r0 (z - z*)^2) / sum(r0) + normal_weight * sum(r1 (1 - cos)) / sum(r1), batch mean."""
    torch = require_torch()
    z_true, pos, nrm = target[:, :1], target[:, 1:4], target[:, 4:7]
    r0, r1 = region[:, :1], region[:, 1:2, :-1, :-1]
    disp = (r0 * (pred - z_true) ** 2).sum(dim=(1, 2, 3)) / torch.clamp(r0.sum(dim=(1, 2, 3)), min=1.0)
    n_pred = _fd_normals(pos + nrm * pred * REFINE_SCALE)
    n_true = _fd_normals(pos + nrm * z_true * REFINE_SCALE)
    cos = (n_pred * n_true).sum(dim=1, keepdim=True)
    normal = (r1 * (1.0 - cos)).sum(dim=(1, 2, 3)) / torch.clamp(r1.sum(dim=(1, 2, 3)), min=1.0)
    return (disp + normal_weight * normal).mean()


class LearnedRefiner:
    """Refinement backed by trained weights (``weights.read_weights(path, "refinement")``):
    ``refine(positions, context, target, colors, iterations)`` -> refined positions.
    ``backend``: what runs the network (``backends.load_network``: torch where importable, else numpy)."""

    name = "learned"

    def __init__(self, weights_path: str | Path, device: str = "cpu", backend: str = "auto"):
        from .backends import load_network

        self.path = Path(weights_path)
        self.config, self.meta, self.net = load_network(self.path, KIND, DEFAULT_CONFIG, device, backend)
        self._sampler: tuple | None = None
        self.timings: dict[str, float] = {}

    def sampler(self, context: RefineContext) -> UVSampler:
        key = (context.faces.shape, id(context.faces), id(context.corner_uvs))
        if self._sampler is None or self._sampler[0] != key:
            self._sampler = (key, UVSampler(context.faces, context.corner_uvs, context.n_vertices,
                                            int(self.config["resolution"])))
        return self._sampler[1]

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(R, R) z (units REFINE_SCALE) for one input (C, R, R)."""
        return self.net(x[None])[0, 0].astype(np.float64)

    def refine(self, positions: np.ndarray, context: RefineContext, target: MeshTarget,
               colors: np.ndarray | None = None, iterations: int = 1) -> np.ndarray:
        """(N, 3) refined positions of the complete mesh ``positions`` (N, 3), ``iterations``
        times smooth -> project the target's front / back renders -> predict -> displace.
        ``target``: the scan's BVH; ``colors`` (S, >=3) 0..1 per scan vertex or None."""
        t0 = time.perf_counter()
        sampler = self.sampler(context)
        images = render_target(target, context, colors)
        self.timings = {"render_s": time.perf_counter() - t0}
        p = np.asarray(positions, np.float64)
        for _ in range(int(iterations)):
            s, n = smoothed_surface(context, p, int(self.config["smooth_iterations"]))
            x = refinement_input(sampler, context, s, n, images)
            z = sampler.to_vertices(self.predict(x)) * REFINE_SCALE
            z = laplacian_smooth(z, context.adjacency, int(self.config["z_smooth_iterations"]))
            p = s + z[:, None] * n
        self.timings["total_s"] = time.perf_counter() - t0
        return p
