"""The U-Net's layers as data (no torch): what ``unet.UNet`` (torch) builds and
``numpy_unet.NumpyUNet`` runs, and the state-dict names and shapes both expect.

A block is a tuple of :class:`Layer`: ``Layer("conv", (c_in, c_out, k))`` (k x k, odd k,
padding k // 2, with bias), ``Layer("group_norm", (groups, channels))`` (eps 1e-5, affine),
``Layer("silu")``. :func:`unet_layout` gives ``levels`` down blocks (channels width * 2^k at
level k), ``levels - 1`` up blocks (input: the upsampled level k + 1 concatenated with the
skip of level k) and a 1 x 1 head. A new layer kind needs an entry in :data:`PARAMETERS`,
in ``unet.TORCH_LAYERS`` and in ``numpy_layers.LAYERS``.
"""
from __future__ import annotations

from dataclasses import dataclass

NETWORK_KEYS = ("in_channels", "out_channels", "width", "levels")  # the config keys that shape the network


@dataclass(frozen=True)
class Layer:
    """One layer: ``kind`` and its constructor arguments (ints)."""

    kind: str
    args: tuple = ()


@dataclass(frozen=True)
class UNetLayout:
    """down[k]: the block of level k (after 2x2 average pooling for k > 0); up[i]: the block
    that brings level levels - 1 - i back to level levels - 2 - i; head: the output layer."""

    down: tuple[tuple[Layer, ...], ...]
    up: tuple[tuple[Layer, ...], ...]
    head: Layer


# kind -> its tensors' shapes from its arguments (torch's parameter names)
PARAMETERS = {
    "conv": lambda c_in, c_out, k: {"weight": (c_out, c_in, k, k), "bias": (c_out,)},
    "group_norm": lambda groups, channels: {"weight": (channels,), "bias": (channels,)},
    "silu": lambda: {},
}


def conv_block(c_in: int, c_out: int) -> tuple[Layer, ...]:
    """Two 3x3 conv + GroupNorm (8 groups, or 1 when c_out is not a multiple of 8) + SiLU."""
    groups = 8 if c_out % 8 == 0 else 1
    return (Layer("conv", (c_in, c_out, 3)), Layer("group_norm", (groups, c_out)), Layer("silu"),
            Layer("conv", (c_out, c_out, 3)), Layer("group_norm", (groups, c_out)), Layer("silu"))


def unet_layout(in_channels: int, out_channels: int = 1, width: int = 16, levels: int = 4) -> UNetLayout:
    """The layers of ``unet.UNet(in_channels, out_channels, width, levels)``."""
    if min(in_channels, out_channels, width, levels) < 1:
        raise ValueError(f"a U-Net needs positive sizes, not {in_channels, out_channels, width, levels}")
    chans = [width * 2 ** k for k in range(levels)]
    down = tuple(conv_block(c_in, c) for c_in, c in zip([in_channels] + chans[:-1], chans))
    up = tuple(conv_block(chans[k + 1] + chans[k], chans[k]) for k in reversed(range(levels - 1)))
    return UNetLayout(down, up, Layer("conv", (chans[0], out_channels, 1)))


def layout_of(config: dict) -> UNetLayout:
    """:func:`unet_layout` of a weights file's ``config`` (its :data:`NETWORK_KEYS`)."""
    return unet_layout(*(int(config[k]) for k in NETWORK_KEYS))


def named_layers(layout: UNetLayout) -> list[tuple[str, Layer]]:
    """(state-dict prefix, layer) in the order the network runs them: ``down.0.0``, ...,
    ``up.0.0``, ..., ``head`` (torch's module names)."""
    out = [(f"down.{i}.{j}", layer) for i, block in enumerate(layout.down) for j, layer in enumerate(block)]
    out += [(f"up.{i}.{j}", layer) for i, block in enumerate(layout.up) for j, layer in enumerate(block)]
    return out + [("head", layout.head)]


def parameter_shapes(layout: UNetLayout) -> dict[str, tuple[int, ...]]:
    """{state-dict name: shape} of every tensor of ``layout`` (``down.0.0.weight``: (16, 12, 3, 3))."""
    shapes = {}
    for prefix, layer in named_layers(layout):
        if layer.kind not in PARAMETERS:
            raise ValueError(f"unknown U-Net layer kind {layer.kind!r} (unet_layout.PARAMETERS)")
        for name, shape in PARAMETERS[layer.kind](*layer.args).items():
            shapes[f"{prefix}.{name}"] = shape
    return shapes
