"""Output folders of the monocular reconstructions ECON and ICON: their clothed mesh and their
SMPL-X parameters, brought into the body's frame (metres, Z up) so they register without fitting.

Layouts (``<out>`` is their ``-out_dir``, default ``./results``; ``<name>`` the image name):

- ECON: ``<out>/econ/obj/<name>_0_full.obj`` (the clothed mesh), ``<name>_smpl_00.obj`` (the
  SMPL-X body, 10,475 vertices) and ``<name>_smpl_00.npy`` (``np.save`` of a dict: ``betas``,
  ``global_orient``, ``body_pose``, ``jaw_pose``, ``left_hand_pose``, ``right_hand_pose``
  (axis-angle), ``transl``, ``scale``, ``expression``; torch tensors or arrays). Their meshes
  are ``((M + transl) * scale) * (1, -1, -1)`` with M the SMPL-X model's output (Y up).
- ICON: ``<out>/icon-filter/obj/<name>_refine.obj`` (else ``_recon.obj``), ``<name>_smpl.obj``
  and ``<name>_smpl.npy`` (dict: ``betas``, ``pose`` (body), ``orient``, ``trans``; rotations as
  axis-angle, 6D or matrices); no scale is saved, so the ``_smpl.obj`` body is required.

When the SMPL-X body mesh is there, the frame is measured, not assumed: the similarity
transform (scale, rotation or reflection, translation) that maps the body posed by the
parameters onto that mesh, vertex to vertex; a poor fit is refused (the parameters are not
this mesh's). Without it, ECON's convention above is applied with its saved ``scale``.

Pure numpy; their tensors are read without torch (``torch_pickle``: a restricted unpickler).
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..body.smplx import SMPLX_VERTEX_COUNT
from ..body.lbs import matrix_to_rotvec
from .scan_checks import Y_UP_TO_Z_UP
from .torch_pickle import TensorUnpickler

ECON_FLIP = np.diag([1.0, -1.0, -1.0])  # ECON's saved meshes: SMPL-X frame -> theirs (a rotation)
MAX_BODY_MISFIT = 0.02  # RMS of the aligned body, as a share of its height


class ReconstructionError(ValueError):
    """An ECON / ICON folder cannot be used (message says what to fix)."""


@dataclass
class ReconstructionFiles:
    """The files of one reconstruction: kind "econ" / "icon", mesh, params (.npy/.pkl), body mesh or None."""

    kind: str
    name: str
    mesh: Path
    params: Path
    body_mesh: Path | None


def find_reconstruction(folder: str | Path, name: str | None = None) -> ReconstructionFiles:
    """Locate an ECON or ICON result under ``folder`` (the ``obj`` folder or any parent up to
    ``<out>``); ``name`` picks one image when there are several."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ReconstructionError(f"{folder} is not a folder (give ECON's / ICON's output folder)")
    found = []
    for pattern, kind, tail in (("*_smpl_00.npy", "econ", "_smpl_00"), ("*_smpl_00.pkl", "econ", "_smpl_00"),
                                ("*_smpl.npy", "icon", "_smpl"), ("*_smpl.pkl", "icon", "_smpl")):
        for depth in ("", "*/", "*/*/"):
            for p in sorted(folder.glob(depth + pattern)):
                found.append((kind, p.name[: -len(tail) - len(p.suffix)], p))
    if name is not None:
        found = [f for f in found if f[1] == name]
    names = sorted({f[1] for f in found})
    if not found:
        what = f" for {name!r}" if name else ""
        raise ReconstructionError(f"no ECON (<name>_smpl_00.npy) or ICON (<name>_smpl.npy) parameters{what} under "
                                  f"{folder}")
    if len(names) > 1:
        raise ReconstructionError(f"{folder} holds several reconstructions ({', '.join(names[:5])}): pick one "
                                  "with --econ-name")
    kind, stem, params = found[0]
    d = params.parent
    meshes = ([f"{stem}_0_full.obj", f"{stem}_full.obj", f"{stem}_0_BNI.obj"] if kind == "econ"
              else [f"{stem}_refine.obj", f"{stem}_recon.obj"])
    mesh = next((d / m for m in meshes if (d / m).exists()), None)
    if mesh is None:
        raise ReconstructionError(f"{d}: no clothed mesh beside {params.name} (expected {' or '.join(meshes)})")
    body = d / (f"{stem}_smpl_00.obj" if kind == "econ" else f"{stem}_smpl.obj")
    return ReconstructionFiles(kind, stem, mesh, params, body if body.exists() else None)


def read_obj_vertices(path: str | Path) -> np.ndarray:
    """(N, 3) float64 ``v`` lines of an OBJ in file order (their body mesh: order is the semantics)."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        rows = [line.split()[1:4] for line in fh if line.startswith("v ")]
    return np.asarray(rows, np.float64).reshape(-1, 3)


def read_params_file(path: str | Path) -> dict:
    """The parameter dict of an ECON / ICON ``.npy`` (``np.save`` of a dict) or ``.pkl``, as float arrays."""
    path = Path(path)
    try:
        raw = path.read_bytes()
        if path.suffix.lower() == ".npy":
            header = io.BytesIO(raw)
            fmt = np.lib.format
            read_header = fmt.read_array_header_1_0 if fmt.read_magic(header) == (1, 0) else fmt.read_array_header_2_0
            if read_header(header)[2].hasobject:  # a pickled dict: np.save(path, dict, allow_pickle=True)
                obj = TensorUnpickler(header, encoding="latin1").load()
                obj = obj.item() if isinstance(obj, np.ndarray) else obj
            else:
                obj = np.load(io.BytesIO(raw), allow_pickle=False)
        else:
            obj = TensorUnpickler(io.BytesIO(raw), encoding="latin1").load()
    except Exception as exc:  # noqa: BLE001 - any parse failure becomes one line
        raise ReconstructionError(f"cannot read {path.name}: {exc.__class__.__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise ReconstructionError(f"{path.name}: expected a dict of parameters")
    return {str(k): np.asarray(v, dtype=np.float64) for k, v in obj.items() if v is not None}


def _rot6d_to_matrix(x: np.ndarray) -> np.ndarray:
    """(K, 6) 6D rotations (two columns, as ICON / PyMAF) -> (K, 3, 3)."""
    a = x.reshape(-1, 3, 2)
    b1 = a[:, :, 0] / np.linalg.norm(a[:, :, 0], axis=1, keepdims=True)
    a2 = a[:, :, 1] - np.einsum("ki,ki->k", b1, a[:, :, 1])[:, None] * b1
    b2 = a2 / np.linalg.norm(a2, axis=1, keepdims=True)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def _axis_angle(value: np.ndarray, joints: int, key: str) -> np.ndarray:
    """(joints * 3,) axis-angle from axis-angle, 6D or matrix rotations of ``joints`` joints."""
    v = np.asarray(value, np.float64)
    if v.size == joints * 9 and v.shape[-2:] == (3, 3):
        return matrix_to_rotvec(v.reshape(-1, 3, 3)).reshape(-1)
    if v.size == joints * 6:
        return matrix_to_rotvec(_rot6d_to_matrix(v.reshape(-1, 6))).reshape(-1)
    if v.size == joints * 3:
        return v.reshape(-1)
    raise ReconstructionError(f"{key}: {v.shape} is not {joints} rotations (axis-angle, 6D or matrices)")


def smplx_mapping(data: dict, kind: str) -> dict:
    """ECON / ICON keys -> the SMPL-X keys ``params.body_params_from_mapping`` reads (axis-angle,
    full hand poses; ``transl`` as saved: the alignment accounts for their conventions)."""
    alias = {"orient": "global_orient", "pose": "body_pose", "trans": "transl"}
    d = {alias.get(k, k): v for k, v in data.items()}
    out = {}
    for key, joints in (("global_orient", 1), ("body_pose", 21), ("jaw_pose", 1), ("left_hand_pose", 15),
                        ("right_hand_pose", 15)):
        if key in d:
            out[key] = _axis_angle(d[key], joints, key)
    if "body_pose" not in out:
        raise ReconstructionError(f"{kind.upper()} parameters without a body pose (keys: {', '.join(sorted(data))})")
    out["betas"] = d.get("betas", np.zeros(10)).reshape(-1)
    if "transl" in d:
        out["transl"] = d["transl"].reshape(-1)[:3]
    return out


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Least-squares ``dst ~ s * src @ R.T + t`` over corresponding points (N, 3) (Umeyama; R may
    be a reflection). Returns s, R (3, 3), t (3,), RMS residual."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    u, sig, vt = np.linalg.svd(b.T @ a / len(a))
    r = u @ vt
    s = float(sig.sum() / (a ** 2).sum() * len(a))
    t = md - s * ms @ r.T
    rms = float(np.sqrt(((s * src @ r.T + t - dst) ** 2).sum(axis=1).mean()))
    return s, r, t, rms


def to_body_frame(mesh_vertices: np.ndarray, mesh_faces: np.ndarray, posed_body: np.ndarray,
                  body_mesh_vertices: np.ndarray | None, params: dict, kind: str
                  ) -> tuple[np.ndarray, np.ndarray, str]:
    """The clothed mesh (V, 3) / (F, 3) in the body's frame (metres, Z up), where the body
    posed by the parameters is ``posed_body`` (N, 3). With ``body_mesh_vertices`` (their SMPL-X
    mesh, >= N vertices in SMPL-X order) the frame is fitted; else ECON's convention with
    ``params["scale"]``. Returns vertices, faces (re-wound after a reflection) and a note."""
    n = len(posed_body)
    if body_mesh_vertices is not None:
        if len(body_mesh_vertices) < n or len(body_mesh_vertices) not in (n, SMPLX_VERTEX_COUNT):
            raise ReconstructionError(f"their body mesh has {len(body_mesh_vertices)} vertices, not SMPL-X's "
                                      f"{SMPLX_VERTEX_COUNT} (SMPL? SHERT needs the SMPL-X version)")
        s, r, t, rms = similarity(np.asarray(body_mesh_vertices[:n], np.float64), posed_body)
        height = float(np.ptp(posed_body[:, 2]))
        if rms > MAX_BODY_MISFIT * height:
            raise ReconstructionError(f"the {kind.upper()} parameters do not pose the body onto its own body mesh "
                                      f"(misfit {100 * rms:.1f} cm): the files are from different runs, or "
                                      "another SMPL-X model")
        v = s * np.asarray(mesh_vertices, np.float64) @ r.T + t
        flipped = np.linalg.det(r) < 0
        note = f"{kind.upper()} frame fitted on its body mesh: scale {s:.4g}, misfit {1000 * rms:.1f} mm"
    else:
        if "scale" not in params:
            raise ReconstructionError(f"no {kind.upper()} body mesh and no 'scale' in the parameters: keep "
                                      "<name>_smpl_00.obj (ECON) / <name>_smpl.obj (ICON) beside the mesh")
        scale = float(np.asarray(params["scale"]).reshape(-1)[0])
        v = (np.asarray(mesh_vertices, np.float64) @ ECON_FLIP / scale) @ Y_UP_TO_Z_UP.T
        flipped = False
        note = f"{kind.upper()} convention applied: ((M + transl) * {scale:.4g}) * (1, -1, -1)"
    f = np.asarray(mesh_faces)
    return v, (f[:, ::-1].copy() if flipped else f), note
