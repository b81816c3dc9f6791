"""What runs a U-Net read from a weights file: torch where it is importable (as before, and
the only way onto a GPU), else the numpy forward pass (``numpy_unet``; the extension zips
carry no torch). Either is a callable (B, C_in, R, R) float32 array -> (B, C_out, R, R)
float32 array with a ``backend`` name, "torch" or "numpy"."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import require_torch
from .numpy_unet import NumpyUNet
from .weights import build_unet, check_state, read_weights

BACKENDS = ("auto", "torch", "numpy")


def torch_importable() -> bool:
    """Whether ``import torch`` works here (imports it: a few seconds the first time)."""
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


class TorchNetwork:
    """A torch module in eval mode on ``device``, called with numpy arrays (no gradients)."""

    backend = "torch"

    def __init__(self, module, device):
        self.module, self.device = module, device

    def __call__(self, x: np.ndarray) -> np.ndarray:
        torch = require_torch()
        with torch.no_grad():
            return self.module(torch.from_numpy(x).to(self.device)).cpu().numpy()


def load_network(path: str | Path, kind: str, default_config: dict, device: str = "cpu", backend: str = "auto"):
    """(config, meta, network) from a weights file of ``kind``: ``config`` is ``default_config``
    updated with the file's, ``network`` a :class:`TorchNetwork` or ``NumpyUNet``. ``backend``
    "auto": torch when importable or when ``device`` is not "cpu", else numpy. WeightsError
    (one line) on a missing, corrupt or mismatched file; TorchMissing when torch is needed and
    absent; ``numpy_layers.UnknownLayer`` when the layout has a layer numpy lacks."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown network backend {backend!r}: choose from {', '.join(BACKENDS)}")
    path = Path(path)
    blob = read_weights(path, kind)
    config = {**default_config, **blob["config"]}
    layout = check_state(config, blob["state_dict"], path.name)
    if backend == "auto":
        backend = "torch" if device != "cpu" or torch_importable() else "numpy"
    if backend == "numpy":
        if device != "cpu":
            raise ValueError(f"the numpy network runs on the CPU, not on {device!r}")
        return config, blob.get("meta", {}), NumpyUNet(layout, blob["state_dict"])
    torch = require_torch()
    net = build_unet(config)
    net.load_state_dict({k: torch.from_numpy(v) for k, v in blob["state_dict"].items()})
    net.eval()
    dev = torch.device(device)
    net.to(dev)
    return config, blob.get("meta", {}), TorchNetwork(net, dev)
