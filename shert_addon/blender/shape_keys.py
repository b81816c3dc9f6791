"""Shape keys from arrays: a Basis (the mesh as it is) and keys at basis + offsets."""
from __future__ import annotations

import numpy as np


def set_shape_keys(obj, keys) -> list:
    """Add (or replace, by name) shape keys on a mesh object. ``keys``: iterable of
    (name, offsets (N, 3) metres in the mesh's local space, slider_min, slider_max, value).
    A Basis key is made from the mesh first when it has none. Returns the key blocks."""
    me = obj.data
    n = len(me.vertices)
    if me.shape_keys is None:
        obj.shape_key_add(name="Basis", from_mix=False)
    blocks = me.shape_keys.key_blocks
    basis = np.empty(n * 3, dtype=np.float32)
    me.shape_keys.reference_key.data.foreach_get("co", basis)
    made = []
    for name, offsets, lo, hi, value in keys:
        offsets = np.asarray(offsets, dtype=np.float64)
        if offsets.shape != (n, 3):
            raise ValueError(f"shape key {name!r}: expected offsets ({n}, 3), got {offsets.shape}")
        old = blocks.get(name)
        if old is not None:
            obj.shape_key_remove(old)
        key = obj.shape_key_add(name=name, from_mix=False)
        key.data.foreach_set("co", (basis + offsets.astype(np.float32).ravel()))
        key.slider_min, key.slider_max = float(lo), float(hi)
        key.value = float(value)
        made.append(key)
    me.update()
    return made


def scale_shape_keys(me, factor: float) -> None:
    """Multiply every shape key's coordinates of mesh data ``me`` by ``factor``."""
    if me.shape_keys is None:
        return
    for key in me.shape_keys.key_blocks:  # a handful of keys; the coordinates move in bulk
        co = np.empty(len(key.data) * 3, dtype=np.float32)
        key.data.foreach_get("co", co)
        key.data.foreach_set("co", co * np.float32(factor))
