"""``unet.UNet``'s forward pass in numpy (float32, no torch), from a layout and its state dict.

Same topology as the torch module: down blocks with 2x2 average pooling before every level
but the first, up blocks on the bilinearly upsampled coarser map concatenated with the skip
of their level, then the head. Matches torch to ~1e-6 relative (summation order differs).
"""
from __future__ import annotations

import numpy as np

from .numpy_layers import LAYERS, avg_pool2, check_known, resize_bilinear
from .unet_layout import PARAMETERS, Layer, UNetLayout, named_layers, parameter_shapes


def _steps(state: dict, prefix: str, layers: tuple[Layer, ...]) -> list[tuple[Layer, dict]]:
    """(layer, its tensors {name: float32 array}) for ``layers`` named ``prefix.<j>``."""
    return [(layer, {p: np.ascontiguousarray(state[f"{prefix}.{j}.{p}"], np.float32)
                     for p in PARAMETERS[layer.kind](*layer.args)}) for j, layer in enumerate(layers)]


def _run(steps: list[tuple[Layer, dict]], x: np.ndarray) -> np.ndarray:
    for layer, tensors in steps:
        x = LAYERS[layer.kind](x, tensors, *layer.args)
    return x


class NumpyUNet:
    """Callable: (B, C_in, H, W) float32 -> (B, C_out, H, W) float32. ``state``: {name: array}
    with exactly ``unet_layout.parameter_shapes(layout)`` (``weights.check_state`` says what
    differs); ``numpy_layers.UnknownLayer`` for a layer kind numpy lacks."""

    backend = "numpy"

    def __init__(self, layout: UNetLayout, state: dict):
        check_known(layer.kind for _, layer in named_layers(layout))
        shapes = parameter_shapes(layout)
        if set(state) != set(shapes) or any(np.shape(state[k]) != s for k, s in shapes.items()):
            raise ValueError("NumpyUNet: the state dict does not match the layout")
        self.down = [_steps(state, f"down.{i}", block) for i, block in enumerate(layout.down)]
        self.up = [_steps(state, f"up.{i}", block) for i, block in enumerate(layout.up)]
        self.head = [(layout.head, {p: np.ascontiguousarray(state[f"head.{p}"], np.float32)
                                    for p in PARAMETERS[layout.head.kind](*layout.head.args)})]
        self.in_channels = layout.down[0][0].args[0]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, np.float32)
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"NumpyUNet: input {x.shape}, expected (B, {self.in_channels}, H, W)")
        skips = []
        for k, block in enumerate(self.down):
            if k:
                x = avg_pool2(x)
            x = _run(block, x)
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1])):
            x = _run(block, np.concatenate([resize_bilinear(x, skip.shape[-2:]), skip], axis=1))
        return _run(self.head, x)
