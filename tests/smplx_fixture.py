"""Builds a small SMPL-X-format model file for tests from the CC BY 4.0 SMPL-X
template mesh (topology, UVs). Joints, weights and shape directions are made up
here (plausible, smooth, deterministic): the real SMPL-X model is never used."""
from __future__ import annotations

from pathlib import Path

import numpy as np

def find_template_obj() -> Path:
    for base in (Path(__file__).resolve().parents[1], Path.cwd()):
        for up in (base, *base.parents):
            cand = up / "shared" / "data" / "smplx_template_ccby" / "human_neutral.obj"
            if cand.exists():
                return cand
    raise FileNotFoundError("shared/data/smplx_template_ccby/human_neutral.obj not found beside the repo")


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """v (N, 3), vt (T, 2), f (M, 3), ft (M, 3) from a triangle OBJ with v/vt/vn faces."""
    lines = Path(path).read_text().splitlines()
    v = np.array([l.split()[1:4] for l in lines if l.startswith("v ")], dtype=np.float64)
    vt = np.array([l.split()[1:3] for l in lines if l.startswith("vt ")], dtype=np.float64)
    corners = [c.split("/") for l in lines if l.startswith("f ") for c in l.split()[1:4]]
    idx = np.array([[int(c[0]), int(c[1])] for c in corners], dtype=np.int64) - 1
    return v, vt, idx[:, 0].reshape(-1, 3), idx[:, 1].reshape(-1, 3)


def _joint_seeds() -> np.ndarray:
    """(55, 3) approximate SMPL-X joint positions for the 1.72 m T-pose template (Y up, +X left)."""
    body = {
        "pelvis": (0, 0.95, 0), "hip": (0.08, 0.88, 0), "spine1": (0, 1.05, 0), "knee": (0.1, 0.5, 0),
        "spine2": (0, 1.18, 0), "ankle": (0.1, 0.08, -0.02), "spine3": (0, 1.25, 0), "foot": (0.11, 0.02, 0.1),
        "neck": (0, 1.48, 0), "collar": (0.07, 1.40, 0), "head": (0, 1.55, 0), "shoulder": (0.17, 1.42, 0),
        "elbow": (0.43, 1.42, 0), "wrist": (0.68, 1.42, 0), "jaw": (0, 1.52, 0.03), "eye": (0.03, 1.62, 0.08),
    }
    from shert_addon.core.body.smplx import JOINT_NAMES
    seeds = []
    for name in JOINT_NAMES:
        side = 1.0 if name.startswith("left_") else -1.0 if name.startswith("right_") else 0.0
        key = name.split("_", 1)[-1] if side else name
        key = key.replace("_smplhf", "")
        if key in body:
            x, y, z = body[key]
            seeds.append((x * (side if side else 1.0), y, z))
            continue
        finger, seg = key[:-1], int(key[-1])
        offset = {"index": 0.03, "middle": 0.01, "ring": -0.01, "pinky": -0.03, "thumb": 0.05}[finger]
        x = 0.72 + 0.025 * (seg - 1) - (0.03 if finger == "thumb" else 0.0)
        seeds.append((side * x, 1.42, offset))
    return np.asarray(seeds)


def make_smplx_file(path: Path, n_betas: int = 10, seed: int = 0, expressions: int = 0,
                    correctives: bool = False) -> Path:
    """Write an SMPL-X-format .npz (v_template, f, vt, ft, shapedirs, J_regressor, weights,
    kintree_table, posedirs) at ``path``; returns the path. ``expressions`` > 0 adds that many
    made-up expression components as shapedirs columns 300.. (the release's layout, compressed
    float32); ``correctives`` makes posedirs non-zero (smooth, for the elbow, knee and jaw)."""
    from scipy.spatial import cKDTree
    from shert_addon.core.body.smplx import JOINT_NAMES

    v, vt, f, ft = read_obj(find_template_obj())
    n = len(v)
    seeds = _joint_seeds()
    tree = cKDTree(v)
    _, near = tree.query(seeds, k=12)
    regressor = np.zeros((len(seeds), n))
    np.put_along_axis(regressor, near, 1.0 / 12, axis=1)
    joints = regressor @ v
    d = np.linalg.norm(v[:, None, :] - joints[None], axis=2)
    logits = -(d / 0.05) ** 2
    top = np.argsort(d, axis=1)[:, 4:]
    np.put_along_axis(logits, top, -np.inf, axis=1)
    w = np.exp(logits - logits.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    dirs = np.zeros((n, 3, n_betas))
    dirs[:, 1, 0] = 0.05 * (v[:, 1] - 0.95)  # beta0: taller
    dirs[:, 0, 1] = 0.03 * v[:, 0]  # beta1: wider
    dirs[:, 2, 1] = 0.03 * v[:, 2]
    for k in range(2, n_betas):
        freq, phase = rng.normal(scale=3.0, size=(3, 3)), rng.uniform(0, 2 * np.pi, size=3)
        dirs[:, :, k] = 0.004 * np.sin(v @ freq + phase)
    parents = {"pelvis": -1}
    parent_names = ["pelvis", "pelvis", "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee",
                    "spine2", "left_ankle", "right_ankle", "spine3", "spine3", "spine3", "neck", "left_collar",
                    "right_collar", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "head", "head", "head"]
    for name, p in zip(JOINT_NAMES[1:25], parent_names):
        parents[name] = JOINT_NAMES.index(p)
    for name in JOINT_NAMES[25:]:
        side, seg = name.split("_")[0], int(name[-1])
        parents[name] = JOINT_NAMES.index(f"{side}_wrist" if seg == 1 else name[:-1] + str(seg - 1))
    kintree = np.stack([np.array([parents[n] for n in JOINT_NAMES]) % (2**32), np.arange(55)]).astype(np.int64)
    kintree[0, 0] = 4294967295
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not (expressions or correctives):
        np.savez(path, v_template=v, f=f.astype(np.uint32), vt=vt, ft=ft.astype(np.uint32), shapedirs=dirs,
                 J_regressor=regressor, weights=w, kintree_table=kintree, posedirs=np.zeros((n, 3, 486)))
        return path
    if expressions:
        full = np.zeros((n, 3, 300 + expressions), np.float32)
        full[:, :, :n_betas] = dirs
        face = np.exp(-(((v - (0.0, 1.6, 0.08)) / 0.08) ** 2).sum(axis=1))  # around the mouth
        for k in range(expressions):
            full[:, k % 3, 300 + k] = 0.01 * face * np.cos(v[:, 0] * 40 + k)
        dirs = full
    posedirs = np.zeros((n, 3, 486), np.float32)
    if correctives:
        for name in ("left_elbow", "right_knee", "jaw"):
            j = JOINT_NAMES.index(name) - 1
            near_joint = np.exp(-((np.linalg.norm(v - joints[j + 1], axis=1) / 0.08) ** 2))
            for k in range(9):
                posedirs[:, k % 3, 9 * j + k] = 0.02 * near_joint * np.sin(3 * k + v[:, 1] * 10)
    np.savez_compressed(path, v_template=v, f=f.astype(np.uint32), vt=vt, ft=ft.astype(np.uint32),
                        shapedirs=dirs, J_regressor=regressor, weights=w, kintree_table=kintree, posedirs=posedirs)
    return path
