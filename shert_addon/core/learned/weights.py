"""Network weight files: one ``torch.save`` dict per network, checked on load.

Format: {"format": "shert-weights", "version": 1, "kind": "completion" | "refinement",
"config": the network's constructor arguments plus "resolution", "state_dict": tensors,
"meta": training facts (steps, losses, data)}. Loading says plainly what is wrong with a
missing, unreadable, foreign or mismatched file (``WeightsError``); nothing else changes.
"""
from __future__ import annotations

import json
from pathlib import Path

from . import require_torch

FORMAT, VERSION = "shert-weights", 1


class WeightsError(ValueError):
    """A weights file cannot be used (the message says why and what to do)."""


def _plain(value):
    """``value`` as plain JSON types (numpy scalars / arrays become numbers / lists), so the
    file loads with ``torch.load(weights_only=True)``."""
    return json.loads(json.dumps(value, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def save_weights(path: str | Path, kind: str, model, config: dict, meta: dict | None = None) -> None:
    """Write ``model``'s weights with its ``config`` (dict of plain values) to ``path``."""
    torch = require_torch()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": FORMAT, "version": VERSION, "kind": kind, "config": _plain(dict(config)),
                "state_dict": state, "meta": _plain(dict(meta or {}))}, tmp)
    tmp.replace(path)


def read_weights(path: str | Path, kind: str) -> dict:
    """The checked dict of a weights file for network ``kind``; WeightsError when missing,
    corrupt, of another kind / format version, or without config / state_dict."""
    torch = require_torch()
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{kind} weights not found: {path} (train them with "
                           f"`python -m shert_addon train {kind} --out {path.name}` or use the classical path)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle / zip errors vary by corruption
        raise WeightsError(f"{path.name}: not a readable weights file ({type(exc).__name__}): "
                           "the file is corrupt or truncated; retrain or restore it") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise WeightsError(f"{path.name}: not a SHERT weights file")
    if blob.get("version") != VERSION:
        raise WeightsError(f"{path.name}: weights format version {blob.get('version')}, this add-on reads {VERSION}")
    if blob.get("kind") != kind:
        raise WeightsError(f"{path.name}: holds {blob.get('kind')} weights, {kind} weights are needed")
    if not isinstance(blob.get("config"), dict) or not isinstance(blob.get("state_dict"), dict):
        raise WeightsError(f"{path.name}: no network configuration or tensors")
    return blob


def load_state(model, blob: dict, name: str) -> None:
    """Load ``blob['state_dict']`` into ``model``; WeightsError on missing / extra / misshapen tensors."""
    own = model.state_dict()
    theirs = blob["state_dict"]
    missing = sorted(set(own) - set(theirs))
    extra = sorted(set(theirs) - set(own))
    shapes = [k for k in own if k in theirs and tuple(own[k].shape) != tuple(theirs[k].shape)]
    if missing or extra or shapes:
        what = ", ".join(x for x in (f"{len(missing)} missing" if missing else "",
                                     f"{len(extra)} unexpected" if extra else "",
                                     f"{len(shapes)} of another shape, e.g. {shapes[0]}" if shapes else "") if x)
        raise WeightsError(f"{name}: the weights do not match the network ({what} tensors): "
                           "retrain with this version")
    model.load_state_dict(theirs)


def build_unet(config: dict):
    """A fresh ``unet.UNet`` for ``config`` (``in_channels``, ``out_channels``, ``width``, ``levels``)."""
    require_torch()
    from .unet import UNet

    return UNet(int(config["in_channels"]), int(config["out_channels"]), int(config["width"]), int(config["levels"]))


def load_network(path: str | Path, kind: str, default_config: dict, device: str = "cpu"):
    """(config, meta, network in eval mode on ``device``, torch device) from a weights file of
    ``kind``; ``config`` is ``default_config`` updated with the file's. WeightsError (one
    line) on a missing, corrupt or mismatched file."""
    torch = require_torch()
    path = Path(path)
    blob = read_weights(path, kind)
    config = {**default_config, **blob["config"]}
    net = build_unet(config)
    load_state(net, blob, path.name)
    net.eval()
    dev = torch.device(device)
    net.to(dev)
    return config, blob.get("meta", {}), net, dev

