"""Body parameters (shape + pose) and the files they live in.

Accepted files (``load_body_params``):
- ``.json`` written by SHERT: ``{"body_model": "anny"|"smplx", "shape": [...] | {name: value},
  "rotations": {bone: [rx, ry, rz]} | [[rx, ry, rz], ...], "translation": [x, y, z]}``:
  rotations are axis-angle (radians) in each bone's rest frame, Blender's pose-bone
  convention, Z up, metres.
- SMPL-X parameter files (``.npz``, ``.pkl``, ``.json``) with the usual keys:
  ``betas``, ``global_orient`` (3), ``body_pose`` (63), ``jaw_pose``, ``leye_pose``,
  ``reye_pose`` (3 each), ``left_hand_pose``, ``right_hand_pose`` (45 each, full
  axis-angle; PCA hand poses are refused), ``transl`` (3); SMPL-X's Y-up frame.
  Missing keys are zero; a leading batch dimension of 1 is accepted.
"""
from __future__ import annotations

import json
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .body.base import BodyModel, BodyModelError, Pose

SMPLX_POSE_KEYS = [("global_orient", 1), ("body_pose", 21), ("jaw_pose", 1), ("leye_pose", 1), ("reye_pose", 1),
                   ("left_hand_pose", 15), ("right_hand_pose", 15)]


class ParamsFileError(ValueError):
    """A body-parameter file cannot be read (message says what to fix)."""


@dataclass
class BodyParams:
    """shape (S,) and pose for a named body model."""

    body_model: str
    shape: np.ndarray
    pose: Pose

    def to_json_dict(self, body: BodyModel) -> dict:
        return {
            "body_model": self.body_model,
            "shape": dict(zip(body.shape_names, map(float, self.shape))),
            "rotations": {n: list(map(float, r)) for n, r in zip(body.bone_names, self.pose.rotations)},
            "translation": list(map(float, self.pose.translation)),
        }


class _SafeUnpickler(pickle.Unpickler):
    """Unpickles plain containers and numpy arrays only (no arbitrary code)."""

    ALLOWED = {("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "_reconstruct"),
               ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
               ("numpy._core.multiarray", "scalar"), ("builtins", "dict"), ("builtins", "list"),
               ("collections", "OrderedDict")}

    def find_class(self, module, name):
        if (module, name) in self.ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")


def _read_mapping(path: Path) -> dict:
    suffix = path.suffix.lower()
    try:
        if suffix == ".json":
            return json.loads(path.read_text())
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        if suffix == ".pkl":
            with open(path, "rb") as fh:
                data = _SafeUnpickler(fh, encoding="latin1").load()
            if not isinstance(data, dict):
                raise ParamsFileError(f"{path.name}: expected a dict of arrays in the pickle")
            return data
    except ParamsFileError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parse failure becomes one clear line
        raise ParamsFileError(f"cannot read body parameters {path.name}: {exc}") from None
    raise ParamsFileError(f"unsupported body-parameter file {path.name}: use .json, .npz or .pkl")


def _vector(data: dict, key: str, size: int) -> np.ndarray:
    if key not in data or data[key] is None:
        return np.zeros(size)
    v = np.asarray(data[key], dtype=np.float64).reshape(-1)
    if v.size != size:
        hint = " (PCA hand poses are not supported: save full 45-value hand poses)" if "hand" in key else ""
        raise ParamsFileError(f"{key} has {v.size} values, expected {size}{hint}")
    return v


def body_params_from_mapping(data: dict, body: BodyModel) -> BodyParams:
    """Interpret a parameter mapping for ``body`` (SHERT JSON or SMPL-X keys)."""
    if "rotations" in data or "body_model" in data:
        model = str(data.get("body_model", body.name))
        if model != body.name:
            raise ParamsFileError(f"parameters are for body model {model!r}, but {body.name!r} is selected")
        shape = data.get("shape", None)
        if isinstance(shape, dict):
            unknown = set(shape) - set(body.shape_names)
            if unknown:
                raise ParamsFileError(f"unknown shape parameters {sorted(unknown)}; {body.name} has {body.shape_names}")
            shape = [shape.get(n, d) for n, d in zip(body.shape_names, body.default_shape())]
        shape = body.default_shape() if shape is None else np.asarray(shape, dtype=np.float64)
        rot = data.get("rotations", {})
        rotations = np.zeros((body.n_bones, 3))
        if isinstance(rot, dict):
            unknown = set(rot) - set(body.bone_names)
            if unknown:
                raise ParamsFileError(f"unknown bones {sorted(unknown)[:5]} for body model {body.name}")
            for name, value in rot.items():
                rotations[body.bone_index(name)] = np.asarray(value, dtype=np.float64).reshape(3)
        else:
            rotations = np.asarray(rot, dtype=np.float64).reshape(body.n_bones, 3)
        return BodyParams(body.name, shape, Pose(rotations, _vector(data, "translation", 3)))
    if any(k in data for k, _ in SMPLX_POSE_KEYS) or "betas" in data:
        if body.name != "smplx":
            raise ParamsFileError("this is an SMPL-X parameter file: select the SMPL-X body model (--body smplx)")
        betas = np.asarray(data.get("betas", np.zeros(0)), dtype=np.float64).reshape(-1)
        full = np.concatenate([_vector(data, k, 3 * n) for k, n in SMPLX_POSE_KEYS]).reshape(-1, 3)
        pose = body.pose_from_smplx(betas, full, _vector(data, "transl", 3))
        return BodyParams("smplx", body._check(betas), pose)
    raise ParamsFileError("no body parameters found: expected SHERT keys (body_model, shape, rotations, translation) "
                          "or SMPL-X keys (betas, global_orient, body_pose, transl, ...)")


def load_body_params(path: Path | str, body: BodyModel) -> BodyParams:
    path = Path(path)
    if not path.exists():
        raise ParamsFileError(f"body-parameter file not found: {path}")
    return body_params_from_mapping(_read_mapping(path), body)


def save_body_params(path: Path | str, params: BodyParams, body: BodyModel) -> None:
    """Write ``.json`` (SHERT keys) or, for SMPL-X, ``.npz`` / ``.pkl`` / ``.json`` with SMPL-X keys
    when the suffix is .npz/.pkl."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".json":
        path.write_text(json.dumps(params.to_json_dict(body), indent=1))
        return
    if body.name != "smplx" or suffix not in (".npz", ".pkl"):
        raise ParamsFileError(f"cannot save {body.name} parameters as {suffix}: use .json")
    full, transl = body.pose_to_smplx(params.shape, params.pose)
    out, start = {"betas": params.shape[None], "transl": transl[None]}, 0
    for key, n in SMPLX_POSE_KEYS:
        out[key] = full[start:start + n].reshape(1, -1)
        start += n
    if suffix == ".npz":
        np.savez(path, **out)
    else:
        with open(path, "wb") as fh:
            pickle.dump(out, fh)


__all__ = ["BodyParams", "ParamsFileError", "load_body_params", "save_body_params", "body_params_from_mapping",
           "BodyModelError"]
