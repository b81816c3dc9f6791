"""``train refinement-residual``: the learned correction on top of smoothing
(``core.learned.residual_refine``, issue 24 fifth pass), trained on the dressed family.

Data: dressed development subjects (seeds 0..n-1; a held-out seed or garment is refused:
``refinement_data.dressed_subject``), each degraded twice as the refinement benchmark does
(``refinement_data.make_case``: dense depth noise of 0.2-0.8 % of the body height, and a
2k-6k-triangle scan), registered with the true parameters; optionally (from Python, no CLI
flag) tight / realistic subjects (``mixed`` seeds, outside the benchmark's ``BENCH_SEED0..``). Cached per case in
``cache`` (the registration is the slow part: about a minute each on the shared CPU).

Target: the clean surface's signed distance along the base smoothing's normals
(``refine_maps.displacement_to``, within ``QUERY_RANGE``), units ``REFINE_SCALE``. An MLP
(``residual_train.fit_mlp``: Huber loss, AdamW, torch CPU) fits it on ``rows`` random
vertices per case; the guard takes each feature's training range; then the scale and the
smoothing sweeps are chosen on the validation cases by the benchmark's own figures after
the shard repair (``pipeline.refined_without_shards``): the worse of the distance and
normal ratios to the best smoothing.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from ..core.learned import residual_fill as rf
from ..core.learned import residual_refine as rr
from ..core.learned.refine_maps import REFINE_SCALE, displacement_to, smoothed_surface
from .learned_train import BENCH_SEED0


def training_cases(body, st, dressed, mixed, cache: Path, scan_triangles: int, stream) -> list:
    """The registered cases (``refinement_data.RefinementCase``) of dressed development seeds
    ``dressed`` and mixed-family seeds ``mixed``, noise and lowres each."""
    from .dressed import split_of
    from .learned_bench import _case_cached

    out, t0 = [], time.perf_counter()
    for family, seeds in (("dressed", dressed), ("mixed", mixed)):
        for seed in seeds:
            if family == "dressed" and split_of(int(seed)) != "dev":
                raise ValueError(f"dressed seed {seed} is held out: never train on it")
            if family == "mixed" and int(seed) >= BENCH_SEED0:
                raise ValueError(f"seed {seed} is a benchmark subject (from {BENCH_SEED0}): never train on it")
            for condition in ("noise", "lowres"):
                out.append(_case_cached(body, st, int(seed), condition, None, None, scan_triangles, cache,
                                        family, allow_heldout=False))
                stream.write(f"{family} {seed} {condition}: {time.perf_counter() - t0:.0f} s\n")
    return out


def case_rows(case, base_smooth: int, rows: int, rng) -> dict:
    """Features of every vertex, the base surface, its normals and the target of one case;
    ``idx``: ``rows`` random vertices with a ground truth (the training rows)."""
    f, s, n = rr.refine_features(case.context, case.positions, case.target, base_smooth)
    z, ok = displacement_to(case.gt_target, s, n, rr.QUERY_RANGE)
    idx = rng.choice(np.flatnonzero(ok), min(rows, int(ok.sum())), replace=False)
    return {"case": case, "x": f, "s": s, "n": n, "y": (z / REFINE_SCALE).astype(np.float32), "idx": idx}


def refined(st, c: dict, refiner) -> np.ndarray:
    """The refiner's output on a prepared case ``c``, through the shard repair (as ``refine_result``)."""
    from ..core.registration.pipeline import refined_without_shards

    case = c["case"]
    p = c["s"] + refiner.correction(c["x"], st.adjacency)[:, None] * c["n"]
    return refined_without_shards(st, case.context.template, case.positions, p, case.context.template_normals)[0]


def evaluate(st, cases: list, refiner) -> dict:
    """Mean over ``cases`` of the benchmark's figures (``learned_bench.refinement_errors``):
    smoothing 40 / 120 and the repaired refinement; ``score``: the worse of its distance and
    normal ratios to the best smoothing of each (below 1: better than smoothing on both)."""
    from .learned_bench import QUANTITIES, refinement_errors

    acc = []
    for c in cases:
        case = c["case"]
        methods = {"smoothed": smoothed_surface(case.context, case.positions, 40)[0],
                   "smoothed x120": smoothed_surface(case.context, case.positions, 120)[0],
                   "refined": refined(st, c, refiner)}
        acc.append(refinement_errors(case, methods, 40))
    out = {m: {q: round(float(np.mean([a[m][q] for a in acc])), 4) for q in QUANTITIES} for m in acc[0]}
    base = [m for m in out if m != "refined"]
    rd = out["refined"]["mean_mm"] / min(out[m]["mean_mm"] for m in base)
    rn = out["refined"]["normal_deg"] / min(out[m]["normal_deg"] for m in base)
    out.update(ratio_distance=round(rd, 4), ratio_normals=round(rn, 4), score=round(max(rd, rn), 4))
    return out


def train_refine_residual(out: str | Path, n_dressed: int = 12, n_val: int = 2, mixed=(), rows: int = 20_000,
                          steps: int = 1500, hidden=(32, 32), lr: float = 2e-3, base_smooth: int = 300,
                          scales=(0.5,), sweeps=(16,), cache: str | Path = "build/learned/refine_residual_cases",
                          scan_triangles: int = 30_000, seed: int = 0, threads: int = 1, stream=None) -> dict:
    """The recipe of the module docstring: dressed seeds 0..n_dressed-1 (the last ``n_val``
    validate) plus ``mixed`` seeds (training only); writes ``out`` (.npz) and ``out``.log.json."""
    if Path(out).suffix != ".npz":  # np.savez would add it, and the refiner is chosen by the suffix
        raise ValueError(f"{out}: the refinement-residual weights are an .npz file; name it so")
    import torch

    from ..core.body import load_body_model
    from ..core.registration.subtemplate import build_subtemplate
    from .residual_train import fit_mlp, guard_ranges

    stream = stream or sys.stderr
    torch.set_num_threads(int(threads))
    t0 = time.perf_counter()
    body = load_body_model("anny")
    st = build_subtemplate(body)
    cases = training_cases(body, st, range(n_dressed), mixed, Path(cache), scan_triangles, stream)
    t_data = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    prepared = [case_rows(c, base_smooth, rows, rng) for c in cases]
    is_val = [c.info["family"] == "dressed" and c.info["seed"] >= n_dressed - n_val for c in cases]
    train = [p for p, v in zip(prepared, is_val) if not v]
    val = [p for p, v in zip(prepared, is_val) if v]
    x = np.concatenate([p["x"][p["idx"]] for p in train]).astype(np.float64)
    y = np.concatenate([p["y"][p["idx"]] for p in train]).astype(np.float64)
    t_rows = time.perf_counter() - t0 - t_data
    stream.write(f"{len(y)} rows from {len(train)} cases, {len(val)} validation cases ({t_rows:.0f} s)\n")
    params, log = fit_mlp(x, y, hidden, steps, lr=lr, seed=seed, stream=stream, every=max(steps // 4, 1))
    params = {**params, **guard_ranges(x, y)}
    meta = {"kind": rr.KIND, "features": list(rr.FEATURES), "hidden": list(hidden), "steps": steps, "lr": lr,
            "rows_per_case": rows, "train_rows": int(len(y)), "base_smooth": base_smooth,
            "family": f"dressed development seeds 0..{n_dressed - 1} (noise + lowres)"
                      + (f" + mixed seeds {list(mixed)}" if len(mixed) else ""),
            "validation_seeds": list(range(n_dressed - n_val, n_dressed)), "guard_width": rf.GUARD_WIDTH}
    tmp = Path(str(out) + ".tmp.npz")
    grid = {}
    for sw in sweeps:
        for sc in scales:
            rf.write_residual_weights(tmp, params, {**meta, "scale": sc, "smooth_sweeps": sw})
            grid[f"scale {sc}, sweeps {sw}"] = v = evaluate(st, val, rr.ResidualRefiner(tmp))
            stream.write(f"validation scale {sc} sweeps {sw}: {json.dumps(v)}\n")
    tmp.unlink(missing_ok=True)
    best = min(grid, key=lambda k: grid[k]["score"])
    sc, sw = (float(best.split(",")[0].split()[1]), int(best.split()[-1]))
    meta.update(scale=sc, smooth_sweeps=sw, validation={"chosen": best, "grid": grid},
                seconds={"data": round(t_data, 1), "rows": round(t_rows, 1),
                         "fit_and_select": round(time.perf_counter() - t0 - t_data - t_rows, 1)})
    rf.write_residual_weights(out, params, meta)
    Path(str(out) + ".log.json").write_text(json.dumps({"meta": meta, "log": log}, indent=1))
    return {"out": str(out), **meta}
