"""Body models in a Blender session: loaded once per (model, file, gender) and found
again from the armature that represents them (its custom properties)."""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..blender.scene_query import GENDER_KEY, KIND_KEY, PATH_KEY
from ..core.body import BodyModel, BodyModelError, load_body_model
from ..core.registration.subtemplate import SubTemplate, build_subtemplate


SHAPE_KEY = "shert_shape"  # a body armature's shape parameters (S,)


@lru_cache(maxsize=4)
def get_body(kind: str, smplx_path: str = "", gender: str = "neutral") -> BodyModel:
    return load_body_model(kind, smplx_path or None, gender)


@lru_cache(maxsize=4)
def _subtemplate(kind: str, smplx_path: str, gender: str) -> SubTemplate:
    return build_subtemplate(get_body(kind, smplx_path, gender))


def get_subtemplate(body: BodyModel) -> SubTemplate:
    return _subtemplate(*body_key(body))


def body_key(body: BodyModel) -> tuple[str, str, str]:
    path = str(getattr(body, "path", "") or "")
    return body.name, path, getattr(body, "gender", "neutral")


def tag_rig(rig, body: BodyModel) -> None:
    """Record on an armature which body model it is."""
    kind, path, gender = body_key(body)
    rig[KIND_KEY], rig[PATH_KEY], rig[GENDER_KEY] = kind, path, gender


def body_of_rig(rig) -> BodyModel:
    """The body model an armature was made from (raises BodyModelError if it is not a SHERT body)."""
    if rig is None or rig.type != "ARMATURE" or KIND_KEY not in rig:
        name = "nothing" if rig is None else repr(rig.name)
        raise BodyModelError(f"{name} is not a SHERT body armature: use Add Body first")
    return get_body(str(rig[KIND_KEY]), str(rig.get(PATH_KEY, "")), str(rig.get(GENDER_KEY, "neutral")))


def rig_shape(rig, body: BodyModel) -> np.ndarray:
    """(S,) the shape parameters a body armature carries (the model's default when absent or
    of another length)."""
    shape = np.asarray(rig.get(SHAPE_KEY, body.default_shape()), dtype=np.float64).ravel()
    return shape if len(shape) == len(body.shape_names) else body.default_shape()
