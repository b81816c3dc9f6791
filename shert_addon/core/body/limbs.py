"""Limbs of a body model: which named part (left forearm, right thigh, head, ...) each
vertex belongs to, from its most weighted bone (anny and SMPL-X bone names)."""
from __future__ import annotations

import numpy as np

# limb of a bone, by name fragments; the first match wins
_LIMB_RULES = (("hand", ("wrist", "finger", "metacarpal", "index", "middle", "ring", "pinky", "thumb")),
               ("forearm", ("lowerarm", "elbow")), ("upper arm", ("upperarm", "shoulder")),
               ("shin", ("lowerleg", "knee")), ("thigh", ("upperleg", "hip")),
               ("foot", ("foot", "toe", "ankle")), ("head", ("head", "neck", "jaw", "eye")))


def limb_of_bone(name: str) -> str | None:
    """'left forearm', 'right thigh', 'head', ... for a bone name, or None (torso)."""
    low = name.lower()
    limb = next((limb for limb, keys in _LIMB_RULES if any(k in low for k in keys)), None)
    if limb is None or limb == "head":
        return limb
    side = "left" if low.endswith(".l") or low.startswith("left") else "right" if (
        low.endswith(".r") or low.startswith("right")) else None
    return f"{side} {limb}" if side else None


def vertex_limbs(bone_names, skin_indices: np.ndarray, skin_weights: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """(V,) int limb index of each vertex (its most weighted bone's limb; -1 torso) from
    skinning (V, K) indices / weights, and the limb names (sorted)."""
    names = sorted({n for n in map(limb_of_bone, bone_names) if n})
    index = {n: i for i, n in enumerate(names)}
    bone_limb = np.array([index.get(limb_of_bone(b), -1) for b in bone_names])
    rows = np.arange(len(skin_weights))
    dominant = np.asarray(skin_indices)[rows, np.argmax(skin_weights, axis=1)]
    return bone_limb[dominant], names


def limb_mask(limbs: np.ndarray, names: list[str], words: tuple[str, ...]) -> np.ndarray:
    """(V,) bool: vertices on limbs whose name contains any of ``words`` ("thigh", "arm", ...)."""
    return np.isin(limbs, [i for i, n in enumerate(names) if any(w in n for w in words)])
