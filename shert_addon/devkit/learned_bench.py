"""``python -m shert_addon learned-bench``: the completion fills compared on held-out subjects.

Subjects with seeds ``BENCH_SEED0 + i`` (never trained on) are scanned and sampled with their
true parameters (``completion_data.subject_sample``: both families, a share with the back or
an arm side cut away). Subject i then also loses the SNS hole pattern of subject i + 1 (real
SNS masks, large ones included): the vertices known in i but hidden by that pattern are the
test region, and their sampled displacement the truth. Every fill sees the same input with
no dilation and no part replacement (they would change the test region): zero (the
template), harmonic, biharmonic and the learned completer. Errors in mm over all test
vertices (pooled), and for the large patterns alone (the donor's scan lost its back or an
arm side). Also CPU time per call.
"""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..core.completion import ClassicalCompleter, CompletionSettings
from .learned_train import BENCH_SEED0


def _subject_cached(body, st, seed: int, scan_triangles: int, cache: Path):
    """``completion_data.subject_sample`` of ``seed``, cached as vertex arrays in ``cache``."""
    from ..core.completion import CompletionInput
    from .completion_data import SubjectSample, subject_sample

    path = cache / f"subject{seed}_t{scan_triangles}.npz"
    if path.is_file():
        z = np.load(path)
        data = CompletionInput(st.faces, st.corner_uvs, z["star_vertices"].astype(np.float64),
                               z["star_normals"].astype(np.float64), z["displacement"].astype(np.float64),
                               z["known"], st.vertex_part, st.body.part_labels, st.laplacian, st.adjacency)
        return SubjectSample(data, seed, str(z["family"]), str(z["cut"]))
    s = subject_sample(body, st, seed, scan_triangles)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, star_vertices=s.data.star_vertices, star_normals=s.data.star_normals,
             displacement=s.data.displacement, known=s.data.known, family=np.asarray(s.family),
             cut=np.asarray(s.cut))
    tmp.replace(path)
    return s


def completion_bench(weights: str | Path | None = None, n_subjects: int = 24, json_path=None, plot=None,
                     scan_triangles: int = 60_000, cache: str | Path = "build/learned/bench_subjects",
                     classical_only: bool = False) -> dict:
    """Run the benchmark (module docstring); subjects and the classical fills' results are
    cached in ``cache`` (``classical_only``: just fill that cache, e.g. while training)."""
    from ..core.body import load_body_model
    from ..core.learned.completion_net import LearnedCompleter
    from ..core.subtemplate import build_subtemplate
    from ..services.learned import default_weights

    body = load_body_model("anny")
    st = build_subtemplate(body)
    cache = Path(cache)
    weights = Path(weights) if weights else default_weights()
    plain = dict(dilate_rings=0, replace=())
    fills = {"zero": None,
             "harmonic": ClassicalCompleter(CompletionSettings("harmonic", **plain)),
             "biharmonic": ClassicalCompleter(CompletionSettings("biharmonic", **plain))}
    learned = None if classical_only else LearnedCompleter(weights, CompletionSettings("harmonic", **plain))
    t0 = time.perf_counter()
    samples = [_subject_cached(body, st, BENCH_SEED0 + i, scan_triangles, cache) for i in range(n_subjects)]
    data_s = time.perf_counter() - t0
    names = list(fills) + ([] if learned is None else ["learned"])
    errors = {k: [] for k in names}
    large = {k: [] for k in names}
    times = {k: [] for k in names}
    rows = []
    for i, s in enumerate(samples):
        donor = samples[(i + 1) % n_subjects]
        hidden = s.data.known & ~donor.data.known
        data = replace(s.data, known=s.data.known & ~hidden)
        truth = s.data.displacement[hidden]
        is_large = donor.cut != "none"
        row = {"seed": s.seed, "family": s.family, "donor_cut": donor.cut, "hidden_vertices": int(hidden.sum()),
               "hidden_share": round(float(hidden.mean()), 4)}
        path = cache / f"classical{s.seed}_donor{donor.seed}_t{scan_triangles}.npz"
        done = dict(np.load(path)) if path.is_file() else {}
        for name in names:
            if name in fills and f"err_{name}" in done:
                err, seconds = done[f"err_{name}"], float(done[f"s_{name}"])
            else:
                fill = fills.get(name, learned)
                t = time.perf_counter()
                d = np.zeros(len(data.displacement)) if fill is None else fill.complete(data)
                seconds = time.perf_counter() - t
                err = np.abs(d[hidden] - truth) * 1000.0
                if name in fills:
                    done[f"err_{name}"], done[f"s_{name}"] = err.astype(np.float32), np.asarray(seconds)
            times[name].append(seconds)
            errors[name].append(err)
            if is_large:
                large[name].append(err)
            row[f"{name}_mean_mm"] = round(float(err.mean()), 3)
        np.savez(path, **done)
        rows.append(row)
    if classical_only:
        return {"cached": str(cache), "subjects": n_subjects}

    def stats(chunks):
        e = np.concatenate(chunks) if chunks else np.zeros(1)
        return {"mean_mm": round(float(e.mean()), 3), "p95_mm": round(float(np.percentile(e, 95)), 3),
                "vertices": int(e.size)}

    summary = {name: {"all": stats(errors[name]), "large": stats(large[name]),
                      "median_call_s": round(float(np.median(times[name])), 3),
                      "first_call_s": round(float(times[name][0]), 3)} for name in names}
    best_classical = min(("harmonic", "biharmonic"), key=lambda k: summary[k]["all"]["mean_mm"])
    gain = 1.0 - summary["learned"]["all"]["mean_mm"] / summary[best_classical]["all"]["mean_mm"]
    out = {"subjects": n_subjects, "seeds": f"{BENCH_SEED0}..{BENCH_SEED0 + n_subjects - 1}",
           "large_patterns": sum(1 for r in rows if r["donor_cut"] != "none"),
           "weights": str(weights), "weights_meta": {k: learned.meta.get(k) for k in ("steps", "final", "data")},
           "dataset_seconds": round(data_s, 1), "fills": summary, "best_classical": best_classical,
           "learned_gain_vs_best_classical": round(float(gain), 4),
           "learned_becomes_default": bool(gain >= 0.15), "per_subject": rows}
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(out, indent=1))
    if plot:
        from .plots import bar_plot

        groups = ["all: mean", "all: p95", "large: mean", "large: p95"]
        bars = {name: [summary[name]["all"]["mean_mm"], summary[name]["all"]["p95_mm"],
                       summary[name]["large"]["mean_mm"], summary[name]["large"]["p95_mm"]] for name in names}
        bar_plot(plot, groups, bars, f"hidden-region displacement error, {n_subjects} held-out subjects", "mm")
    return out
