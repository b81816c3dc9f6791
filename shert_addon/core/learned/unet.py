"""A small U-Net for UV maps (torch; import this module only after ``require_torch``).

``UNet(in_channels, out_channels, width, levels)``: ``levels`` resolutions, channels
width * 2^k at level k, two 3x3 conv + GroupNorm + SiLU blocks per level, 2x2 average
pooling down, bilinear upsampling and skip concatenation up. Input (B, C_in, R, R) with R
divisible by 2^(levels - 1); output (B, C_out, R, R).
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def _block(cin: int, cout: int) -> nn.Sequential:
    groups = 8 if cout % 8 == 0 else 1
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.GroupNorm(groups, cout), nn.SiLU(),
                         nn.Conv2d(cout, cout, 3, padding=1), nn.GroupNorm(groups, cout), nn.SiLU())


class UNet(nn.Module):
    def __init__(self, in_channels: int, out_channels: int = 1, width: int = 16, levels: int = 4):
        super().__init__()
        self.config = {"in_channels": in_channels, "out_channels": out_channels, "width": width, "levels": levels}
        chans = [width * 2 ** k for k in range(levels)]
        self.down = nn.ModuleList()
        cin = in_channels
        for c in chans:
            self.down.append(_block(cin, c))
            cin = c
        self.up = nn.ModuleList(_block(chans[k + 1] + chans[k], chans[k]) for k in reversed(range(levels - 1)))
        self.head = nn.Conv2d(chans[0], out_channels, 1)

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
