"""Posing any ``BodyModel`` (anny, SMPL-X) with hand-written reverse-mode gradients (numpy).

``DiffBody(body).pose(shape, rotations, translation, sub)`` evaluates ``body.pose`` for the
shape parameters (S,), bone-local axis-angle rotations (J, 3) (rad) and the root translation
(3,) (metres), for all vertices or only those of ``sub``, and returns a ``PoseTape``: the
posed vertices (n, 3), the world frames (rotations (J, 3, 3), heads (J, 3)) and what
``backward`` needs. ``backward(tape, g_vertices, g_heads)`` turns the gradients of a scalar
with respect to those vertices (n, 3) and world heads (J, 3) into gradients with respect to
the shape (S,), the rotations (J, 3) and the translation (3,).

The fit needs no autograd library: the graph is fixed (shape -> rest mesh and skeleton ->
forward kinematics -> linear blend skinning), so each step's adjoint is written out. As in
every fit before, rest-frame *orientations* carry no gradient (anny: a special Procrustes
of a near-rotation; SMPL-X: bone directions): they change little with shape, while the
heads and vertices carry the shape gradient.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..body import lbs
from ..body.base import BodyModel, orthonormal_frames


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(v.shape[:-1] + (3, 3))


_AXES = _skew(np.eye(3))  # (3, 3, 3): [e_k]x


def rotvec_to_matrix_grad(rv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) axis-angle (rad) -> rotations R (..., 3, 3) and dR (..., 3, 3, 3) with
    dR[..., k, :, :] = dR / d rv_k. R = I + a K + b K^2 (K = [rv]x, a = sin t / t,
    b = (1 - cos t) / t^2, t = |rv|), series-expanded near zero: smooth at the rest pose."""
    rv = np.asarray(rv, dtype=np.float64)
    s = (rv * rv).sum(-1)
    small = s < 1e-6
    t = np.sqrt(np.where(small, 1.0, s))
    sin, cos = np.sin(t), np.cos(t)
    a = np.where(small, 1.0 - s / 6.0 + s * s / 120.0, sin / t)
    b = np.where(small, 0.5 - s / 24.0 + s * s / 720.0, (1.0 - cos) / (t * t))
    da = np.where(small, -1.0 / 6.0 + s / 60.0, (t * cos - sin) / (2.0 * t ** 3))  # d a / d s
    db = np.where(small, -1.0 / 24.0 + s / 360.0, (t * sin - 2.0 * (1.0 - cos)) / (2.0 * t ** 4))
    k = _skew(rv)
    k2 = k @ k
    r = np.eye(3) + a[..., None, None] * k + b[..., None, None] * k2
    ek = _AXES  # (3, 3, 3)
    kk = k[..., None, :, :]
    dk2 = ek @ kk + kk @ ek  # (..., 3, 3, 3): d K^2 / d rv_k
    two_rv = 2.0 * rv[..., :, None, None]
    dr = (two_rv * (da[..., None, None, None] * kk + db[..., None, None, None] * k2[..., None, :, :])
          + a[..., None, None, None] * ek + b[..., None, None, None] * dk2)
    return r, dr


def rotvec_backward(g_r: np.ndarray, dr: np.ndarray) -> np.ndarray:
    """Gradient (..., 3) of a scalar with respect to the rotvecs, from its gradient g_r
    (..., 3, 3) with respect to the matrices and their Jacobian dr (..., 3, 3, 3)."""
    return np.einsum("...ij,...kij->...k", g_r, dr)


@dataclass
class PoseTape:
    """One evaluation of ``DiffBody.pose``: vertices (n, 3) posed; world rotations
    ``world_rot`` (J, 3, 3) and heads ``world_heads`` (J, 3) (metres); the rest of the
    fields are the forward values the adjoint reads."""

    vertices: np.ndarray
    world_rot: np.ndarray
    world_heads: np.ndarray
    sub: np.ndarray | None
    rest_vertices: np.ndarray
    rest_heads: np.ndarray
    rest_rot: np.ndarray
    coeff_jacobian: np.ndarray | None
    local_dr: np.ndarray
    relative_rot: np.ndarray
    relative_t: np.ndarray
    step: np.ndarray
    blended: np.ndarray
    skin_rot: np.ndarray


BASIS_FLOAT32 = True  # anny's blend basis (K, 3n) in float32: its products 3x cheaper, the rest vertices within
# ~1e-7 m of float64's (False: float64 throughout, main's bits)


class DiffBody:
    """A ``BodyModel``'s arrays arranged for posing with gradients; build once per model."""

    def __init__(self, body: BodyModel):
        self.body = body
        self.name = body.name
        self.parents = np.asarray(body.parents)
        self.n_bones = body.n_bones
        self.faces = np.asarray(body.faces, dtype=np.int64)
        self._subsets: dict[bytes, tuple] = {}
        self._last_rest: list = []  # (key, sub, rest) of the last two calls, the newest first
        depth = np.zeros(self.n_bones, dtype=np.int64)
        for j in range(self.n_bones):  # J ~ 100 bones: metadata
            depth[j] = 0 if self.parents[j] < 0 else depth[self.parents[j]] + 1
        self.levels = [np.flatnonzero(depth == d) for d in range(depth.max() + 1)]
        self.root = int(np.flatnonzero(self.parents < 0)[0])
        if body.name == "anny":
            self._init_anny(body)
        elif body.name == "smplx":
            self._init_smplx(body)
        else:
            raise ValueError(f"no differentiable evaluator for body model {body.name!r}")

    # -- shape -> rest -------------------------------------------------------------
    def _init_anny(self, body) -> None:
        self.template = np.asarray(body.template, dtype=np.float64)
        self.blend = np.asarray(body._blend, dtype=np.float64)  # (K, N*3)
        self.heads0 = np.asarray(body._heads, dtype=np.float64)
        self.heads_blend = np.asarray(body._heads_blend, dtype=np.float64)  # (K, J, 3)
        self.orient0 = np.asarray(body._orient, dtype=np.float64)
        self.orient_blend = np.asarray(body._orient_blend, dtype=np.float64)
        self.mask = np.asarray(body._mask, dtype=np.float64)  # (W, E)
        self.projection = np.asarray(body._projection, dtype=np.float64)  # (W, K)
        groups = body._variation_groups
        # per variation entry: which shape value drives it (-1: fixed), anchor, anchor spacing
        src, anchor, spacing, const, lo = [], [], [], [], []
        for g in dict.fromkeys(groups):
            n = groups.count(g)
            a = np.linspace(-1.0 / 3.0, 1.0, n) if g == "age" else np.linspace(0.0, 1.0, n)
            for i in range(n):
                src.append(body.shape_names.index(g) if g in body.shape_names else -1)
                anchor.append(a[i])
                spacing.append(a[1] - a[0])
                const.append(1.0 / n if g == "race" else np.nan)
                lo.append(a[0])
        self._src = np.array(src)
        self._anchor, self._spacing = np.array(anchor), np.array(spacing)
        self._const = np.array(const)
        self._lo = np.array(lo)

    def anny_coefficients(self, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(S,) phenotypes -> blendshape coefficients (K,) and their Jacobian (K, S)
        (piecewise-linear hat weights, multiplied per variation)."""
        s = len(shape)
        raw = np.append(np.asarray(shape, dtype=np.float64), 0.5)[self._src]
        inside = (raw >= self._lo) & (raw <= 1.0)
        v = np.clip(raw, self._lo, 1.0)
        diff = v - self._anchor
        lin = 1.0 - np.abs(diff) / self._spacing
        hat_used = np.isnan(self._const)
        phens = np.where(hat_used, np.maximum(lin, 0.0), np.nan_to_num(self._const))
        # the hat's slope where lin >= 0, its end included: at an anchor (0.5, the default, is one)
        # both neighbours' hats slope, so the shape can leave it (a one-sided 0 there would pin it)
        d_phens = np.where(hat_used & (lin >= 0) & inside & (self._src >= 0), -np.sign(diff) / self._spacing, 0.0)
        terms = phens[None, :] * self.mask + (1.0 - self.mask)  # (W, E)
        weights = np.prod(terms, axis=1)
        jac = np.zeros((self.projection.shape[1], s))
        used = np.flatnonzero(d_phens != 0)  # the entries whose hat a shape value moves (~2 per group)
        if len(used):
            # d weight_w / d phens_e: the product of the row's other entries (which may be 0)
            # (the rows' other entries gathered for every used entry at once: the same products, in the same order)
            rest = np.arange(terms.shape[1] - 1)[None, :]
            others = np.prod(terms[:, rest + (rest >= used[:, None])], axis=2)  # (W, U)
            d_entries = (self.projection.T @ (self.mask[:, used] * others)) * d_phens[used]  # (K, U)
            np.add.at(jac.T, self._src[used], d_entries.T)
        return weights @ self.projection, jac

    def _init_smplx(self, body) -> None:
        n = body._keep_n
        self.template = np.asarray(body._template[:n], dtype=np.float64)
        self.shapedirs = np.asarray(body._shapedirs, dtype=np.float64)  # (N*3, B)
        full_t = body._template
        self.joints0 = body._regressor @ full_t  # (J, 3)
        nb = body.n_betas
        self.joint_dirs = np.einsum("jn,nak->jak", body._regressor, body._full_shapedirs[:, :, :nb])
        primary = {}
        for c in range(1, len(self.parents)):
            primary.setdefault(int(self.parents[c]), c)
        names = body.bone_names
        primary[0] = names.index("spine1")
        primary[names.index("spine3")] = names.index("neck")
        j = len(self.parents)
        self._dir_to = np.array([primary.get(i, i) for i in range(j)])
        self._dir_from = np.array([i if i in primary else self.parents[i] for i in range(j)])
        self._dir_child = np.array([i in primary for i in range(j)])

    def _subset(self, sub: np.ndarray | None) -> tuple:
        """(template (n, 3), shape basis, skin matrix (n, J)) for vertices ``sub`` (or all)."""
        key = (b"all" if sub is None else np.asarray(sub, dtype=np.int64).tobytes()) + (b"32" if BASIS_FLOAT32 else b"")
        if key not in self._subsets:
            body = self.body
            idx = np.arange(len(self.template)) if sub is None else np.asarray(sub, dtype=np.int64)
            cols = (3 * idx[:, None] + np.arange(3)).reshape(-1)
            if self.name == "anny":
                basis = self.blend if sub is None else np.ascontiguousarray(self.blend[:, cols])
                if BASIS_FLOAT32:
                    basis = basis.astype(np.float32)
            else:
                basis = self.shapedirs if sub is None else np.ascontiguousarray(self.shapedirs[cols])
            w = np.asarray(body.skin_weights, dtype=np.float64)[idx]
            w /= np.maximum(w.sum(1, keepdims=True), 1e-300)
            k = w.shape[1]
            skin = sp.csr_matrix((w.ravel(), np.asarray(body.skin_indices)[idx].ravel().astype(np.int32),
                                  np.arange(0, len(idx) * k + 1, k)), shape=(len(idx), self.n_bones))
            self._subsets[key] = (self.template[idx], basis, skin, skin.T.tocsr())
        return self._subsets[key]

    def rest(self, shape: np.ndarray, sub: np.ndarray | None = None):
        """Rest vertices (n, 3), heads (J, 3), frame rotations (J, 3, 3) and the coefficient
        Jacobian (anny: (K, S); SMPL-X: None) for shape parameters (S,); the last two are
        memoised (stages that hold the shape pose it again every step). Read-only."""
        shape = np.asarray(shape, dtype=np.float64)
        key = (shape.tobytes(), None if sub is None else (id(sub), len(sub)), BASIS_FLOAT32)  # the basis too
        for last in self._last_rest:
            if last[0] == key and last[1] is sub:
                return last[2]
        out = self._rest(shape, sub)
        # the last two: a stage asks for the whole rest mesh (its normals) and then its subset's, every start
        self._last_rest = [(key, sub, out)] + self._last_rest[:1]
        return out

    def _rest(self, shape: np.ndarray, sub: np.ndarray | None):
        template, basis = self._subset(sub)[:2]
        if self.name == "anny":
            c, jac = self.anny_coefficients(shape)
            verts = template + (c.astype(basis.dtype) @ basis).reshape(-1, 3)  # float64 + float32: float64
            heads = self.heads0 + np.einsum("k,kjd->jd", c, self.heads_blend)
            m = self.orient0 + np.einsum("k,kjab->jab", c, self.orient_blend)
            u, _, vt = np.linalg.svd(m)
            d = np.sign(np.linalg.det(u @ vt))
            u[:, :, 2] *= d[:, None]
            return verts, heads, u @ vt, jac
        b = shape[: self.shapedirs.shape[1]]
        verts = template + (basis @ b).reshape(-1, 3)
        heads = self.joints0 + np.einsum("jak,k->ja", self.joint_dirs, b)
        d = np.where(self._dir_child[:, None], heads[self._dir_to] - heads, heads - heads[self._dir_from])
        d[np.linalg.norm(d, axis=1) < 1e-6] = (0.0, 0.0, 1.0)
        return verts, heads, orthonormal_frames(heads, d)[:, :3, :3], None

    # -- pose ----------------------------------------------------------------------
    def pose(self, shape: np.ndarray, rotations: np.ndarray, translation: np.ndarray | None = None,
             sub: np.ndarray | None = None) -> PoseTape:
        """``BodyModel.pose`` for vertices ``sub`` (or all), recording what ``backward`` needs."""
        verts, heads, rot, jac = self.rest(shape, sub)
        skin = self._subset(sub)[2]
        par = self.parents
        has_p = par >= 0
        p = np.where(has_p, par, 0)
        rel_rot = np.where(has_p[:, None, None], np.swapaxes(rot[p], 1, 2) @ rot, rot)
        rel_t = np.where(has_p[:, None], np.einsum("jba,jb->ja", rot[p], heads - heads[p]), heads)
        if translation is not None:
            rel_t[self.root] = rel_t[self.root] + np.asarray(translation, dtype=np.float64)
        local, local_dr = rotvec_to_matrix_grad(rotations)
        step = rel_rot @ local
        w_rot = np.empty_like(step)
        w_t = np.empty_like(rel_t)
        for level in self.levels:
            kids = level[has_p[level]]
            roots = level[~has_p[level]]
            w_rot[roots], w_t[roots] = step[roots], rel_t[roots]
            if len(kids):
                pr = par[kids]
                w_rot[kids] = w_rot[pr] @ step[kids]
                w_t[kids] = np.einsum("kab,kb->ka", w_rot[pr], rel_t[kids]) + w_t[pr]
        skin_rot = w_rot @ np.swapaxes(rot, 1, 2)
        skin_t = w_t - np.einsum("jab,jb->ja", skin_rot, heads)
        blended = skin @ np.hstack([skin_rot.reshape(-1, 9), skin_t])  # (n, 12)
        x = np.einsum("nab,nb->na", blended[:, :9].reshape(-1, 3, 3), verts) + blended[:, 9:]
        return PoseTape(x, w_rot, w_t, sub, verts, heads, rot, jac, local_dr, rel_rot, rel_t, step, blended, skin_rot)

    def backward(self, tape: PoseTape, g_vertices: np.ndarray | None, g_heads: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gradients (shape (S,), rotations (J, 3), translation (3,)) of a scalar whose
        gradients with respect to ``tape.vertices`` (n, 3) and ``tape.world_heads`` (J, 3)
        are given (None: zero)."""
        _, basis, _, skin_t_matrix = self._subset(tape.sub)
        j = self.n_bones
        par = self.parents
        has_p = par >= 0
        g_world_t = np.zeros((j, 3)) if g_heads is None else np.array(g_heads, dtype=np.float64)
        g_world_rot = np.zeros((j, 3, 3))
        g_rest_heads = np.zeros((j, 3))
        g_verts = None
        if g_vertices is not None:
            g_x = np.asarray(g_vertices, dtype=np.float64)
            b_rot = tape.blended[:, :9].reshape(-1, 3, 3)
            g_verts = np.einsum("nba,nb->na", b_rot, g_x)
            g_blended = np.hstack([(g_x[:, :, None] * tape.rest_vertices[:, None, :]).reshape(-1, 9), g_x])
            g_bones = skin_t_matrix @ g_blended  # (J, 12)
            g_skin_rot = g_bones[:, :9].reshape(j, 3, 3)
            g_skin_t = g_bones[:, 9:]
            # skin_t = w_t - skin_rot @ heads; skin_rot = w_rot @ rot^T
            g_world_t += g_skin_t
            g_skin_rot = g_skin_rot - g_skin_t[:, :, None] * tape.rest_heads[:, None, :]
            g_rest_heads -= np.einsum("jab,ja->jb", tape.skin_rot, g_skin_t)
            g_world_rot += g_skin_rot @ tape.rest_rot
        g_step = np.zeros((j, 3, 3))
        g_rel_t = np.zeros((j, 3))
        w_rot, step = tape.world_rot, tape.step
        # w_rot_c = w_rot_p @ step_c, w_t_c = w_rot_p @ rel_t_c + w_t_p: children before parents
        for level in reversed(self.levels):
            kids = level[has_p[level]]
            roots = level[~has_p[level]]
            if len(kids):
                pr = par[kids]
                g_step[kids] = np.swapaxes(w_rot[pr], 1, 2) @ g_world_rot[kids]
                g_rel_t[kids] = np.einsum("kba,kb->ka", w_rot[pr], g_world_t[kids])
                np.add.at(g_world_rot, pr, g_world_rot[kids] @ np.swapaxes(step[kids], 1, 2)
                          + g_world_t[kids][:, :, None] * tape.relative_t[kids][:, None, :])
                np.add.at(g_world_t, pr, g_world_t[kids])
            g_step[roots] = g_world_rot[roots]
            g_rel_t[roots] = g_world_t[roots]
        g_local = np.swapaxes(tape.relative_rot, 1, 2) @ g_step
        g_rotations = rotvec_backward(g_local, tape.local_dr)
        g_translation = g_rel_t[self.root].copy()
        # rel_t = rot_p^T (h - h_p) for children, h for roots
        p = np.where(has_p, par, 0)
        g_h = np.where(has_p[:, None], np.einsum("jab,jb->ja", tape.rest_rot[p], g_rel_t), g_rel_t)
        g_rest_heads += g_h
        np.add.at(g_rest_heads, par[has_p], -g_h[has_p])
        return self._shape_backward(tape, basis, g_verts, g_rest_heads), g_rotations, g_translation

    def _shape_backward(self, tape: PoseTape, basis, g_verts, g_heads) -> np.ndarray:
        """Shape gradient (S,) from the rest vertices' (n, 3) and heads' (J, 3) gradients."""
        s = len(self.body.shape_names)
        if self.name == "anny":
            g_c = np.einsum("kjd,jd->k", self.heads_blend, g_heads)
            if g_verts is not None:
                g_c = g_c + basis @ g_verts.ravel().astype(basis.dtype)
            return tape.coeff_jacobian.T @ g_c
        g_b = np.einsum("jak,ja->k", self.joint_dirs, g_heads)
        if g_verts is not None:
            g_b = g_b + basis.T @ g_verts.ravel()
        out = np.zeros(s)
        out[: len(g_b)] = g_b
        return out


__all__ = ["DiffBody", "PoseTape", "rotvec_backward", "rotvec_to_matrix_grad"]
