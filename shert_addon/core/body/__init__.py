"""Body-model providers behind one interface (see ``base.BodyModel``)."""
from __future__ import annotations

from pathlib import Path

from .base import BodyModel, BodyModelError, Pose, PosedBody


def load_body_model(kind: str = "anny", smplx_model: Path | str | None = None, gender: str = "neutral") -> BodyModel:
    """The embedded default (``"anny"``) or SMPL-X from the user's own file or folder."""
    kind = kind.lower()
    if kind == "anny":
        from .anny import AnnyBody
        return AnnyBody()
    if kind == "smplx":
        if not smplx_model:
            raise BodyModelError("SMPL-X needs your own model file: pass --smplx-model PATH (a SMPLX_NEUTRAL.npz or "
                                 "its folder) or set the folder in the add-on preferences")
        from .smplx import SMPLXBody
        return SMPLXBody(smplx_model, gender=gender)
    raise BodyModelError(f"unknown body model {kind!r}: use 'anny' or 'smplx'")


__all__ = ["BodyModel", "BodyModelError", "Pose", "PosedBody", "load_body_model"]
