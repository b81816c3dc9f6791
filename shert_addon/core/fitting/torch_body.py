"""Differentiable (torch) evaluation of any ``BodyModel`` (anny, SMPL-X).

``TorchBody(body)`` mirrors ``body.rest_vertices`` / ``rest_frames`` / ``pose`` with
autograd: shape parameters (S,) -> rest vertices (N, 3) and bone heads (J, 3);
bone-local axis-angle rotations (J, 3) + root translation (3,) -> posed vertices
(N, 3) and world frames (J, 4, 4). Metres, Z up (the models' own frame).

Rest-frame *orientations* are evaluated without gradient (anny: special Procrustes
of a near-rotation, whose SVD gradient is ill-conditioned; SMPL-X: bone directions)
— they change little with shape; heads and vertices carry the shape gradient.
"""
from __future__ import annotations

import numpy as np
import torch

from ..body.base import BodyModel

DTYPE = torch.float64


def rotvec_to_matrix(rv: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle (rad) -> (..., 3, 3), smooth at zero."""
    theta2 = (rv * rv).sum(-1, keepdim=True)
    theta = torch.sqrt(theta2 + 1e-16)
    small = theta2 < 1e-8
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta2 + 1e-16))
    x, y, z = rv.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(rv.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rv.dtype).expand(k.shape)
    return eye + a[..., None] * k + b[..., None] * (k @ k)


def _rigid_inverse(t: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) rigid -> inverse."""
    rt = t[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(t)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ t[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _frames_from_directions(heads: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Torch port of ``base.orthonormal_frames`` (forward -Y): (J, 4, 4)."""
    y = directions / directions.norm(dim=1, keepdim=True).clamp_min(1e-12)
    ref = torch.tensor([0.0, -1.0, 0.0], dtype=y.dtype).expand_as(y).clone()
    parallel = (y * ref).sum(1).abs() > 0.95
    ref[parallel] = torch.tensor([0.0, 0.0, 1.0], dtype=y.dtype)
    x = torch.linalg.cross(y, ref)
    x = x / x.norm(dim=1, keepdim=True)
    z = torch.linalg.cross(x, y)
    f = torch.zeros(len(heads), 4, 4, dtype=y.dtype)
    f[:, :3, 0], f[:, :3, 1], f[:, :3, 2], f[:, :3, 3], f[:, 3, 3] = x, y, z, heads, 1.0
    return f


class TorchBody:
    """Autograd twin of a ``BodyModel``; build once per model (holds its arrays as tensors)."""

    def __init__(self, body: BodyModel, dtype: torch.dtype = DTYPE):
        self.body = body
        self.dtype = dtype
        self._subsets: dict[bytes, tuple] = {}
        self.name = body.name
        self.parents = np.asarray(body.parents)
        self.n_bones = body.n_bones
        self.faces = torch.as_tensor(np.asarray(body.faces, dtype=np.int64))
        w = body.skin_weights.astype(np.float64)
        self.skin_idx = torch.as_tensor(body.skin_indices.astype(np.int64))
        self.skin_w = torch.as_tensor(w / w.sum(1, keepdims=True), dtype=dtype)
        depth = np.zeros(self.n_bones, dtype=np.int64)
        for j in range(self.n_bones):  # J ~ 100 bones: metadata
            depth[j] = 0 if self.parents[j] < 0 else depth[self.parents[j]] + 1
        self.levels = [torch.as_tensor(np.flatnonzero(depth == d)) for d in range(depth.max() + 1)]
        self._parents_t = torch.as_tensor(self.parents)
        if body.name == "anny":
            self._init_anny(body)
        elif body.name == "smplx":
            self._init_smplx(body)
        else:
            raise ValueError(f"no differentiable evaluator for body model {body.name!r}")

    # -- shape -> rest -------------------------------------------------------------
    def _init_anny(self, body) -> None:
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=self.dtype)  # noqa: E731
        self.template = t(body.template)
        self.blend = t(body._blend)  # (K, N*3)
        self.heads0, self.heads_blend = t(body._heads), t(body._heads_blend)
        self.orient0, self.orient_blend = t(body._orient), t(body._orient_blend)
        self.mask, self.projection = t(body._mask), t(body._projection)
        groups = body._variation_groups
        # per variation entry: which shape value drives it (-1: fixed 0.5), anchor, anchor spacing
        src, anchor, spacing, const = [], [], [], []
        for g in dict.fromkeys(groups):
            n = groups.count(g)
            a = np.linspace(-1.0 / 3.0, 1.0, n) if g == "age" else np.linspace(0.0, 1.0, n)
            for i in range(n):
                src.append(body.shape_names.index(g) if g in body.shape_names else -1)
                anchor.append(a[i])
                spacing.append(a[1] - a[0])
                const.append(1.0 / n if g == "race" else np.nan)
        self._src = torch.as_tensor(np.array(src))
        self._anchor, self._spacing = t(anchor), t(spacing)
        self._const = t(const)
        self._group_lo = t([np.linspace(-1 / 3, 1, 5)[0] if g == "age" else 0.0 for g in groups])
        self._group_hi = t([1.0 for _ in groups])

    def _anny_coeffs(self, shape: torch.Tensor) -> torch.Tensor:
        """(S,) phenotypes -> (K,) blendshape coefficients (piecewise-linear hat weights)."""
        full = torch.cat([shape, torch.full((1,), 0.5, dtype=shape.dtype)])
        v = full[self._src].clamp(self._group_lo, self._group_hi)
        hat = (1.0 - (v - self._anchor).abs() / self._spacing).clamp_min(0.0)
        phens = torch.where(torch.isnan(self._const), hat, torch.nan_to_num(self._const))
        weights = torch.prod(phens[None, :] * self.mask + (1.0 - self.mask), dim=1)
        return weights @ self.projection

    def _init_smplx(self, body) -> None:
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=self.dtype)  # noqa: E731
        n = body._keep_n
        self.template = t(body._template[:n])
        self.shapedirs = t(body._shapedirs)  # (N*3, B)
        full_t = body._template
        self.joints0 = t(body._regressor @ full_t)  # (J, 3)
        nb = body.n_betas
        self.joint_dirs = t(np.einsum("jn,nak->jak", body._regressor, body._full_shapedirs[:, :, :nb]))
        parents = self.parents
        primary = {}
        for c in range(1, len(parents)):
            primary.setdefault(int(parents[c]), c)
        names = body.bone_names
        primary[0] = names.index("spine1")
        primary[names.index("spine3")] = names.index("neck")
        self._dir_to = torch.as_tensor(np.array([primary.get(j, j) for j in range(len(parents))]))
        self._dir_from = torch.as_tensor(np.array([j if j in primary else parents[j] for j in range(len(parents))]))
        self._dir_child = torch.as_tensor(np.array([j in primary for j in range(len(parents))]))

    def _subset(self, sub: np.ndarray | None) -> tuple:
        """(template (n, 3), shape basis, skin indices, skin weights) for vertices ``sub``."""
        if sub is None:
            basis = self.blend if self.name == "anny" else self.shapedirs
            return self.template, basis, self.skin_idx, self.skin_w
        key = np.asarray(sub, dtype=np.int64).tobytes()
        if key not in self._subsets:
            st = torch.as_tensor(np.asarray(sub, dtype=np.int64))
            cols = (3 * st[:, None] + torch.arange(3)).reshape(-1)
            basis = self.blend[:, cols] if self.name == "anny" else self.shapedirs[cols]
            self._subsets[key] = (self.template[st], basis, self.skin_idx[st], self.skin_w[st])
        return self._subsets[key]

    def rest(self, shape: torch.Tensor, sub: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(S,) shape -> rest vertices (N, 3) (or only vertices ``sub``), rest frames (J, 4, 4)
        (rotations without grad)."""
        template, basis = self._subset(sub)[:2]
        if self.name == "anny":
            c = self._anny_coeffs(shape)
            verts = template + (c @ basis).reshape(-1, 3)
            heads = self.heads0 + torch.einsum("k,kjd->jd", c, self.heads_blend)
            with torch.no_grad():
                m = self.orient0 + torch.einsum("k,kjab->jab", c, self.orient_blend)
                u, _, vt = torch.linalg.svd(m)
                d = torch.sign(torch.linalg.det(u @ vt))
                u[:, :, 2] *= d[:, None]
                rot = u @ vt
            frames = torch.zeros(self.n_bones, 4, 4, dtype=self.dtype)
            frames[:, :3, :3], frames[:, :3, 3], frames[:, 3, 3] = rot, heads, 1.0
            return verts, frames
        b = shape[: self.shapedirs.shape[1]]
        verts = template + (basis @ b).reshape(-1, 3)
        heads = self.joints0 + torch.einsum("jak,k->ja", self.joint_dirs, b)
        with torch.no_grad():
            d = torch.where(self._dir_child[:, None], heads[self._dir_to] - heads,
                            heads - heads[self._dir_from])
            d[d.norm(dim=1) < 1e-6] = torch.tensor([0.0, 0.0, 1.0], dtype=self.dtype)
            rot = _frames_from_directions(heads, d)[:, :3, :3]
        frames = torch.zeros(self.n_bones, 4, 4, dtype=self.dtype)
        frames[:, :3, :3], frames[:, :3, 3], frames[:, 3, 3] = rot, heads, 1.0
        return verts, frames

    # -- pose ----------------------------------------------------------------------
    def forward_kinematics(self, frames: torch.Tensor, rotations: torch.Tensor,
                           translation: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """rest frames (J, 4, 4), rotvecs (J, 3), root translation (3,) -> (world, skinning) (J, 4, 4)."""
        local = torch.zeros_like(frames)
        local[:, :3, :3] = rotvec_to_matrix(rotations)
        local[:, 3, 3] = 1.0
        has_p = torch.as_tensor(self.parents >= 0)
        p = self._parents_t.clamp_min(0)
        relative = torch.where(has_p[:, None, None], _rigid_inverse(frames[p]) @ frames, frames)
        if translation is not None:
            shift = torch.zeros_like(frames)
            shift[~has_p, :3, 3] = translation
            relative = relative + shift
        step = relative @ local
        out = torch.zeros_like(frames)
        for level in self.levels:
            par = self._parents_t[level]
            if (par < 0).all():
                out = out.index_copy(0, level, step[level])
            else:
                out = out.index_copy(0, level, out[par] @ step[level])
        return out, out @ _rigid_inverse(frames)

    def skin(self, rest_vertices: torch.Tensor, skinning: torch.Tensor, sub: np.ndarray | None = None) -> torch.Tensor:
        """LBS: rest (N, 3) (or of vertices ``sub``), skinning transforms (J, 4, 4) -> posed (N, 3)."""
        _, _, idx, w = self._subset(sub)
        a = (w[..., None, None] * skinning[idx, :3, :]).sum(1)  # (N, 3, 4)
        return (a[:, :, :3] @ rest_vertices[..., None])[..., 0] + a[:, :, 3]

    def pose(self, shape: torch.Tensor, rotations: torch.Tensor, translation: torch.Tensor | None = None,
             sub: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """-> posed vertices (N, 3) (or only vertices ``sub``), world frames (J, 4, 4):
        ``BodyModel.pose`` with autograd."""
        verts, frames = self.rest(shape.to(self.dtype), sub)
        translation = None if translation is None else translation.to(self.dtype)
        world, skinning = self.forward_kinematics(frames, rotations.to(self.dtype), translation)
        return self.skin(verts, skinning, sub), world


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(N, 3) area-weighted unit vertex normals (torch)."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    fn = torch.linalg.cross(b - a, c - a)
    n = torch.zeros_like(vertices).index_add_(0, faces.reshape(-1), fn.repeat_interleave(3, 0))
    return n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)


__all__ = ["TorchBody", "rotvec_to_matrix", "vertex_normals"]
