"""Network weight files: one ``torch.save`` dict per network, checked on load.

Format: {"format": "shert-weights", "version": 1, "kind": "completion" | "refinement",
"config": the network's constructor arguments plus "resolution", "state_dict": tensors,
"meta": training facts (steps, losses, data)}. Training writes it with torch
(:func:`save_weights`); reading needs no torch (``core.torch_pickle``: the zip read with a
restricted unpickler, tensors as float arrays), so one file serves the torch and the numpy
network. Loading says in one line what is wrong with a missing, unreadable, foreign,
refused, newer or mismatched file (``WeightsError``); nothing else changes.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..inputs.torch_pickle import RefusedObject, load_torch_zip
from . import require_torch
from .unet_layout import NETWORK_KEYS, UNetLayout, layout_of, parameter_shapes

FORMAT, VERSION = "shert-weights", 1


class WeightsError(ValueError):
    """A weights file cannot be used (the message says why and what to do)."""


def _plain(value):
    """``value`` as plain JSON types (numpy scalars / arrays become numbers / lists), so the
    file loads with ``torch.load(weights_only=True)`` and ``torch_pickle``."""
    return json.loads(json.dumps(value, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def save_weights(path: str | Path, kind: str, model, config: dict, meta: dict | None = None) -> None:
    """Write ``model``'s weights with its ``config`` (dict of plain values) to ``path`` (torch)."""
    torch = require_torch()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": FORMAT, "version": VERSION, "kind": kind, "config": _plain(dict(config)),
                "state_dict": state, "meta": _plain(dict(meta or {}))}, tmp)
    tmp.replace(path)


def read_weights(path: str | Path, kind: str) -> dict:
    """The checked dict of a weights file for network ``kind`` (``state_dict`` values numpy
    arrays; no torch needed); WeightsError when missing, corrupt, holding anything but plain
    values and tensors, of another kind / format version, or without config / state_dict."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{kind} weights not found: {path} (train them with "
                           f"`python -m shert_addon train {kind} --out {path.name}` or use the classical path)")
    try:
        blob = load_torch_zip(path)
    except RefusedObject as exc:
        raise WeightsError(f"{path.name}: holds {exc.what}, not only tensors and plain values: refusing to load "
                           "it (use a weights file written by `python -m shert_addon train`)") from None
    except Exception as exc:  # noqa: BLE001 - zip / pickle / EOF errors vary by corruption
        raise WeightsError(f"{path.name}: not a readable weights file ({type(exc).__name__}): "
                           "the file is corrupt or truncated; retrain or restore it") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise WeightsError(f"{path.name}: not a SHERT weights file")
    version = blob.get("version")
    if isinstance(version, int) and version > VERSION:
        raise WeightsError(f"{path.name}: weights format version {version} is newer than this add-on reads "
                           f"({VERSION}): update SHERT")
    if version != VERSION:
        raise WeightsError(f"{path.name}: weights format version {version}, this add-on reads {VERSION}")
    if blob.get("kind") != kind:
        raise WeightsError(f"{path.name}: holds {blob.get('kind')} weights, {kind} weights are needed")
    state = blob.get("state_dict")
    if (not isinstance(blob.get("config"), dict) or not isinstance(state, dict)
            or not all(isinstance(v, np.ndarray) for v in state.values())):
        raise WeightsError(f"{path.name}: no network configuration or tensors")
    return blob


def check_state(config: dict, state: dict, name: str) -> UNetLayout:
    """The U-Net layout of ``config``, after checking that ``state`` ({name: array}) holds
    exactly its tensors; WeightsError on a configuration without the network's sizes or on
    missing / extra / misshapen tensors."""
    try:
        layout = layout_of(config)
    except (KeyError, TypeError, ValueError):
        raise WeightsError(f"{name}: the network configuration needs positive integers "
                           f"{', '.join(NETWORK_KEYS)}") from None
    own = parameter_shapes(layout)
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    shapes = [k for k in own if k in state and tuple(own[k]) != tuple(state[k].shape)]
    if missing or extra or shapes:
        what = ", ".join(x for x in (f"{len(missing)} missing" if missing else "",
                                     f"{len(extra)} unexpected" if extra else "",
                                     f"{len(shapes)} of another shape, e.g. {shapes[0]}" if shapes else "") if x)
        raise WeightsError(f"{name}: the weights do not match the network ({what} tensors): "
                           "retrain with this version")
    return layout


def build_unet(config: dict):
    """A fresh ``unet.UNet`` (torch) for ``config`` (``in_channels``, ``out_channels``, ``width``, ``levels``)."""
    require_torch()
    from .unet import UNet

    return UNet(*(int(config[k]) for k in NETWORK_KEYS))
