"""A small U-Net for UV maps (torch; import this module only after ``require_torch``).

``UNet(in_channels, out_channels, width, levels)``: the layers of ``unet_layout.unet_layout``
(``levels`` resolutions, channels width * 2^k at level k, two 3x3 conv + GroupNorm + SiLU
blocks per level), 2x2 average pooling down, bilinear upsampling and skip concatenation up.
Input (B, C_in, R, R) with R divisible by 2^(levels - 1); output (B, C_out, R, R).
``numpy_unet.NumpyUNet`` runs the same network without torch.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .unet_layout import Layer, unet_layout

TORCH_LAYERS = {
    "conv": lambda c_in, c_out, k: nn.Conv2d(c_in, c_out, k, padding=k // 2),
    "group_norm": lambda groups, channels: nn.GroupNorm(groups, channels),
    "silu": lambda: nn.SiLU(),
}


def torch_layer(layer: Layer) -> nn.Module:
    """The torch module of one layout layer."""
    return TORCH_LAYERS[layer.kind](*layer.args)


class UNet(nn.Module):
    def __init__(self, in_channels: int, out_channels: int = 1, width: int = 16, levels: int = 4):
        super().__init__()
        self.config = {"in_channels": in_channels, "out_channels": out_channels, "width": width, "levels": levels}
        layout = unet_layout(in_channels, out_channels, width, levels)
        self.down = nn.ModuleList(nn.Sequential(*map(torch_layer, block)) for block in layout.down)
        self.up = nn.ModuleList(nn.Sequential(*map(torch_layer, block)) for block in layout.up)
        self.head = torch_layer(layout.head)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for k, block in enumerate(self.down):
            if k:
                x = F.avg_pool2d(x, 2)
            x = block(x)
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1])):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], dim=1))
        return self.head(x)
