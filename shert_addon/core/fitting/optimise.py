"""The fit itself: robust two-way scan/body distance + priors, minimised with Adam.

Body in the normalised scan frame: X = R (exp(delta) R0) @ v(shape, bone rotations) + t,
with the root bone's own rotation held at zero (R carries the global orientation).
Distances inside the objective are in centimetres; rotations in radians. Gradients are
exact and hand-written (``diff_body``): numpy only, no autograd library.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..body.lbs import rotvec_to_matrix
from ..mesh_ops import vertex_normals
from .diff_body import DiffBody, rotvec_backward, rotvec_to_matrix_grad
from .priors import PosePrior


QUERY_WORKERS = 2  # threads per correspondence query (cKDTree: the same pairs as one; a 2-core machine's both)


@dataclass
class FitState:
    """Variables of one fit: R0 (3, 3) fixed start rotation, delta (3,) world rotvec,
    t (3,) metres, rotations (J, 3) bone rotvecs, shape (S,) model parameters."""

    r0: np.ndarray
    delta: np.ndarray
    t: np.ndarray
    rotations: np.ndarray
    shape: np.ndarray
    name: str = ""
    energy: float = np.inf

    def copy(self) -> "FitState":
        return FitState(self.r0.copy(), self.delta.copy(), self.t.copy(), self.rotations.copy(),
                        self.shape.copy(), self.name, self.energy)

    def rotation(self) -> np.ndarray:
        return rotvec_to_matrix(self.delta) @ self.r0


@dataclass
class StageSettings:
    """iters, scan points used, GM scale sigma (cm), which bones are free (stage index or
    None: rigid), shape free, learning-rate scale, body->scan weight and gate (cm);
    correspondences refreshed ``every`` steps; ``stop`` (fraction or None): the stage ends
    at a refresh where the energy is not that fraction below the lowest of the refreshes
    before it (the first, at step 0, not counted); ``held``: bone indices kept at their
    rotations although the stage frees them; ``carry``: Adam starts from the moments (and
    bias-correction count) the previous stage of this objective ended with, where its
    variables are the same (a fine stage after a fine stage): no restart's full-rate first
    steps."""

    iters: int = 40
    n_points: int = 3000
    sigma_cm: float = 3.0
    bones: int | None = None
    shape: bool = False
    lr: float = 1.0
    b2s_weight: float = 0.5
    b2s_gate_cm: float = 4.0
    every: int = 5
    n_body: int | None = 4000
    stop: float | None = None
    held: tuple[int, ...] = ()
    carry: bool = False


class Adam:
    """Adam (betas 0.9 / 0.999, eps 1e-8, bias-corrected, as ``torch.optim.Adam``) on numpy
    arrays updated in place; each group's lr = its base lr x ``schedule(step)``.
    groups: [(array, base lr), ...]; ``step(grads)`` takes one gradient per group."""

    def __init__(self, groups: list[tuple[np.ndarray, float]], schedule=lambda i: 1.0):
        self.groups = [(p, float(lr)) for p, lr in groups]
        self.schedule, self.i, self.n0 = schedule, 0, 0  # n0: steps before this one (a carried start)
        self.m = [np.zeros_like(p) for p, _ in self.groups]
        self.v = [np.zeros_like(p) for p, _ in self.groups]

    def step(self, grads: list[np.ndarray]) -> None:
        b1, b2 = 0.9, 0.999
        n = self.i + 1 + self.n0
        for (p, base_lr), m, v, g in zip(self.groups, self.m, self.v, grads):
            lr = base_lr * self.schedule(self.i)
            m += (1 - b1) * (g - m)
            v *= b2
            v += (1 - b2) * g * g
            p -= (lr / (1 - b1 ** n)) * m / (np.sqrt(v) / (1 - b2 ** n) ** 0.5 + 1e-8)
        self.i += 1


def skinned_normals(tape, rest_normals: np.ndarray) -> np.ndarray:
    """Unit normals (n, 3) of posed vertices: their rest normals (n, 3) turned by each vertex's
    blended bone transform (``tape.blended``, the body's own frame)."""
    n = np.einsum("nab,nb->na", tape.blended[:, :9].reshape(-1, 3, 3), rest_normals)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def sigmoid(z: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-z))


def param_from_shape(anny: bool, shape: np.ndarray) -> np.ndarray:
    """The free variable of a shape: anny's phenotypes (0..1) through the logit, else as is."""
    if anny:
        s = np.clip(shape, 0.01, 0.99)
        return np.log(s / (1 - s))
    return np.asarray(shape, dtype=np.float64).copy()


def shape_from_param(anny: bool, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(shape (S,), d shape / d z (S,)): the inverse of ``param_from_shape``."""
    if anny:
        s = sigmoid(z)
        return s, s * (1.0 - s)
    return np.asarray(z, dtype=np.float64).copy(), np.ones_like(z)


def shape_energy(anny: bool, shape: np.ndarray) -> tuple[float, np.ndarray]:
    """Shape regulariser and its gradient: anny's phenotypes toward 0.5, SMPL-X betas toward 0."""
    if anny:
        return 0.5 * float(((shape - 0.5) ** 2).sum()), shape - 0.5
    return 0.02 * float((shape ** 2).sum()), 0.04 * shape


def robust_plane(r: np.ndarray, n: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Geman-McClure of the point-to-plane-weighted residual (cm) r (M, 3) with normals n
    (M, 3): per-pair energies (M,) and their gradients with respect to r (M, 3)."""
    along = (r * n).sum(1)
    rr = (r * r).sum(1)
    d2 = 0.75 * along ** 2 + 0.25 * rr
    e = sigma ** 2 * d2 / (d2 + sigma ** 2)
    de = sigma ** 4 / (d2 + sigma ** 2) ** 2
    return e, de[:, None] * (1.5 * along[:, None] * n + 0.5 * r)


def cauchy(diff_cm: np.ndarray, weights: np.ndarray, scale: float) -> tuple[float, np.ndarray]:
    """scale * sum_i w_i 100 log(1 + |diff_i|^2 / 100) (diff (L, 3) cm) and its gradient
    with respect to diff (L, 3)."""
    d2 = (diff_cm ** 2).sum(1)
    e = scale * float((weights * 100.0 * np.log1p(d2 / 100.0)).sum())
    g = (scale * weights * 100.0 / (100.0 + d2))[:, None] * 2.0 * diff_cm
    return e, g


class Objective:
    """Scan data (normalised frame) + model + priors; evaluates and minimises the energy."""

    def __init__(self, dbody: DiffBody, points: np.ndarray, normals: np.ndarray, partial: bool = False,
                 landmarks: dict[int, np.ndarray] | None = None, seed: int = 0,
                 landmark_weights: dict[int, float] | None = None, tree: cKDTree | None = None,
                 vertex_landmarks: dict[int, tuple[np.ndarray, float]] | None = None):
        self.db, self.body = dbody, dbody.body
        self.prior = PosePrior(self.body)
        self.points, self.normals = points, normals
        self.tree = cKDTree(points) if tree is None else tree  # tree: of ``points``, if the caller has one
        self.partial = partial
        self.rng = np.random.default_rng(seed)
        self.order = self.rng.permutation(len(points))
        landmarks = landmarks or {}
        self.lm_idx = np.array(sorted(landmarks), dtype=np.int64)
        self.lm_pts = np.array([landmarks[i] for i in self.lm_idx], dtype=np.float64).reshape(-1, 3)
        w = landmark_weights or {}
        self.lm_w = np.array([float(w.get(int(i), 1.0)) for i in self.lm_idx])
        self.anny = self.body.name == "anny"
        self._subsets: dict[int, np.ndarray] = {}
        self._rest_n = None  # (shape's bytes, rest vertex normals (N, 3)): ``rest_normals``
        # body vertex -> (point, weight): face landmarks (nose, ears) that orient the head
        vl = vertex_landmarks or {}
        self.vlm_idx = np.array(sorted(vl), dtype=np.int64)
        self.vlm_pts = np.array([vl[i][0] for i in self.vlm_idx], dtype=np.float64).reshape(-1, 3)
        self.vlm_w = np.array([float(vl[i][1]) for i in self.vlm_idx])
        self._moments = None  # (variables' key, Adam m, v, steps) at the end of the last stage
        self.steps = 0  # optimiser steps taken, all stages together
        self.history: list | None = None  # a list: (sigma, step, energy) at every refresh is appended

    def param_from_shape(self, shape: np.ndarray) -> np.ndarray:
        return param_from_shape(self.anny, shape)

    # -- correspondences -------------------------------------------------------------
    def vertex_subset(self, n: int | None) -> np.ndarray | None:
        """A fixed subset of ~n body vertices (head and hands thinned 3x; the face landmarks'
        vertices always in), or None for all."""
        if n is None or n >= self.body.n_vertices:
            return None
        if n not in self._subsets:
            thin_part = np.array([l.startswith(("head", "face", "hand")) for l in self.body.part_labels], bool)
            thin = thin_part[np.asarray(self.body.vertex_part, dtype=np.int64)]  # per part, then per vertex
            w = np.where(thin, 1.0, 3.0)
            pick = self.rng.choice(self.body.n_vertices, size=n, replace=False, p=w / w.sum())
            self._subsets[n] = np.union1d(pick, self.vlm_idx)
        return self._subsets[n]

    def correspond(self, x: np.ndarray, nb: np.ndarray, pts: np.ndarray, pn: np.ndarray, gate_cm: float):
        """Scan->body (first of 8 nearest body vertices with compatible normal) and
        body->scan (nearest scan point within the gate, normals agreeing) pairs. The 8
        nearest are asked for only where the nearest one's normal disagrees (the same pairs)."""
        tree = cKDTree(x, balanced_tree=False, compact_nodes=False)
        _, near = tree.query(pts, k=1, workers=QUERY_WORKERS)
        ok = np.einsum("pd,pd->p", pn, nb[near]) > 0.2
        retry = np.flatnonzero(~ok)
        if len(retry):
            _, idx = tree.query(pts[retry], k=min(8, len(x)))
            idx = idx.reshape(len(retry), -1)
            ok8 = np.einsum("pd,pkd->pk", pn[retry], nb[idx]) > 0.2
            found = ok8.any(axis=1)
            near[retry[found]] = idx[found, np.argmax(ok8[found], axis=1)]
            ok[retry[found]] = True
        has = np.flatnonzero(ok)
        s2b = (has, near[has])
        d, j = self.tree.query(x, k=1, distance_upper_bound=gate_cm / 100.0, workers=QUERY_WORKERS)
        hit = np.flatnonzero(np.isfinite(d))
        good = hit[np.einsum("nd,nd->n", nb[hit], self.normals[j[hit]]) > 0.5]
        b2s = (good, self.points[j[good]], self.normals[j[good]])
        return s2b, b2s

    def data_energy(self, x: np.ndarray, nb: np.ndarray, pts: np.ndarray, s2b, b2s, cfg: StageSettings
                    ) -> tuple[float, np.ndarray]:
        """Mean robust scan->body + weighted body->scan terms (cm^2), and the gradient with
        respect to the posed vertices x (n, 3)."""
        g = np.zeros_like(x)
        si, bi = s2b
        e, gr = robust_plane((pts[si] - x[bi]) * 100.0, nb[bi], cfg.sigma_cm)
        scale = 1.0 / max(len(pts), 1)
        energy = float(e.sum()) * scale
        w = -100.0 * scale * gr
        for c in range(3):  # np.add.at's sums, by column (bincount: several times faster)
            g[:, c] = np.bincount(bi, weights=w[:, c], minlength=len(x))
        vi, sp, sn = b2s
        if cfg.b2s_weight > 0 and len(vi):
            e, gr = robust_plane((x[vi] - sp) * 100.0, sn, cfg.sigma_cm)
            scale = cfg.b2s_weight / len(x)
            energy += float(e.sum()) * scale
            g[vi] += 100.0 * scale * gr  # each body vertex pairs at most once
        return energy, g

    def landmark_energy(self, heads: np.ndarray) -> tuple[float, np.ndarray]:
        """0.05 * weighted mean Cauchy(landmark distance, 10 cm) in cm^2 of the bone heads
        (J, 3) (normalised frame): strong near, bounded far (a landmark on a wrong-armed start
        must not drag the whole body). Weights: detection confidence (<= 1) or 1 (the user's
        own). Returns the energy and its gradient with respect to ``heads``."""
        g = np.zeros_like(heads)
        if not len(self.lm_idx):
            return 0.0, g
        e, gd = cauchy((heads[self.lm_idx] - self.lm_pts) * 100.0, self.lm_w, 0.05 / len(self.lm_idx))
        np.add.at(g, self.lm_idx, 100.0 * gd)
        return e, g

    def vertex_landmark_energy(self, x: np.ndarray, sub: np.ndarray | None) -> tuple[float, np.ndarray]:
        """The landmark term for the face landmarks' vertices, read from ``x`` (posed vertices of
        ``sub``, or all): the same bounded Cauchy as ``landmark_energy`` (cm^2), and its gradient."""
        g = np.zeros_like(x)
        if not len(self.vlm_idx):
            return 0.0, g
        at = self.vlm_idx if sub is None else np.searchsorted(sub, self.vlm_idx)
        e, gd = cauchy((x[at] - self.vlm_pts) * 100.0, self.vlm_w, 0.05 / len(self.vlm_idx))
        np.add.at(g, at, 100.0 * gd)
        return e, g

    def rest_normals(self, shape: np.ndarray) -> np.ndarray:
        """Vertex normals (N, 3) of the whole rest mesh of ``shape`` (S,); the last shape's kept (every
        start scouted has the same). Read-only."""
        key = np.asarray(shape, dtype=np.float64).tobytes()
        if self._rest_n is None or self._rest_n[0] != key:
            self._rest_n = (key, vertex_normals(self.db.rest(shape)[0], self.db.faces))
        return self._rest_n[1]

    # -- one stage -------------------------------------------------------------------
    def run(self, state: FitState, cfg: StageSettings) -> FitState:
        """Minimise the energy over the stage's free variables; returns the updated state."""
        stage = self.stage(state, cfg)
        while True:
            try:
                next(stage)
            except StopIteration as done:
                return done.value

    def stage(self, state: FitState, cfg: StageSettings):
        """``run`` as a generator: yields (step, energy) at every correspondence refresh (before
        its stop test), so a caller may drop a stage part-way (``core.fitting._scout_starts``);
        its return value (``StopIteration.value``) is the state ``run`` returns."""
        pts = self.points[self.order[: cfg.n_points]]
        pn = self.normals[self.order[: cfg.n_points]]
        sub = self.vertex_subset(cfg.n_body)
        free = np.zeros(self.body.n_bones, bool) if cfg.bones is None else self.prior.stage_mask(cfg.bones).copy()
        free[list(cfg.held)] = False
        mask = free.astype(np.float64)[:, None]
        base_rot = np.asarray(state.rotations, dtype=np.float64)
        r0 = np.asarray(state.r0, dtype=np.float64)
        delta, t = np.array(state.delta, dtype=np.float64), np.array(state.t, dtype=np.float64)
        var = np.zeros_like(base_rot)
        z = self.param_from_shape(state.shape)
        groups = [(delta, 0.01 * cfg.lr), (t, 0.005 * cfg.lr)]
        if free.any():
            groups.append((var, 0.03 * cfg.lr))
        if cfg.shape:
            groups.append((z, (0.05 if self.anny else 0.1) * cfg.lr))
        opt = Adam(groups, lambda i: 1.0 - 0.7 * i / max(cfg.iters, 1))
        shapes = (tuple(p.shape for p, _ in groups), free.tobytes(), bool(cfg.shape))  # the same variables
        if cfg.carry and self._moments is not None and self._moments[0] == shapes:
            opt.m, opt.v = [m.copy() for m in self._moments[1]], [v.copy() for v in self._moments[2]]
            opt.n0 = self._moments[3]
        rigid = not free.any() and not cfg.shape  # the body in its own frame is fixed
        shape, _ = shape_from_param(self.anny, z)
        # normals of a vertex subset: the rest mesh's (the stage's first shape) turned by each vertex's
        # blended bone transform (no pose of the whole body); all vertices: the posed mesh's own
        rest_n = None if sub is None else self.rest_normals(shape)[sub]
        static = None
        if rigid:
            tape = self.db.pose(shape, base_rot, sub=sub)
            static = (tape, vertex_normals(tape.vertices, self.db.faces) if sub is None
                      else skinned_normals(tape, rest_n))
        s2b = b2s = nb = None
        energy, before = 0.0, None
        for it in range(cfg.iters + 1):
            rotations = base_rot + mask * var
            shape, dshape = shape_from_param(self.anny, z)
            r_delta, dr_delta = rotvec_to_matrix_grad(delta)
            r = r_delta @ r0
            tape = static[0] if rigid else self.db.pose(shape, rotations, sub=sub)
            v = tape.vertices
            x = v @ r.T + t
            if it % cfg.every == 0:
                if rigid:
                    nb = static[1] @ r.T
                elif sub is None:
                    nb = vertex_normals(x, self.db.faces)
                else:
                    nb = skinned_normals(tape, rest_n) @ r.T
                s2b, b2s = self.correspond(x, nb, pts, pn, cfg.b2s_gate_cm)
            heads = tape.world_heads @ r.T + t
            e_data, g_x = self.data_energy(x, nb, pts, s2b, b2s, cfg)
            e_lm, g_heads = self.landmark_energy(heads)
            e_vlm, g_vlm = self.vertex_landmark_energy(x, sub)
            energy = e_data + e_lm + e_vlm
            g_x += g_vlm
            e_prior, g_prior = self.prior.energy(rotations) if free.any() else (0.0, None)
            e_shape, g_shape_reg = shape_energy(self.anny, shape) if cfg.shape else (0.0, None)
            energy += e_prior + e_shape
            if it % cfg.every == 0:
                if self.history is not None:
                    self.history.append((cfg.sigma_cm, it, energy))
                yield it, energy
                # the first refresh may raise the energy (pairs moved with the body): judged from the second on
                if cfg.stop is not None and before is not None and energy > (1.0 - cfg.stop) * before:
                    break  # no longer falling: these variables are the stage's result
                if it > 0:
                    before = energy if before is None else min(before, energy)
            if it == cfg.iters:
                break
            self.steps += 1
            # X = v r^T + t, heads likewise: gradients of r, t, and of v and the body's own heads
            g_r = g_x.T @ v + g_heads.T @ tape.world_heads
            g_t = g_x.sum(0) + g_heads.sum(0)
            grads = [rotvec_backward(g_r @ r0.T, dr_delta), g_t]
            if not rigid:
                g_shape, g_rotations, _ = self.db.backward(tape, g_x @ r, g_heads @ r)
                if free.any():
                    grads.append(mask * (g_rotations + g_prior))
                if cfg.shape:
                    grads.append((g_shape + g_shape_reg) * dshape)
            opt.step(grads)
        if cfg.iters > 0:  # an evaluation (no step) leaves the last stage's moments as they were
            self._moments = (shapes, opt.m, opt.v, opt.n0 + opt.i)
        shape, _ = shape_from_param(self.anny, z)
        return FitState(state.r0, delta.copy(), t.copy(), base_rot + mask * var, shape, state.name, float(energy))

    def evaluate(self, state: FitState, sigma_cm: float = 2.0, n_points: int = 4000) -> float:
        """Data + landmark energy of a state with fresh correspondences (for ranking starts)."""
        cfg = StageSettings(iters=0, n_points=n_points, sigma_cm=sigma_cm, bones=None, n_body=None)
        return self.run(state, cfg).energy


__all__ = ["Adam", "FitState", "StageSettings", "Objective", "param_from_shape", "shape_energy",
           "shape_from_param", "robust_plane"]
