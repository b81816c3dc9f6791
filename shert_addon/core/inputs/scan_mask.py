"""Exclusion masks: scan regions (hair, props, a loose garment) that neither the fit nor SNS
may use. A per-vertex value (a vertex group weight, an attribute, a colour channel) over
``THRESHOLD`` marks a vertex; every face with such a corner is dropped from the scan before
anything reads it, so the fit never samples it and no SNS ray can hit it (the template
there is sampled from what lies behind, or becomes a hole that completion fills)."""
from __future__ import annotations

import numpy as np

EXCLUDE_NAME = "SHERT exclude"  # the vertex group / attribute name the add-on reads on a scan object
THRESHOLD = 0.5


class MaskError(ValueError):
    """The mask cannot be used (one-line message)."""


def vertex_mask(values: np.ndarray, n_vertices: int) -> np.ndarray:
    """(N,) bool: vertices whose value (N,) is over ``THRESHOLD`` (NaN: not excluded)."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if values.shape != (n_vertices,):
        raise MaskError(f"exclusion mask: expected {n_vertices} values, got {values.shape[0]}")
    return np.nan_to_num(values, nan=0.0) > THRESHOLD


def excluded_faces(faces: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(T,) bool: faces (T, 3) with at least one excluded corner (``mask`` (N,) bool)."""
    faces = np.asarray(faces)
    return np.asarray(mask, bool)[faces].any(axis=1) if len(faces) else np.zeros(0, bool)


def drop_excluded(data: dict, mask: np.ndarray) -> tuple[dict, int]:
    """The scan dict (``vertices`` (S, 3), ``faces`` (T, 3), optional ``vertex_colors`` (S, 4),
    ``texture_uvs`` / ``corner_uvs`` (T, 3, 2)) without the faces touching ``mask`` (S,) bool
    and without the vertices no face uses any more (order kept, so an unmasked scan comes
    back identical). Returns (new dict, faces removed); other keys are copied as they are.
    MaskError if nothing is left."""
    faces = np.asarray(data["faces"])
    drop = excluded_faces(faces, mask)
    if not drop.any():
        return dict(data), 0
    if drop.all():
        raise MaskError(f"the exclusion mask covers the whole scan ({len(faces)} faces): paint only what to leave out")
    keep_faces = faces[~drop]
    used = np.zeros(len(data["vertices"]), bool)
    used[keep_faces.ravel()] = True
    remap = np.cumsum(used) - 1
    out = dict(data)
    out["vertices"] = np.asarray(data["vertices"])[used]
    out["faces"] = remap[keep_faces].astype(faces.dtype)
    if data.get("vertex_colors") is not None:
        out["vertex_colors"] = np.asarray(data["vertex_colors"])[used]
    for key in ("texture_uvs", "corner_uvs"):
        if data.get(key) is not None:
            out[key] = np.asarray(data[key])[~drop]
    return out, int(drop.sum())


def apply_exclusion(data: dict, name: str) -> dict:
    """The adapter's scan dict with its ``values`` (S,) (the mask attribute's per-vertex values,
    or None without one) applied: excluded faces dropped (``drop_excluded``), ``values`` and
    ``attribute_names`` removed, ``excluded_faces`` (count) set and a line appended to
    ``notes`` when something was left out."""
    data = dict(data)
    values = data.pop("values", None)
    data.pop("attribute_names", None)
    data["excluded_faces"] = 0
    if values is None:
        return data
    data, n = drop_excluded(data, vertex_mask(values, len(data["vertices"])))
    data["excluded_faces"] = n
    if n:
        data["notes"] = list(data.get("notes", [])) + [f"{n} scan faces left out ({name!r} mask): not fitted, "
                                                       "not sampled"]
    return data
