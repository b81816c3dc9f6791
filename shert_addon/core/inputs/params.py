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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..body.base import BodyModel, BodyModelError, Pose
from .formats import PARAMS
from .json_checks import JSONFormatError, check_keys, has_bool

SMPLX_POSE_KEYS = [("global_orient", 1), ("body_pose", 21), ("jaw_pose", 1), ("leye_pose", 1), ("reye_pose", 1),
                   ("left_hand_pose", 15), ("right_hand_pose", 15)]
SHERT_KEYS = ("format", "version", "body_model", "shape", "rotations", "translation")
SMPLX_KEYS = ("version", "betas", *(k for k, _ in SMPLX_POSE_KEYS), "transl")


class ParamsFileError(ValueError):
    """A body-parameter file cannot be read (message says what to fix)."""


@dataclass
class BodyParams:
    """shape (S,) and pose for a named body model; notes: what loading changed (e.g. clamped
    shape values), for the user."""

    body_model: str
    shape: np.ndarray
    pose: Pose
    notes: list[str] = field(default_factory=list, compare=False)

    def to_json_dict(self, body: BodyModel) -> dict:
        return {
            **PARAMS.header(),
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
            data = json.loads(path.read_text())
            if not isinstance(data, dict):
                raise ParamsFileError(f"{path.name}: expected a JSON object {{\"body_model\": ..., \"shape\": ..., "
                                      f"\"rotations\": ..., \"translation\": [x, y, z]}}, got {_brief(data)}")
            return data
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
    except UnicodeDecodeError:
        raise ParamsFileError(f"cannot read body parameters {path.name}: not a JSON text file") from None
    except Exception as exc:  # noqa: BLE001 - any parse failure becomes one clear line
        raise ParamsFileError(f"cannot read body parameters {path.name}: {exc}") from None
    raise ParamsFileError(f"unsupported body-parameter file {path.name}: use .json, .npz or .pkl")


def _numbers(value, size: int | None, name: str, form: str) -> np.ndarray:
    """``value`` as finite float64 numbers (size of them unless None), else ParamsFileError
    naming the field ``name`` and its expected ``form``."""
    if has_bool(value):  # JSON true / false are not numbers
        raise ParamsFileError(f"{name}: expected {form}, got {_brief(value)}")
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ParamsFileError(f"{name}: expected {form}, got {_brief(value)}") from None
    if size is not None and v.size != size:
        hint = " (PCA hand poses are not supported: save full 45-value hand poses)" if "hand" in name else ""
        raise ParamsFileError(f"{name} has {v.size} values, expected {form}{hint}")
    if not np.isfinite(v).all():
        raise ParamsFileError(f"{name}: values must be finite numbers (found NaN or infinity)")
    return v


def _brief(value) -> str:
    text = json.dumps(value) if isinstance(value, (dict, list, str, int, float, type(None))) else type(value).__name__
    return text if len(text) <= 40 else text[:37] + "..."


def _vector(data: dict, key: str, size: int, form: str | None = None) -> np.ndarray:
    if key not in data or data[key] is None:
        return np.zeros(size)
    return _numbers(data[key], size, key, form or f"{size} numbers")


def _clamp_shape(shape: np.ndarray, body: BodyModel) -> tuple[np.ndarray, list[str]]:
    """Shape values clamped to the body's range (``body.shape_limits()``), and a note per clamped value."""
    limits = body.shape_limits()
    if limits is None:
        return shape, []
    lo, hi = limits
    clamped = np.clip(shape, lo, hi)
    notes = [f"shape {name}={value:g} is outside [{a:g}, {b:g}]: clamped to {c:g}"
             for name, value, a, b, c in zip(body.shape_names, shape, lo, hi, clamped) if value != c]
    return clamped, notes


def _known_keys(data: dict, strict: bool) -> list[str]:
    """Check the mapping's keys and version: ``strict`` (a JSON file) refuses an unknown key;
    otherwise (a .npz / .pkl from another tool) the unknown keys are returned, to be said."""
    shert = "rotations" in data or "body_model" in data or not any(k in data for k in SMPLX_KEYS[1:])
    allowed = SHERT_KEYS if shert else SMPLX_KEYS
    try:
        PARAMS.check_json(data, "parameters", JSONFormatError)
        if strict:
            check_keys(data, allowed, "parameters")
    except JSONFormatError as exc:
        raise ParamsFileError(str(exc).removeprefix("parameters: ")) from None
    return sorted(str(k) for k in data if k not in allowed)


def body_params_from_mapping(data: dict, body: BodyModel, strict: bool = True) -> BodyParams:
    """Interpret a parameter mapping for ``body`` (SHERT JSON or SMPL-X keys). ``strict``:
    unknown keys are refused (JSON); else they are ignored and said in ``notes``."""
    if not isinstance(data, dict):
        raise ParamsFileError(f"expected a mapping of body parameters, got {type(data).__name__}")
    ignored = _known_keys(data, strict)
    params = _params_of(data, body)
    if ignored:
        params.notes.append(f"ignored keys of the parameters file: {', '.join(ignored)}")
    return params


def _params_of(data: dict, body: BodyModel) -> BodyParams:
    if "rotations" in data or "body_model" in data:
        model = str(data.get("body_model", body.name))
        if model != body.name:
            raise ParamsFileError(f"parameters are for body model {model!r}, but {body.name!r} is selected")
        shape = data.get("shape", None)
        if isinstance(shape, dict):
            unknown = set(shape) - set(body.shape_names)
            if unknown:
                raise ParamsFileError(f"unknown shape parameters {sorted(unknown)}; {body.name} has {body.shape_names}")
            shape = [_numbers(shape.get(n, d), 1, f"shape {n}", "a number")[0]
                     for n, d in zip(body.shape_names, body.default_shape())]
        n_shape = len(body.default_shape())
        shape = body.default_shape() if shape is None else _numbers(
            shape, n_shape, "shape", f"{n_shape} numbers or {{name: number}} with names {body.shape_names}")
        shape, notes = _clamp_shape(shape, body)
        rot = data.get("rotations", {})
        rotations = np.zeros((body.n_bones, 3))
        if isinstance(rot, dict):
            unknown = set(rot) - set(body.bone_names)
            if unknown:
                raise ParamsFileError(f"unknown bones {sorted(unknown)[:5]} for body model {body.name}")
            for name, value in rot.items():
                rotations[body.bone_index(name)] = _numbers(value, 3, f"rotations {name}", "[rx, ry, rz] (radians)")
        elif rot is not None:
            rotations = _numbers(rot, 3 * body.n_bones, "rotations",
                                 f"{{bone: [rx, ry, rz]}} or {body.n_bones} x [rx, ry, rz]").reshape(body.n_bones, 3)
        return BodyParams(body.name, shape, Pose(rotations, _vector(data, "translation", 3, "[x, y, z] (metres)")),
                          notes)
    if any(k in data for k, _ in SMPLX_POSE_KEYS) or "betas" in data:
        if body.name != "smplx":
            raise ParamsFileError("this is an SMPL-X parameter file: select the SMPL-X body model (--body smplx)")
        betas = _numbers(data.get("betas", np.zeros(0)), None, "betas", "a list of numbers")
        full = np.concatenate([_vector(data, k, 3 * n) for k, n in SMPLX_POSE_KEYS]).reshape(-1, 3)
        pose = body.pose_from_smplx(betas, full, _vector(data, "transl", 3))
        return BodyParams("smplx", body._check(betas), pose)
    raise ParamsFileError("no body parameters found: expected SHERT keys (body_model, shape, rotations, translation) "
                          "or SMPL-X keys (betas, global_orient, body_pose, transl, ...)")


def load_body_params(path: Path | str, body: BodyModel) -> BodyParams:
    path = Path(path)
    if not path.exists():
        raise ParamsFileError(f"body-parameter file not found: {path}")
    data = _read_mapping(path)
    try:
        return body_params_from_mapping(data, body, strict=path.suffix.lower() == ".json")
    except ParamsFileError as exc:
        raise ParamsFileError(f"body parameters {path.name}: {exc}") from None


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
