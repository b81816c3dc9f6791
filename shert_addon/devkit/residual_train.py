"""``python -m shert_addon train completion-residual --out W.npz``: the learned correction to
the biharmonic fill (``core.learned.residual_fill``), trained self-supervised on the dressed
family's development split (``residual_data``: held-out subjects and garments refused).

Each training subject i gets, ``masks`` times, an artificial hole set: the real SNS hole
pattern of another subject j (same sub-template topology; with probability 0.3 the union
with a third), and with probability ``disc_p`` also 3 round patches of 5-15 cm (star pose)
on its covered surface. The completer input is i's own SNS output with those vertices
unknown; the rows are the vertices i knew and the mask hid that stay free after the
default dilation and part replacement; the target is i's sampled displacement minus the
biharmonic fill (units ``DISP_SCALE``). An MLP (torch, CPU) fits it with the Huber loss;
its last layer starts at 0. The last ``n_val`` seeds validate (masks of their own draw).
Deterministic by seed (torch's CPU kernels aside).
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from ..core.learned import residual_fill as rf
from ..core.registration.completion import CompletionInput, CompletionSettings


def _input(st, sample: dict, known: np.ndarray) -> CompletionInput:
    return CompletionInput(st.faces, st.corner_uvs, sample["star_vertices"].astype(np.float64),
                           sample["star_normals"].astype(np.float64), sample["displacement"].astype(np.float64),
                           known, st.vertex_part, st.body.part_labels, st.laplacian, st.adjacency,
                           replace=tuple(str(p) for p in sample["replace"]))


def disc_mask(star: np.ndarray, allowed: np.ndarray, blocked: np.ndarray, rng: np.random.Generator,
              count: int) -> np.ndarray:
    """(N,) bool: ``count`` balls of 2.5-7.5 cm radius (star pose) centred on ``allowed``
    vertices at least radius + 2 cm from every ``blocked`` one (as ``cut_holes`` picks its centres)."""
    from scipy.spatial import cKDTree

    out = np.zeros(len(allowed), bool)
    cand = np.flatnonzero(allowed)
    cand = rng.choice(cand, size=min(20_000, cand.size), replace=False) if cand.size else cand
    far = cKDTree(star[blocked]).query(star[cand], distance_upper_bound=0.1)[0] if blocked.any() else np.inf + cand
    for _ in range(count):
        r = rng.uniform(0.025, 0.075)
        idx = cand[(far > r + 0.02) & ~out[cand]]
        if idx.size:
            out |= np.linalg.norm(star - star[rng.choice(idx)], axis=1) < r
    return out


def sns_components(st, known_other: np.ndarray, known: np.ndarray, rng: np.random.Generator, count: int,
                   sizes=(50, 5000)) -> np.ndarray:
    """(N,) bool: up to ``count`` connected hole components of another subject's SNS output
    (``known_other`` False), with ``sizes`` vertices, lying at least 90 % on ``known`` vertices."""
    from scipy.sparse.csgraph import connected_components

    hole = ~known_other
    n, label = connected_components(st.adjacency[hole][:, hole], directed=False)
    size = np.bincount(label, minlength=n)
    inside = np.bincount(label, weights=known[hole].astype(float), minlength=n)
    ok = np.flatnonzero((size >= sizes[0]) & (size <= sizes[1]) & (inside >= 0.9 * size))
    out = np.zeros(len(known), bool)
    if ok.size:
        pick = rng.choice(ok, size=min(count, ok.size), replace=False)
        out[np.flatnonzero(hole)[np.isin(label, pick)]] = True
    return out


def sample_rows(st, data: list[dict], i: int, rng: np.random.Generator, settings: CompletionSettings
                ) -> tuple[np.ndarray, np.ndarray]:
    """(features (M, F), target (M,)) of one artificial hole set on sample ``i`` (module docstring)."""
    from ..core.registration.completion import part_mask

    s = data[i]
    others = [k for k in range(len(data)) if k != i]
    parts = part_mask(st.vertex_part, st.body.part_labels, tuple(settings.replace) + ("face", "hands", "feet"))
    hide = disc_mask(s["star_vertices"], s["known"] & ~parts, ~s["known"] | parts, rng, int(rng.integers(1, 4)))
    hide |= sns_components(st, data[int(rng.choice(others))]["known"], s["known"] & ~parts, rng,
                           int(rng.integers(1, 4)))
    known = s["known"] & ~hide
    feats, b, free = rf.fill_features(_input(st, s, known), settings, active=hide & s["known"])
    rows = free & s["known"] & hide
    return feats[rows], ((s["displacement"] - b) / rf.DISP_SCALE)[rows].astype(np.float32)


def make_rows(st, data, indices, masks: int, seed: int, settings, progress=None) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = [], []
    for i in indices:
        rng = np.random.default_rng([seed, int(data[i]["seed"])])
        for _ in range(masks):
            x, y = sample_rows(st, data, i, rng, settings)
            xs.append(x)
            ys.append(y)
        if progress:
            progress(f"rows of subject {data[i]['seed']}: {sum(len(y) for y in ys)} so far")
    return np.concatenate(xs), np.concatenate(ys)


def _mlp(torch, widths):
    layers = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [torch.nn.Linear(a, b), torch.nn.SiLU()]
    net = torch.nn.Sequential(*layers[:-1])
    torch.nn.init.zeros_(net[-1].weight)
    torch.nn.init.zeros_(net[-1].bias)
    return net


def fit_mlp(x, y, xv, yv, hidden=(64, 64), steps: int = 3000, batch: int = 4096, lr: float = 3e-3, seed: int = 0,
            beta: float = 0.1, stream=None) -> tuple[dict, list]:
    """Train the MLP on rows (x, y); returns (numpy params incl. mean / std, validation log)."""
    import torch

    torch.manual_seed(seed)
    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-6
    net = _mlp(torch, (x.shape[1], *hidden, 1))
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    tx, ty = torch.from_numpy((x - mean) / std).float(), torch.from_numpy(y).float()
    vx, vy = torch.from_numpy((xv - mean) / std).float(), torch.from_numpy(yv).float()
    gen = torch.Generator().manual_seed(seed)
    log = []
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(tx), (batch,), generator=gen)
        loss = torch.nn.functional.smooth_l1_loss(net(tx[idx])[:, 0], ty[idx], beta=beta)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 500 == 0 or step == steps:
            with torch.no_grad():
                err = (net(vx)[:, 0] - vy).abs()
            log.append({"step": step, "train_huber": float(loss.detach()), "val_mae_mm": float(err.mean()) * 1000 * rf.DISP_SCALE,
                        "val_p95_mm": float(torch.quantile(err[:200_000], 0.95)) * 1000 * rf.DISP_SCALE})
            if stream:
                stream.write(json.dumps(log[-1]) + "\n")
                stream.flush()
    params = {"mean": mean, "std": std}
    lin = [m for m in net if isinstance(m, torch.nn.Linear)]
    for k, m in enumerate(lin):
        params[f"W{k}"] = m.weight.detach().numpy().T.copy()
        params[f"b{k}"] = m.bias.detach().numpy().copy()
    return params, log


def train_residual(out: str | Path, n_subjects: int = 40, n_val: int = 6, masks: int = 4, steps: int = 3000,
                   hidden=(64, 64), cache: str | Path = "build/learned/residual_dressed", seed: int = 0,
                   threads: int = 1, scan_triangles: int = 60_000, stream=None) -> dict:
    """Data (cached), rows, MLP; writes ``out`` (.npz) and ``out``.log.json; returns a summary."""
    import torch

    from ..core.body import load_body_model
    from ..core.registration.subtemplate import build_subtemplate
    from .residual_data import build_vertex_dataset

    stream = stream or sys.stderr
    torch.set_num_threads(int(threads))
    t0 = time.perf_counter()
    body = load_body_model("anny")
    st = build_subtemplate(body)
    data = build_vertex_dataset(body, st, range(n_subjects), cache, scan_triangles,
                                lambda m: stream.write(m + "\n"))
    t_data = time.perf_counter() - t0
    settings = CompletionSettings()
    train, val = range(n_subjects - n_val), range(n_subjects - n_val, n_subjects)
    x, y = make_rows(st, data, train, masks, seed, settings)
    xv, yv = make_rows(st, data, val, 2, seed + 1, settings)
    t_rows = time.perf_counter() - t0 - t_data
    stream.write(f"{len(y)} training rows, {len(yv)} validation rows ({t_rows:.0f} s)\n")
    params, log = fit_mlp(x, y, xv, yv, hidden, steps, seed=seed, stream=stream)
    t_fit = time.perf_counter() - t0 - t_data - t_rows
    base = {"val_mae_mm": float(np.abs(yv).mean()) * 1000 * rf.DISP_SCALE,
            "val_p95_mm": float(np.percentile(np.abs(yv), 95)) * 1000 * rf.DISP_SCALE}
    meta = {"kind": "completion-residual", "features": list(rf.FEATURES), "hidden": list(hidden), "steps": steps,
            "family": "dressed (development split)", "seeds": f"0..{n_subjects - 1}", "validation_seeds": n_val,
            "masks_per_subject": masks, "train_rows": int(len(y)), "smooth_sweeps": 4,
            "settings": dataclasses.asdict(settings), "biharmonic_val": base, "final": log[-1],
            "seconds": {"data": round(t_data, 1), "rows": round(t_rows, 1), "fit": round(t_fit, 1)}}
    rf.write_residual_weights(out, params, meta)
    Path(str(out) + ".log.json").write_text(json.dumps({"meta": meta, "log": log}, indent=1))
    return {"out": str(out), **meta}
