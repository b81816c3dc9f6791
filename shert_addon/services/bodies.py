"""Body models in a Blender session: loaded once per (model, file, gender) and found
again from the armature that represents them (its custom properties)."""
from __future__ import annotations

from functools import lru_cache

from ..core.body import BodyModel, BodyModelError, load_body_model
from ..core.registration.subtemplate import SubTemplate, build_subtemplate

KIND_KEY, PATH_KEY, GENDER_KEY = "shert_body_model", "shert_smplx_path", "shert_gender"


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
