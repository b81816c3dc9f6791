"""Linear blend skinning with Blender's pose-bone conventions.

A skeleton is J bones in topological order (parents before children) with
``parents`` (J,) int (-1 for the root) and rest frames ``rest`` (J, 4, 4): each
bone's rest matrix in armature space (columns: bone X, Y (head to tail), Z axes,
then the head position), exactly Blender's ``EditBone.matrix``.

A pose is ``rotations`` (J, 3, 3), each bone's rotation in its own rest frame
(Blender's ``PoseBone.rotation_*``), plus ``translation`` (3,): the root head's
offset in armature space. World frames follow Blender:

    W_root = T(translation) @ rest_root @ R_root
    W_c    = W_p @ inv(rest_p) @ rest_c @ R_c

and the skinning transform of a bone is ``W_c @ inv(rest_c)``.
"""
from __future__ import annotations

import weakref

import numpy as np
import scipy.sparse as sp


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle vectors (radians) -> (..., 3, 3) rotation matrices."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    axis = rotvec / np.where(angle > 1e-12, angle, 1.0)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(rotvec.shape[:-1] + (3, 3))
    s = np.sin(angle)[..., None]
    c = np.cos(angle)[..., None]
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + s * k + (1.0 - c) * (k @ k)


def matrix_to_quaternion(matrix: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z), w >= 0."""
    m = np.asarray(matrix, dtype=np.float64)
    tr = np.trace(m, axis1=-2, axis2=-1)
    # four candidate (unnormalised) quaternions; pick the best-conditioned one per matrix
    cand = np.stack([
        np.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - tr, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - tr, m[..., 1, 2] + m[..., 2, 1]], -1),
        np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - tr], -1),
    ], axis=-2)
    diag = np.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def matrix_to_rotvec(matrix: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle vectors (angle in [0, pi])."""
    q = matrix_to_quaternion(matrix)
    xyz = q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    return xyz * np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)


def rigid_inverse(t: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid transforms -> their inverses."""
    out = np.zeros_like(t)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ t[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _depth_order(parents: np.ndarray) -> list[np.ndarray]:
    """Bone indices grouped by depth (roots first)."""
    parents = np.asarray(parents)
    depth = np.zeros(len(parents), dtype=np.int64)
    for j in range(len(parents)):  # bones are in topological order; J ~ 100
        depth[j] = 0 if parents[j] < 0 else depth[parents[j]] + 1
    return [np.flatnonzero(depth == d) for d in range(depth.max() + 1)]


def forward_kinematics(rest: np.ndarray, parents: np.ndarray, rotations: np.ndarray,
                       translation: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Posed world frames and skinning transforms.

    rest (J, 4, 4), parents (J,), rotations (J, 3, 3) or (J, 3) rotvecs, translation (3,).
    Returns (world (J, 4, 4), skinning (J, 4, 4)).
    """
    rest = np.asarray(rest, dtype=np.float64)
    parents = np.asarray(parents)
    rotations = np.asarray(rotations, dtype=np.float64)
    if rotations.shape[-1] == 3 and rotations.ndim == 2:
        rotations = rotvec_to_matrix(rotations)
    local = np.tile(np.eye(4), (len(rest), 1, 1))
    local[:, :3, :3] = rotations
    # offset from parent rest frame: inv(rest_p) @ rest_c (the root uses its own rest frame)
    has_parent = parents >= 0
    relative = rest.copy()
    relative[has_parent] = rigid_inverse(rest[parents[has_parent]]) @ rest[has_parent]
    if translation is not None:
        relative[~has_parent, :3, 3] += np.asarray(translation, dtype=np.float64)
    step = relative @ local
    world = np.empty_like(rest)
    for level in _depth_order(parents):
        roots = level[parents[level] < 0]
        kids = level[parents[level] >= 0]
        world[roots] = step[roots]
        world[kids] = world[parents[kids]] @ step[kids]
    return world, world @ rigid_inverse(rest)


_SKIN_MATRICES: dict[tuple, tuple] = {}


def skin_matrix(skin_indices: np.ndarray, skin_weights: np.ndarray, n_bones: int) -> sp.csr_matrix:
    """(N, J) sparse weight matrix from sparse per-vertex weights (N, K), rows renormalised
    in float64 so they sum to 1 exactly (float32 weights are off by ~1e-7).

    Memoised while the two weight arrays live (a sub-template's: posing, the star pose and
    unposing of every registration share one; 0.06-0.8 s each to build for N = 194k, K = 9).
    The arrays are taken as read-only."""
    key = (id(skin_indices), id(skin_weights), int(n_bones))
    hit = _SKIN_MATRICES.get(key)
    if hit is not None and hit[0]() is skin_indices and hit[1]() is skin_weights:
        return hit[2]
    w = _skin_matrix(np.asarray(skin_indices), np.asarray(skin_weights), n_bones)
    for k in [k for k, (a, b, _) in _SKIN_MATRICES.items() if a() is None or b() is None]:
        del _SKIN_MATRICES[k]
    try:
        _SKIN_MATRICES[key] = (weakref.ref(skin_indices), weakref.ref(skin_weights), w)
    except TypeError:  # not weak-referenceable (e.g. a list): not memoised
        pass
    return w


def _skin_matrix(skin_indices: np.ndarray, skin_weights: np.ndarray, n_bones: int) -> sp.csr_matrix:
    n, k = skin_indices.shape
    if skin_indices.size and (skin_indices.min() < 0 or skin_indices.max() >= n_bones):
        raise ValueError(f"skin indices must lie in [0, {n_bones}): got {skin_indices.min()}..{skin_indices.max()}")
    w = skin_weights.astype(np.float64)
    w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    # row i holds vertex i's k slots: CSR straight from the arrays (no COO sort); a bone in two
    # slots of one vertex stays two entries, which every product sums
    return sp.csr_matrix((w.ravel(), skin_indices.ravel().astype(np.int32), np.arange(0, n * k + 1, k)),
                         shape=(n, n_bones))


def blended_transforms(skin_indices: np.ndarray, skin_weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """(N, 3, 4) per-vertex blended affine transforms sum_k w_k T_k."""
    t = np.asarray(transforms, dtype=np.float64)[:, :3, :].reshape(len(transforms), 12)
    w = skin_matrix(skin_indices, skin_weights, len(transforms))
    return np.asarray(w @ t).reshape(-1, 3, 4)


def skin_vertices(vertices: np.ndarray, skin_indices: np.ndarray, skin_weights: np.ndarray,
                  transforms: np.ndarray) -> np.ndarray:
    """Apply LBS: (N, 3) rest vertices, sparse weights (N, K) over bones, transforms (J, 4, 4).

    Returns (N, 3) float64.
    """
    a = blended_transforms(skin_indices, skin_weights, transforms)
    return np.einsum("nij,nj->ni", a[:, :, :3], vertices.astype(np.float64)) + a[:, :, 3]


def unskin_vertices(posed: np.ndarray, skin_indices: np.ndarray, skin_weights: np.ndarray,
                    transforms: np.ndarray) -> np.ndarray:
    """Inverse LBS: rest positions that ``skin_vertices`` maps to ``posed`` (N, 3)."""
    blended = blended_transforms(skin_indices, skin_weights, transforms)
    a = blended[:, :, :3]
    b = posed.astype(np.float64) - blended[:, :, 3]
    return np.linalg.solve(a, b[..., None])[..., 0]
