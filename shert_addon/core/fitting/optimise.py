"""The fit itself: robust two-way scan/body distance + priors, minimised with Adam.

Body in the normalised scan frame: X = R (exp(delta) R0) @ v(shape, bone rotations) + t,
with the root bone's own rotation held at zero (R carries the global orientation).
Distances inside the objective are in centimetres; rotations in radians.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from .priors import PosePrior
from .torch_body import TorchBody, rotvec_to_matrix, vertex_normals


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
        return rotvec_to_matrix(torch.as_tensor(self.delta)).numpy() @ self.r0


@dataclass
class StageSettings:
    """iters, scan points used, GM scale sigma (cm), which bones are free (stage index or
    None: rigid), shape free, learning-rate scale, body->scan weight and gate (cm)."""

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


class Adam:
    """``torch.optim.Adam`` with its defaults (betas 0.9 / 0.999, eps 1e-8; the single-tensor
    update, operation for operation) and each group's lr = its base lr x ``schedule(step)``
    (as ``LambdaLR``), without torch.optim: its first use imports torch._dynamo (1.6 s of a
    10 s fit).  groups: [{"params": [tensor], "lr": float}]."""

    def __init__(self, groups, schedule=lambda i: 1.0):
        self.groups = [(list(g["params"]), float(g["lr"])) for g in groups]
        self.schedule, self.i = schedule, 0
        self.state = {id(p): [0.0, torch.zeros_like(p), torch.zeros_like(p)] for ps, _ in self.groups for p in ps}

    def zero_grad(self) -> None:
        for params, _ in self.groups:
            for p in params:
                p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        b1, b2 = 0.9, 0.999
        for params, base_lr in self.groups:
            lr = base_lr * self.schedule(self.i)
            for p in params:
                if p.grad is None:
                    continue
                st = self.state[id(p)]
                st[0] += 1.0
                step, m, v = st
                m.lerp_(p.grad, 1 - b1)
                v.mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
                denom = (v.sqrt() / (1 - b2 ** step) ** 0.5).add_(1e-8)
                p.addcdiv_(m, denom, value=-(lr / (1 - b1 ** step)))
        self.i += 1


def param_from_shape(anny: bool, shape: np.ndarray) -> np.ndarray:
    """The free variable of a shape: anny's phenotypes (0..1) through the logit, else as is."""
    if anny:
        s = np.clip(shape, 0.01, 0.99)
        return np.log(s / (1 - s))
    return np.asarray(shape, dtype=np.float64).copy()


def shape_energy(anny: bool, shape: torch.Tensor) -> torch.Tensor:
    """Shape regulariser: anny's phenotypes toward 0.5, SMPL-X betas toward 0."""
    if anny:
        return 0.5 * ((shape - 0.5) ** 2).sum()
    return 0.02 * (shape ** 2).sum()


class Objective:
    """Scan data (normalised frame) + model + priors; evaluates and minimises the energy."""

    def __init__(self, tbody: TorchBody, points: np.ndarray, normals: np.ndarray, partial: bool = False,
                 landmarks: dict[int, np.ndarray] | None = None, seed: int = 0,
                 landmark_weights: dict[int, float] | None = None, tree: cKDTree | None = None,
                 vertex_landmarks: dict[int, tuple[np.ndarray, float]] | None = None):
        self.tb, self.body = tbody, tbody.body
        self.prior = PosePrior(self.body)
        self.points, self.normals = points, normals
        self.tree = cKDTree(points) if tree is None else tree  # tree: of ``points``, if the caller has one
        self.partial = partial
        self.rng = np.random.default_rng(seed)
        self.order = self.rng.permutation(len(points))
        self.lm_idx = np.array(sorted(landmarks), dtype=np.int64) if landmarks else np.zeros(0, np.int64)
        self.lm_pts = torch.as_tensor(np.array([landmarks[i] for i in self.lm_idx])) if landmarks else None
        self.anny = self.body.name == "anny"
        self.dtype = tbody.dtype
        self._subsets: dict[int, np.ndarray] = {}
        # body vertex -> (point, weight): face landmarks (nose, ears) that orient the head
        vl = vertex_landmarks or {}
        self.vlm_idx = np.array(sorted(vl), dtype=np.int64)
        self.vlm_pts = torch.as_tensor(np.array([vl[i][0] for i in self.vlm_idx]).reshape(-1, 3), dtype=self.dtype)
        self.vlm_w = torch.as_tensor([float(vl[i][1]) for i in self.vlm_idx], dtype=self.dtype)
        if self.lm_pts is not None:
            self.lm_pts = self.lm_pts.to(self.dtype)
            w = landmark_weights or {}
            self.lm_w = torch.as_tensor([float(w.get(int(i), 1.0)) for i in self.lm_idx], dtype=self.dtype)

    # -- parametrisation -------------------------------------------------------------
    def shape_from_param(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(z) if self.anny else z

    def param_from_shape(self, shape: np.ndarray) -> np.ndarray:
        return param_from_shape(self.anny, shape)

    def shape_energy(self, shape: torch.Tensor) -> torch.Tensor:
        return shape_energy(self.anny, shape)

    # -- correspondences -------------------------------------------------------------
    def vertex_subset(self, n: int | None) -> np.ndarray | None:
        """A fixed subset of ~n body vertices (head and hands thinned 3x; the face landmarks'
        vertices always in), or None for all."""
        if n is None or n >= self.body.n_vertices:
            return None
        if n not in self._subsets:
            labels = [self.body.part_labels[k] for k in self.body.vertex_part]
            thin = np.array([l.startswith(("head", "face", "hand")) for l in labels])
            w = np.where(thin, 1.0, 3.0)
            pick = self.rng.choice(self.body.n_vertices, size=n, replace=False, p=w / w.sum())
            self._subsets[n] = np.union1d(pick, self.vlm_idx)
        return self._subsets[n]

    def correspond(self, x: np.ndarray, nb: np.ndarray, pts: np.ndarray, pn: np.ndarray, gate_cm: float):
        """Scan->body (first of 8 nearest body vertices with compatible normal) and
        body->scan (nearest scan point within the gate, normals agreeing) pairs."""
        _, idx = cKDTree(x).query(pts, k=8)
        ok = np.einsum("pd,pkd->pk", pn, nb[idx]) > 0.2
        first = np.argmax(ok, axis=1)
        has = np.flatnonzero(ok.any(axis=1))
        s2b = (torch.as_tensor(has), torch.as_tensor(idx[has, first[has]]))
        d, j = self.tree.query(x, k=1)
        good = (d < gate_cm / 100.0) & (np.einsum("nd,nd->n", nb, self.normals[j]) > 0.5)
        b2s = (torch.as_tensor(np.flatnonzero(good)), torch.as_tensor(self.points[j[good]], dtype=self.dtype),
               torch.as_tensor(self.normals[j[good]], dtype=self.dtype))
        return s2b, b2s

    @staticmethod
    def _gm(r: torch.Tensor, n: torch.Tensor, sigma: float) -> torch.Tensor:
        """Geman-McClure of the point-to-plane-weighted residual (cm) r (M, 3), normals n (M, 3)."""
        along = (r * n).sum(1)
        tang = (r * r).sum(1) - along ** 2
        d2 = along ** 2 + 0.25 * tang
        return sigma ** 2 * d2 / (d2 + sigma ** 2)

    def data_energy(self, x: torch.Tensor, nb: torch.Tensor, pts_t, s2b, b2s, cfg: StageSettings) -> torch.Tensor:
        """Mean robust scan->body + weighted body->scan terms (cm^2)."""
        si, bi = s2b
        e = self._gm((pts_t[si] - x[bi]) * 100.0, nb[bi], cfg.sigma_cm).sum() / max(len(pts_t), 1)
        vi, sp, sn = b2s
        if cfg.b2s_weight > 0 and len(vi):
            e = e + cfg.b2s_weight * self._gm((x[vi] - sp) * 100.0, sn, cfg.sigma_cm).sum() / len(x)
        return e

    def landmark_energy(self, world: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """0.05 * weighted mean Cauchy(landmark distance, 10 cm) in cm^2: strong near,
        bounded far (a landmark on a wrong-armed start must not drag the whole body).
        Weights: detection confidence (<= 1) or 1 (the user's own)."""
        if self.lm_pts is None:
            return torch.zeros((), dtype=self.dtype)
        j = world[self.lm_idx, :3, 3] @ r.T + t
        d2 = (((j - self.lm_pts) * 100.0) ** 2).sum(1)
        return 0.05 * (self.lm_w * 100.0 * torch.log1p(d2 / 100.0)).sum() / max(len(self.lm_idx), 1)

    def vertex_landmark_energy(self, x: torch.Tensor, sub: np.ndarray | None) -> torch.Tensor:
        """The landmark term for the face landmarks' vertices, read from ``x`` (posed vertices of
        ``sub``, or all): the same bounded Cauchy as ``landmark_energy`` (cm^2)."""
        if not len(self.vlm_idx):
            return torch.zeros((), dtype=self.dtype)
        at = self.vlm_idx if sub is None else np.searchsorted(sub, self.vlm_idx)
        d2 = (((x[torch.as_tensor(at)] - self.vlm_pts) * 100.0) ** 2).sum(1)
        return 0.05 * (self.vlm_w * 100.0 * torch.log1p(d2 / 100.0)).sum() / len(self.vlm_idx)

    # -- one stage -------------------------------------------------------------------
    def run(self, state: FitState, cfg: StageSettings) -> FitState:
        """Minimise the energy over the stage's free variables; returns the updated state."""
        dt = self.dtype
        pts = self.points[self.order[: cfg.n_points]]
        pn = self.normals[self.order[: cfg.n_points]]
        pts_t = torch.as_tensor(pts, dtype=dt)
        sub = self.vertex_subset(cfg.n_body)
        free = np.zeros(self.body.n_bones, bool) if cfg.bones is None else self.prior.stage_mask(cfg.bones)
        mask = torch.as_tensor(free, dtype=dt)[:, None]
        base_rot = torch.as_tensor(state.rotations, dtype=dt)
        r0 = torch.as_tensor(state.r0, dtype=dt)
        delta = torch.tensor(state.delta, dtype=dt, requires_grad=True)
        t = torch.tensor(state.t, dtype=dt, requires_grad=True)
        var = torch.zeros_like(base_rot, requires_grad=True)
        z = torch.tensor(self.param_from_shape(state.shape), dtype=dt, requires_grad=True)
        groups = [{"params": [delta], "lr": 0.01 * cfg.lr}, {"params": [t], "lr": 0.005 * cfg.lr}]
        if free.any():
            groups.append({"params": [var], "lr": 0.03 * cfg.lr})
        if cfg.shape:
            groups.append({"params": [z], "lr": (0.05 if self.anny else 0.1) * cfg.lr})
        opt = Adam(groups, lambda i: 1.0 - 0.7 * i / max(cfg.iters, 1))
        static = None
        if not free.any() and not cfg.shape:  # rigid: the body in its own frame is fixed
            with torch.no_grad():
                full, world0 = self.tb.pose(self.shape_from_param(z), base_rot)
                n_body = vertex_normals(full, self.tb.faces)
                static = (full if sub is None else full[torch.as_tensor(sub)], world0,
                          n_body if sub is None else n_body[torch.as_tensor(sub)])
        s2b = b2s = nb = None
        energy = torch.zeros((), dtype=dt)
        for it in range(cfg.iters + 1):
            rotations = base_rot + mask * var
            shape = self.shape_from_param(z)
            r = rotvec_to_matrix(delta) @ r0
            if static is None:
                v, world = self.tb.pose(shape, rotations, sub=sub)
            else:
                v, world = static[0], static[1]
            x = v @ r.T + t
            if it % cfg.every == 0:
                with torch.no_grad():
                    if static is not None:
                        nb = static[2] @ r.T
                    else:
                        full = self.tb.pose(shape, rotations)[0] @ r.T
                        nb = vertex_normals(full, self.tb.faces)
                        nb = nb if sub is None else nb[torch.as_tensor(sub)]
                s2b, b2s = self.correspond(x.detach().double().numpy(), nb.double().numpy(), pts, pn, cfg.b2s_gate_cm)
            energy = (self.data_energy(x, nb, pts_t, s2b, b2s, cfg) + self.landmark_energy(world, r, t)
                      + self.vertex_landmark_energy(x, sub))
            if free.any():
                energy = energy + self.prior.energy(rotations)
            if cfg.shape:
                energy = energy + self.shape_energy(shape)
            if it == cfg.iters:
                break
            opt.zero_grad()
            energy.backward()
            opt.step()
        d64 = lambda a: a.detach().double().numpy().copy()  # noqa: E731
        return FitState(state.r0, d64(delta), d64(t), d64(base_rot + mask * var),
                        d64(self.shape_from_param(z)), state.name, float(energy.detach()))

    def evaluate(self, state: FitState, sigma_cm: float = 2.0, n_points: int = 4000) -> float:
        """Data + landmark energy of a state with fresh correspondences (for ranking starts)."""
        cfg = StageSettings(iters=0, n_points=n_points, sigma_cm=sigma_cm, bones=None, n_body=None)
        with torch.no_grad():
            return self.run(state, cfg).energy


__all__ = ["Adam", "FitState", "StageSettings", "Objective"]
