"""The U-Net's layers in numpy, float32, as torch computes them: maps are (B, C, H, W).

``conv2d`` (stride 1, zero padding k // 2, odd k: im2col, one matmul), ``group_norm``,
``silu``, ``avg_pool2`` (2x2, floor), ``resize_bilinear`` (``F.interpolate(size=...,
mode="bilinear", align_corners=False)``). :data:`LAYERS` runs a ``unet_layout.Layer`` with its
tensors; :func:`check_known` refuses a layout with a kind it lacks.
"""
from __future__ import annotations

import numpy as np


class UnknownLayer(ValueError):
    """The numpy U-Net has no implementation of a layer kind (torch runs it)."""


def conv2d(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """(B, C_out, H, W): ``x`` (B, C_in, H, W) convolved (cross-correlation, as torch) with
    ``weight`` (C_out, C_in, k, k), odd k, zero padding k // 2, plus ``bias`` (C_out,)."""
    b, c, h, w = x.shape
    c_out, c_in, kh, kw = weight.shape
    if c_in != c or kh != kw or kh % 2 == 0:
        raise ValueError(f"conv2d: input {x.shape} with weight {weight.shape} (odd square kernels only)")
    if kh == 1:
        cols = x.reshape(b, c, h * w)
    else:
        p = kh // 2
        padded = np.pad(x, ((0, 0), (0, 0), (p, p), (p, p)))
        cols = np.empty((b, c, kh, kw, h, w), x.dtype)
        for i in range(kh):  # one shifted copy per kernel tap
            for j in range(kw):
                cols[:, :, i, j] = padded[:, :, i:i + h, j:j + w]
        cols = cols.reshape(b, c * kh * kw, h * w)
    out = np.matmul(weight.reshape(c_out, -1), cols)
    out += bias[:, None]
    return out.reshape(b, c_out, h, w)


def group_norm(x: np.ndarray, groups: int, weight: np.ndarray, bias: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    """(B, C, H, W): each sample's ``groups`` channel groups normalised to mean 0, variance 1
    (biased), then scaled by ``weight`` (C,) and shifted by ``bias`` (C,)."""
    b, c, h, w = x.shape
    g = x.reshape(b, groups, -1)
    centred = g - g.mean(axis=2, keepdims=True)
    var = np.mean(centred * centred, axis=2, keepdims=True)
    y = (centred / np.sqrt(var + np.float32(eps))).reshape(b, c, h, w)
    return y * weight[:, None, None] + bias[:, None, None]


def silu(x: np.ndarray) -> np.ndarray:
    """x * sigmoid(x), elementwise (x / (1 + e^-x): e^-x overflows to inf below -88, giving -0)."""
    with np.errstate(over="ignore"):
        return x / (np.float32(1) + np.exp(-x))


def avg_pool2(x: np.ndarray) -> np.ndarray:
    """(B, C, H // 2, W // 2): means of 2x2 cells (an odd last row / column is dropped)."""
    h2, w2 = x.shape[2] // 2, x.shape[3] // 2
    x = x[:, :, :2 * h2, :2 * w2]
    return (x[:, :, 0::2, 0::2] + x[:, :, 0::2, 1::2] + x[:, :, 1::2, 0::2] + x[:, :, 1::2, 1::2]) * np.float32(0.25)


def linear_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Half-pixel linear resampling of n_in samples to n_out, as torch (float32): source
    indices i0, i1 (n_out,) int and their weights w0, w1 (n_out,) float32."""
    scale = np.float32(n_in) / np.float32(n_out)
    src = np.maximum((np.arange(n_out, dtype=np.float32) + np.float32(0.5)) * scale - np.float32(0.5), np.float32(0))
    i0 = np.minimum(src.astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    w1 = src - i0.astype(np.float32)
    return i0, i1, np.float32(1) - w1, w1


def resize_bilinear(x: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(B, C, size[0], size[1]): ``x`` (B, C, H, W) resampled bilinearly, align_corners=False
    (torch's ``F.interpolate(x, size=size, mode="bilinear")``); along W, then along H."""
    (r0, r1, a0, a1), (c0, c1, b0, b1) = linear_taps(x.shape[2], size[0]), linear_taps(x.shape[3], size[1])
    rows = x[..., c0] * b0 + x[..., c1] * b1
    return rows[:, :, r0] * a0[:, None] + rows[:, :, r1] * a1[:, None]


# kind -> f(x, tensors {name: array}, *layer args) -> y
LAYERS = {
    "conv": lambda x, t, c_in, c_out, k: conv2d(x, t["weight"], t["bias"]),
    "group_norm": lambda x, t, groups, channels: group_norm(x, groups, t["weight"], t["bias"]),
    "silu": lambda x, t: silu(x),
}


def check_known(kinds) -> None:
    """UnknownLayer (one line) when a layer kind in ``kinds`` has no numpy implementation."""
    missing = sorted(set(kinds) - set(LAYERS))
    if missing:
        raise UnknownLayer(f"the numpy U-Net has no {', '.join(missing)} layer (numpy_layers.LAYERS): "
                           "install PyTorch to run this network")
