"""The completion network (paper section 3): a U-Net in the body's UV layout, canonical
star pose, self-supervised with real SNS hole masks of other samples.

Training sample i with its own holes H_o gets the hole mask H_r of another sample j
(sometimes the union of two: large holes): H_sup = H_r (1 - H_o) + H_o. The network sees
``uvmaps.completion_input`` with H_sup and predicts the displacement map (units DISP_SCALE);
the loss is the squared error on the artificially hidden texels H_sup - H_o only, divided by
their number (:func:`hidden_loss`).

``LearnedCompleter`` implements ``completion.Completer``: the prediction fills the holes,
known vertices keep their sampled displacement, and the step between them at a hole's rim
is feathered away: the residual (known - predicted) on the fixed vertices is diffused into
the hole by ``rim_iterations`` Jacobi sweeps of the harmonic equation started from 0
(:func:`rim_correction`: full correction at the rim, fading over a few centimetres, the
network's shape deeper inside; a sparse mat-vec per sweep, no solve). Known vertices keep
their displacement; face / hands / feet replacement works as in the classical fill.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..registration.completion import CompletionInput, CompletionSettings, part_mask, smooth_fill
from ..mesh_ops import dilate_vertex_mask
from . import require_torch
from .uvmaps import DISP_SCALE, N_COMPLETION_INPUTS, UVSampler, completion_channels, completion_input

KIND = "completion"
DEFAULT_CONFIG = {"in_channels": N_COMPLETION_INPUTS, "out_channels": 1, "width": 16, "levels": 4, "resolution": 128}


def build_net(config: dict):
    """A fresh ``unet.UNet`` for ``config`` (DEFAULT_CONFIG keys)."""
    from .weights import build_unet

    return build_unet(config)


def hidden_loss(pred, target, region):
    """Mean over the batch of sum(region (pred - target)^2) / sum(region): tensors
    (B, 1, R, R); ``region`` 1 on the artificially hidden texels. A sample with an empty
    region adds 0."""
    torch = require_torch()
    area = region.sum(dim=(1, 2, 3))
    err = (region * (pred - target) ** 2).sum(dim=(1, 2, 3))
    return (err / torch.clamp(area, min=1.0)).mean()


def hole_masks(data: dict) -> np.ndarray:
    """(S, R, R) bool SNS holes H_o of a dataset: covered texels with under half their vertices known."""
    return (data["known"] < 0.5) & (data["coverage"] > 0)[None]


def artificial_batch(data: dict, index: np.ndarray, rng: np.random.Generator, union_p: float = 0.3
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs (B, 12, R, R), targets (B, 1, R, R) and loss regions (B, 1, R, R) float32 for
    samples ``index`` (B,) of ``data`` (arrays ``disp`` (S, R, R), ``known`` (S, R, R), ``pos`` /
    ``nrm`` (S, R, R, 3), ``coverage`` (R, R)); each gets the SNS holes of another random
    sample, with probability ``union_p`` the union of two others."""
    holes = hole_masks(data)
    s = len(holes)
    index = np.asarray(index)
    other = (index + rng.integers(1, s, len(index))) % s
    extra = (index + rng.integers(1, s, len(index))) % s
    h_r = holes[other] | (holes[extra] & (rng.random(len(index)) < union_p)[:, None, None])
    h_o = holes[index]
    h_sup = h_r | h_o
    region = (h_sup & ~h_o).astype(np.float32)
    x = completion_input(h_sup, data["disp"][index], data["pos"][index], data["nrm"][index],
                         np.broadcast_to(data["coverage"], h_o.shape))
    return x, data["disp"][index][:, None].astype(np.float32), region[:, None]


def rim_correction(adjacency, residual: np.ndarray, fixed: np.ndarray, iterations: int) -> np.ndarray:
    """(N,) correction: ``residual`` on ``fixed`` (N,) bool vertices, and on the free ones
    ``iterations`` Jacobi sweeps of "each free vertex = mean of its neighbours" from 0."""
    degree = np.maximum(np.asarray(adjacency.sum(axis=1)).ravel(), 1.0)
    r = np.where(fixed, residual, 0.0).astype(np.float64)
    free = ~fixed
    for _ in range(int(iterations)):
        r[free] = (adjacency @ r)[free] / degree[free]
    return r


class LearnedCompleter:
    """``Completer`` backed by trained weights (``weights.read_weights(path, "completion")``).

    ``settings``: dilation and part replacement as in ``ClassicalCompleter`` (``method`` is
    not used); ``rim_iterations``: sweeps of :func:`rim_correction`; ``backend``: what runs
    the network (``backends.load_network``: torch where importable, else numpy); ``base``:
    "rim" (the prediction, its rim residual feathered away) or "biharmonic" (the classical
    biharmonic fill of the data plus the prediction's detail: the prediction minus the
    biharmonic fill of its own values on the fixed vertices, so the network only adds shape
    inside the hole and the data set its level).
    """

    name = "learned"

    def __init__(self, weights_path: str | Path, settings: CompletionSettings | None = None, device: str = "cpu",
                 rim_iterations: int = 60, backend: str = "auto", base: str = "rim"):
        from .backends import load_network

        self.path = Path(weights_path)
        self.config, self.meta, self.net = load_network(self.path, KIND, DEFAULT_CONFIG, device, backend)
        self.settings = settings or CompletionSettings(method="harmonic")
        self.rim_iterations = int(rim_iterations)
        if base not in ("rim", "biharmonic"):
            raise ValueError(f"unknown base {base!r}: rim or biharmonic")
        self.base = base
        self._sampler: tuple | None = None

    def sampler(self, data: CompletionInput) -> UVSampler:
        key = (data.faces.shape, id(data.faces), id(data.corner_uvs))
        if self._sampler is None or self._sampler[0] != key:
            self._sampler = (key, UVSampler(data.faces, data.corner_uvs, len(data.displacement),
                                            int(self.config["resolution"])))
        return self._sampler[1]

    def predict(self, data: CompletionInput, known: np.ndarray | None = None) -> np.ndarray:
        """(N,) displacement (m) the network predicts everywhere, given ``known`` (N,) bool
        (default ``data.known``)."""
        known = data.known if known is None else known
        sampler = self.sampler(data)
        ch = completion_channels(sampler, data.star_vertices, data.star_normals, data.displacement, known)
        hole = (ch["known"] < 0.5) & (ch["coverage"] > 0)
        x = completion_input(hole, ch["disp"], ch["pos"], ch["nrm"], ch["coverage"])
        y = self.net(x[None])[0, 0]
        return sampler.to_vertices(y.astype(np.float64)) * DISP_SCALE

    def complete(self, data: CompletionInput) -> np.ndarray:
        """(N,) completed displacement: known vertices keep theirs unless dilated away or replaced."""
        s = self.settings
        _, adj = data.operators()
        known = data.known & ~dilate_vertex_mask(~data.known, adj, s.dilate_rings)
        pred = self.predict(data, known)
        values = np.where(known, data.displacement, pred)
        fixed = known
        if data.parts_to_replace(s):
            parts = part_mask(data.vertex_part, data.part_labels, data.parts_to_replace(s))
            band = dilate_vertex_mask(parts, adj, s.blend_rings) & ~parts
            fixed = (known & ~band) | parts
            values = np.where(parts, 0.0, values)
        if self.base == "biharmonic":
            lap, _ = data.operators()
            out = smooth_fill(lap, values, fixed) + pred - smooth_fill(lap, pred, fixed)
        else:
            out = pred + rim_correction(adj, values - pred, fixed, self.rim_iterations)
        out[fixed] = values[fixed]
        return out
