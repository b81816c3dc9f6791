"""``python -m shert_addon train completion-residual --out W.npz``: the learned correction to
the biharmonic fill (``core.learned.residual_fill``), trained self-supervised on the dressed
family's development split (``residual_data``: held-out subjects and garments refused).

Each training subject i gets ``masks`` artificial hole sets, each: 1-3 real SNS hole
components of another subject j (same sub-template topology, 50-5000 vertices, lying on
i's covered surface) and 1-3 round patches of 2.5-7.5 cm radius (star pose) centred on i's
covered surface away from its holes and from face, hands and feet (as ``cut_holes`` picks
its patches). The completer input is i's own SNS output with those vertices unknown; only
the free components that hold a hidden vertex are solved (:func:`sample_case`); the rows
are the vertices i knew and the mask hid; the target is i's sampled displacement minus the
biharmonic fill (units ``DISP_SCALE``). An MLP (torch, CPU, one thread) fits it with the
Huber loss, its last layer at 0 to start; the last ``n_val`` subjects validate through the
smoothed fill (:func:`case_errors`), and the step with the best validation is kept. Beside
it, the non-deep alternative: b + alpha (h - b), alpha fitted on the training rows
(``<out>_blend.npz``, a one-layer weights file of the same format). Deterministic by seed.
That is ``--recipe whole`` (issue 24, next pass).

The default, ``--recipe cuts`` (third pass, :func:`train_residual_cuts`): the cases are
holes cut out of the scans and registered again (``residual_cuts``: what the cut-hole
benchmark measures) on dressed development subjects and realistic seeds outside the
benchmark's, with the hole-relative features ("v2"), the realistic cases counted
``realistic_weight`` times, a smaller MLP at a lower rate, and the guard's ranges stored
with the weights; the global scale is chosen on validation.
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


def sample_case(st, data: list[dict], i: int, rng: np.random.Generator, settings: CompletionSettings,
                features=rf.fill_features) -> dict:
    """One artificial hole set on sample ``i`` (module docstring), restricted to its free
    vertices: ``free`` (K,) indices, ``x`` (K, F) features, ``b`` (K,) biharmonic fill and
    ``truth`` (K,) metres, ``rows`` (K,) bool: known to i and hidden by the mask (measured)."""
    from ..core.registration.completion import part_mask

    s = data[i]
    others = [k for k in range(len(data)) if k != i]
    parts = part_mask(st.vertex_part, st.body.part_labels, tuple(settings.replace) + ("face", "hands", "feet"))
    hide = disc_mask(s["star_vertices"], s["known"] & ~parts, ~s["known"] | parts, rng, int(rng.integers(1, 4)))
    hide |= sns_components(st, data[int(rng.choice(others))]["known"], s["known"] & ~parts, rng,
                           int(rng.integers(1, 4)))
    known = s["known"] & ~hide
    feats, b, free = features(_input(st, s, known), settings, active=hide & s["known"])
    idx = np.flatnonzero(free)
    return {"free": idx, "x": feats[idx], "b": b[idx], "truth": s["displacement"][idx].astype(np.float64),
            "rows": (s["known"] & hide)[idx]}


def make_cases(st, data, indices, masks: int, seed: int, settings) -> list[dict]:
    return [sample_case(st, data, i, np.random.default_rng([seed, int(data[i]["seed"]), m]), settings)
            for i in indices for m in range(masks)]


def rows_of(cases: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Training rows: (features (M, F), target (M,) = (truth - b) / DISP_SCALE)."""
    x = np.concatenate([c["x"][c["rows"]] for c in cases])
    y = np.concatenate([((c["truth"] - c["b"]) / rf.DISP_SCALE)[c["rows"]] for c in cases])
    return x, y.astype(np.float32)


def case_errors(cases: list[dict], adj, correction=None, sweeps: int = 4) -> dict:
    """Pooled |fill - truth| (mm) on the measured rows: mean and p95 of b + the smoothed
    ``correction(x)`` (units DISP_SCALE; None: the biharmonic fill itself)."""
    errs = []
    for c in cases:
        out = c["b"].copy()
        if correction is not None:
            r = np.zeros(adj.shape[0])
            free = np.zeros(adj.shape[0], bool)
            free[c["free"]] = True
            r[c["free"]] = correction(c["x"]) * rf.DISP_SCALE
            out += rf.smooth_correction(adj, r, free, sweeps)[c["free"]]
        errs.append(np.abs(out - c["truth"])[c["rows"]])
    e = 1000.0 * np.concatenate(errs)
    return {"mean_mm": round(float(e.mean()), 4), "p95_mm": round(float(np.percentile(e, 95)), 4)}


def fit_blend(cases: list[dict]) -> float:
    """The non-deep alternative: alpha of b + alpha (h - b) with the least mean |error| on
    the training rows (a grid of 0..1)."""
    x, y = rows_of(cases)
    grid = np.linspace(0.0, 1.0, 21)
    return float(grid[np.argmin([np.abs(y - a * x[:, 0]).mean() for a in grid])])


def _mlp(torch, widths):
    layers = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [torch.nn.Linear(a, b), torch.nn.SiLU()]
    net = torch.nn.Sequential(*layers[:-1])
    torch.nn.init.zeros_(net[-1].weight)
    torch.nn.init.zeros_(net[-1].bias)
    return net


def _params(net, torch, mean, std) -> dict:
    params = {"mean": mean.astype(np.float64), "std": std.astype(np.float64)}
    for k, m in enumerate([m for m in net if isinstance(m, torch.nn.Linear)]):
        params[f"W{k}"] = m.weight.detach().double().numpy().T.copy()
        params[f"b{k}"] = m.bias.detach().double().numpy().copy()
    return params


def fit_mlp(x, y, hidden=(64, 64), steps: int = 3000, batch: int = 4096, lr: float = 3e-3, seed: int = 0,
            beta: float = 0.1, weight_decay: float = 1e-4, validate=None, every: int = 250, stream=None,
            tail: float = 0.0, tail_q: float = 0.9) -> tuple[dict, list]:
    """Train the MLP on rows (x, y) (AdamW, cosine schedule, Huber loss, plus ``tail`` times
    :func:`tail_loss` of each batch); ``validate``: params -> {"mean_mm", "p95_mm"}, called every
    ``every`` steps; the params with the lowest mean + p95 / 4 are returned (the last ones
    without ``validate``), with the log."""
    import torch

    torch.manual_seed(seed)
    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-6
    net = _mlp(torch, (x.shape[1], *hidden, 1))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    tx, ty = torch.from_numpy((x - mean) / std).float(), torch.from_numpy(y).float()
    gen = torch.Generator().manual_seed(seed)
    log, best, best_score = [], None, np.inf
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(tx), (batch,), generator=gen)
        pred = net(tx[idx])[:, 0]
        loss = torch.nn.functional.smooth_l1_loss(pred, ty[idx], beta=beta)
        if tail:
            loss = loss + tail * tail_loss(torch, pred - ty[idx], tail_q)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % every == 0 or step == steps:
            params = _params(net, torch, mean, std)
            entry = {"step": step, "train_huber": round(float(loss.detach()), 5)}
            if validate is not None:
                v = validate(params)
                entry.update({"val_" + k: val for k, val in v.items()})
                score = v["mean_mm"] + 0.25 * v["p95_mm"]
                if score < best_score:
                    best, best_score = (params, step), score
            log.append(entry)
            if stream:
                stream.write(json.dumps(entry) + "\n")
                stream.flush()
    if best is None:
        return _params(net, torch, mean, std), log
    log.append({"kept_step": best[1]})
    return best[0], log


def tail_loss(torch, e, q: float = 0.9):
    """The batch's tail (issue 24, sixth pass): the mean |e| of its largest (1 - ``q``) share
    of residual errors ``e`` (units DISP_SCALE; the conditional value at risk above the ``q``
    quantile): its gradient moves only the rows the p95 is made of."""
    k = max(1, int(round((1.0 - q) * e.numel())))
    return torch.topk(e.abs(), k).values.mean()


def merge_ensemble(members: list[dict]) -> dict:
    """One MLP (``residual_fill`` format) whose output is the mean of ``members`` (same
    depth, same feature mean / std): the hidden layers side by side (block-diagonal), the
    last layer stacked and divided by their number."""
    k = len(members)
    n = sum(1 for key in members[0] if key.startswith("W"))
    out = {"mean": members[0]["mean"], "std": members[0]["std"]}
    for i in range(n):
        ws = [m[f"W{i}"] for m in members]
        if i == 0:
            out["W0"] = np.concatenate(ws, axis=1)
        else:
            out[f"W{i}"] = np.zeros((sum(w.shape[0] for w in ws), sum(w.shape[1] for w in ws)))
            r = c = 0
            for w in ws:
                out[f"W{i}"][r:r + w.shape[0], c:c + w.shape[1]] = w
                r, c = r + w.shape[0], c + w.shape[1]
        out[f"b{i}"] = np.concatenate([m[f"b{i}"] for m in members])
    last = np.concatenate([m[f"W{n - 1}"] for m in members], axis=0) / k
    out[f"W{n - 1}"] = last
    out[f"b{n - 1}"] = np.array([sum(m[f"b{n - 1}"][0] for m in members) / k])
    return out


def train_residual(out: str | Path, n_subjects: int = 100, n_val: int = 10, masks: int = 8, steps: int = 3000,
                   hidden=(64, 64), cache: str | Path = "build/learned/residual_dressed", seed: int = 0,
                   threads: int = 1, scan_triangles: int = 60_000, sweeps: int = 4, ensemble: int = 1,
                   drop: tuple[str, ...] = (), stream=None) -> dict:
    """Data (cached), cases, MLP; writes ``out`` (.npz), ``out``.log.json and the non-deep
    blend ``<out stem>_blend.npz``; returns a summary."""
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
    train = make_cases(st, data, range(n_subjects - n_val), masks, seed, settings)
    val = make_cases(st, data, range(n_subjects - n_val, n_subjects), 3, seed + 1, settings)
    x, y = rows_of(train)
    gone = [rf.FEATURES.index(f) for f in drop]  # features the model must not see: 0 in training, weights 0 after
    x[:, gone] = 0.0
    for c in val:
        c["x"][:, gone] = 0.0
    t_rows = time.perf_counter() - t0 - t_data
    adj = st.adjacency
    base = case_errors(val, adj)
    alpha = fit_blend(train)
    blend = case_errors(val, adj, lambda f: alpha * f[:, 0], 0)
    stream.write(f"{len(y)} training rows from {len(train)} hole sets ({t_rows:.0f} s); validation: biharmonic "
                 f"{base}, blend alpha {alpha} {blend}\n")
    members, log = [], []
    for m in range(ensemble):  # ``ensemble`` MLPs from seeds seed, seed + 1, ...: their mean
        p, lg = fit_mlp(x, y, hidden, steps, seed=seed + m, stream=stream,
                        validate=lambda q: case_errors(val, adj, lambda f: rf.mlp_forward(q, f), sweeps))
        members.append(p)
        log += [{"member": m, **e} for e in lg]
    for p in members:
        p["W0"][gone] = 0.0
        p["mean"][gone], p["std"][gone] = 0.0, 1.0
    params = members[0] if ensemble == 1 else merge_ensemble(members)
    t_fit = time.perf_counter() - t0 - t_data - t_rows
    meta = {"kind": "completion-residual", "fill_name": "learned residual", "features": list(rf.FEATURES),
            "hidden": list(hidden), "ensemble": ensemble, "dropped_features": list(drop), "steps": steps,
            "family": "dressed (development split)",
            "seeds": f"0..{n_subjects - 1}", "validation_subjects": n_val, "masks_per_subject": masks,
            "train_rows": int(len(y)), "smooth_sweeps": sweeps, "settings": dataclasses.asdict(settings),
            "validation": {"biharmonic": base, "blend": blend, "residual": case_errors(
                val, adj, lambda f: rf.mlp_forward(params, f), sweeps)}, "blend_alpha": alpha,
            "seconds": {"data": round(t_data, 1), "rows": round(t_rows, 1), "fit": round(t_fit, 1)}}
    rf.write_residual_weights(out, params, meta)
    n = rf.N_FEATURES
    w = np.zeros((n, 1))
    w[0, 0] = alpha
    rf.write_residual_weights(Path(out).with_name(Path(out).stem + "_blend.npz"),
                              {"mean": np.zeros(n), "std": np.ones(n), "W0": w, "b0": np.zeros(1)},
                              {"kind": "completion-residual", "fill_name": "learned blend", "blend_alpha": alpha,
                               "smooth_sweeps": 0, "validation": {"biharmonic": base, "blend": blend}})
    Path(str(out) + ".log.json").write_text(json.dumps({"meta": meta, "log": log}, indent=1))
    return {"out": str(out), **meta}


# --- issue 24, third pass: cut-and-re-registered holes (``residual_cuts``), hole-relative features, a guard

def cut_case(st, subject: dict, k: int, settings: CompletionSettings, features) -> dict:
    """Cut set ``k`` of ``subject`` (``residual_cuts``) as a case (keys of :func:`sample_case`):
    the cut scan's SNS output filled, the whole scan's displacement the truth, the rows the
    vertices the cut hid near a patch (the benchmark's)."""
    data = CompletionInput(st.faces, st.corner_uvs, subject["star_vertices"].astype(np.float64),
                           subject["star_normals"].astype(np.float64), subject["cut_disp"][k].astype(np.float64),
                           subject["cut_known"][k], st.vertex_part, st.body.part_labels, st.laplacian, st.adjacency,
                           replace=tuple(subject["cut_replace"][k]))
    test = subject["test"][k]
    feats, b, free = features(data, settings, active=test)
    idx = np.flatnonzero(free)
    return {"free": idx, "x": feats[idx], "b": b[idx], "truth": subject["whole_disp"][idx].astype(np.float64),
            "rows": test[idx], "family": subject["family"]}


def guard_ranges(x: np.ndarray, y: np.ndarray, q: float = 0.5) -> dict:
    """The guard's arrays (``residual_fill.guard``): each feature's training range (the
    ``q`` and 100 - ``q`` percentiles of the rows) and the correction's bound ``clip`` (the
    99th percentile of |target|, units DISP_SCALE)."""
    lo, hi = np.percentile(x, [q, 100.0 - q], axis=0)
    return {"lo": lo.astype(np.float64), "hi": hi.astype(np.float64),
            "clip": np.array([float(np.percentile(np.abs(y), 99.0))])}


def _ratio(v: dict, base: dict) -> tuple[float, float]:
    return v["mean_mm"] / max(base["mean_mm"], 1e-9), v["p95_mm"] / max(base["p95_mm"], 1e-9)


def selection_score(val: dict, base: dict) -> float:
    """Lower is better: the worse of the dressed mean / p95 ratios to biharmonic, plus twice
    whatever the realistic ratios exceed 1 (no worse than biharmonic there)."""
    d = _ratio(val["dressed"], base["dressed"])
    score = max(d)
    if "realistic" in val:
        score += 2.0 * max(0.0, max(_ratio(val["realistic"], base["realistic"])) - 1.0)
    return score


def _huber(pred: np.ndarray, y: np.ndarray, beta: float = 0.1) -> float:
    """Mean Huber loss of ``fit_mlp`` (smooth L1, ``beta``) over all rows."""
    e = np.abs(pred - y)
    return round(float(np.where(e < beta, 0.5 * e ** 2 / beta, e - 0.5 * beta).mean()), 6)


def train_residual_cuts(out: str | Path, n_dressed: int = 90, n_realistic: int = 20, n_val: int = 10,
                        n_val_realistic: int = 4, sets: int = 3, steps: int = 1000, hidden=(32, 32),
                        lr: float = 1e-3, every: int = 50, realistic_weight: int = 3, ensemble: int = 1,
                        cache: str | Path = "build/learned/residual_cuts", seed: int = 0, threads: int = 1,
                        scan_triangles: int = 60_000, sweeps: int = 4, feature_set: str = "v2",
                        realistic_first: int = 1000, extra_sets: int = 0, tail: float = 0.0, tail_q: float = 0.9,
                        stream=None, subtemplate=None) -> dict:
    """The third-pass recipe (``residual_cuts`` data of dressed development seeds 0..n_dressed-1
    and realistic seeds from ``realistic_first``; the last ``n_val`` / ``n_val_realistic`` of
    each validate): fit, guard, the global scale (0.5-1.25) with the best
    :func:`selection_score` on validation; writes ``out`` and ``out``.log.json. ``extra_sets``:
    that many more cut sets of each training subject (``build_cut_dataset`` stream 1).
    ``tail`` > 0: the loss adds that times :func:`tail_loss` above the ``tail_q`` quantile;
    ``feature_set``: "v2" (third pass) or "v3" (sixth pass: the hole's inradius too)."""
    import torch

    from ..core.body import load_body_model
    from ..core.registration.subtemplate import build_subtemplate
    from .residual_cuts import build_cut_dataset

    stream = stream or sys.stderr
    torch.set_num_threads(int(threads))
    t0 = time.perf_counter()
    st = subtemplate or build_subtemplate(load_body_model("anny"))
    body = st.body
    subjects = [("dressed", s) for s in range(n_dressed)] + \
               [("realistic", s) for s in range(realistic_first, realistic_first + n_realistic)]
    data = build_cut_dataset(subjects, cache, sets, scan_triangles, lambda m: stream.write(m + "\n"), body, st)
    t_data = time.perf_counter() - t0
    names, features = rf.FEATURE_SETS[feature_set]
    settings = CompletionSettings()
    is_val = [(d["family"] == "dressed" and d["seed"] >= n_dressed - n_val) or
              (d["family"] == "realistic" and d["seed"] >= realistic_first + n_realistic - n_val_realistic)
              for d in data]
    if extra_sets:  # more holes of the training subjects (the holes, not the vertices, are the sample size)
        more = build_cut_dataset([(d["family"], d["seed"]) for d, v in zip(data, is_val) if not v], cache, extra_sets,
                                 scan_triangles, lambda m: stream.write(m + "\n"), body, st, stream=1)
        data, is_val = data + more, is_val + [False] * len(more)
        t_data = time.perf_counter() - t0
    cases = [(v, cut_case(st, d, k, settings, features)) for d, v in zip(data, is_val) for k in range(len(d["test"]))]
    train = [c for v, c in cases if not v]
    train += [c for c in train if c["family"] == "realistic"] * (int(realistic_weight) - 1)
    val = {fam: [c for v, c in cases if v and c["family"] == fam] for fam in ("dressed", "realistic")}
    val = {k: v for k, v in val.items() if v}
    x, y = rows_of(train)
    t_rows = time.perf_counter() - t0 - t_data
    adj = st.adjacency
    base = {k: case_errors(v, adj) for k, v in val.items()}
    stream.write(f"{len(y)} training rows from {len(train)} cut sets ({t_rows:.0f} s); validation biharmonic {base}\n")
    ranges = guard_ranges(x, y)

    def validate(params, scale=1.0):
        p = {**params, **ranges}
        return {k: case_errors(v, adj, lambda f: scale * rf.guarded_correction(p, f), sweeps) for k, v in val.items()}

    def flat(params):
        v = validate(params)
        return {"mean_mm": round(selection_score(v, base), 4), "p95_mm": 0.0,
                **{f"{k}_{m}": e[m] for k, e in v.items() for m in ("mean_mm", "p95_mm")}}

    members, log = [], []
    for m in range(int(ensemble)):  # MLPs from seeds seed, seed + 1, ...: their mean (one MLP)
        p, lg = fit_mlp(x, y, hidden, steps, lr=lr, seed=seed + m, stream=stream, validate=flat, every=every,
                        tail=tail, tail_q=tail_q)
        members.append(p)
        log += [{"member": m, **e} for e in lg]
    params = {**(members[0] if len(members) == 1 else merge_ensemble(members)), **ranges}
    huber = {"initial": _huber(np.zeros_like(y), y), "final": _huber(rf.mlp_forward(params, x.astype(np.float64)), y)}
    scales = (0.5, 0.75, 1.0, 1.25)
    by_scale = {sc: validate(params, sc) for sc in scales}
    scale = min(scales, key=lambda sc: selection_score(by_scale[sc], base))
    t_fit = time.perf_counter() - t0 - t_data - t_rows
    meta = {"kind": "completion-residual", "fill_name": "learned residual", "recipe": "cuts", "feature_set": feature_set,
            "features": list(names), "hidden": list(hidden), "steps": steps, "lr": lr, "ensemble": ensemble,
            "realistic_weight": realistic_weight, "scale": scale, "tail": tail, "tail_q": tail_q,
            "family": f"dressed development seeds 0..{n_dressed - 1} + realistic seeds "
                      f"{realistic_first}..{realistic_first + n_realistic - 1}",
            "validation_subjects": {"dressed": n_val, "realistic": n_val_realistic}, "sets_per_subject": sets,
            "extra_sets_per_training_subject": extra_sets,
            "train_rows": int(len(y)), "train_huber": huber, "smooth_sweeps": sweeps,
            "settings": dataclasses.asdict(settings), "guard_width": rf.GUARD_WIDTH, "validation": {"biharmonic": base, "residual": by_scale[scale],
                                                          "by_scale": {str(k): v for k, v in by_scale.items()}},
            "seconds": {"data": round(t_data, 1), "rows": round(t_rows, 1), "fit": round(t_fit, 1)}}
    rf.write_residual_weights(out, params, meta)
    Path(str(out) + ".log.json").write_text(json.dumps({"meta": meta, "log": log}, indent=1))
    return {"out": str(out), **meta}
