"""Learned stages in UV space: the completion U-Net (paper section 3) and the refinement
network (section 4). Running them needs no torch: weights are read by ``weights`` (a
restricted unpickler) and ``backends`` runs the network with torch where it is importable,
else with the numpy forward pass (``numpy_unet``). Training, the losses and ``unet.UNet``
need torch, imported lazily through :func:`require_torch`, which raises one clear line without it."""
from __future__ import annotations


class TorchMissing(ImportError):
    """PyTorch is not installed (training needs it, and running a network on a GPU)."""


def require_torch():
    """The ``torch`` module, or TorchMissing with what to install."""
    try:
        import torch
    except ImportError as exc:
        raise TorchMissing("this needs PyTorch (training the learned stages, or running them on a GPU): "
                           "pip install torch==2.13.0") from exc
    return torch
