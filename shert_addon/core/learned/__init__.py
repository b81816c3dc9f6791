"""Learned stages in UV space (torch): the completion U-Net (paper section 3) and the
refinement network (section 4). ``uvmaps`` is numpy only; everything that needs torch
imports it lazily through :func:`require_torch`, which raises one clear line without it."""
from __future__ import annotations


class TorchMissing(ImportError):
    """PyTorch is not installed (the learned stages need it; the classical ones do not)."""


def require_torch():
    """The ``torch`` module, or TorchMissing with what to install."""
    try:
        import torch
    except ImportError as exc:
        raise TorchMissing("the learned completion / refinement needs PyTorch: pip install torch==2.13.0 "
                           "(or use --completion biharmonic)") from exc
    return torch
