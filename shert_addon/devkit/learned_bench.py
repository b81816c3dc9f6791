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

from ..core.registration.completion import ClassicalCompleter, CompletionSettings
from .learned_train import BENCH_SEED0


def _subject_cached(body, st, seed: int, scan_triangles: int, cache: Path):
    """``completion_data.subject_sample`` of ``seed``, cached as vertex arrays in ``cache``."""
    from ..core.registration.completion import CompletionInput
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
    from ..core.registration.subtemplate import build_subtemplate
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


QUANTITIES = ("mean_mm", "normal_deg", "distorted_pct")
REFINE_CONDITIONS = (("noise 0.3%", "noise", 0.003, None), ("noise 0.7%", "noise", 0.007, None),
                     ("low-res 3k", "lowres", None, 3000))


def refinement_errors(case, positions_by_method: dict, smooth_iterations: int) -> dict:
    """Per method: mean distance (mm) from the result's vertices to the clean ground truth
    and mean normal error (degrees, vertex normal vs the ground truth's face normal at the
    closest point), over the vertices whose smoothed surface has a ground truth within 5 cm
    along its normal (the training region; the same vertices for every method); and the
    share of distorted faces (shards against the posed template, %, over the whole mesh)."""
    from ..core.learned.refine_maps import displacement_to, smoothed_surface
    from ..core.mesh_ops import face_normals, vertex_normals
    from ..core.metrics.measures import ClosestPointIndex, distortion_fraction

    s, n = smoothed_surface(case.context, case.positions, smooth_iterations)
    _, mask = displacement_to(case.gt_target, s, n)
    index = ClosestPointIndex(case.gt_vertices, case.gt_faces)
    gt_normals = face_normals(case.gt_vertices, case.gt_faces)
    out = {}
    for name, p in positions_by_method.items():
        d, _, f = index.query(p[mask])
        vn = vertex_normals(p, case.context.faces)[mask]
        ang = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", vn, gt_normals[f])), 0.0, 1.0)))
        out[name] = {"mean_mm": float(1000 * d.mean()), "normal_deg": float(ang.mean()),
                     "distorted_pct": 100 * distortion_fraction(case.context.template, p, case.context.faces)}
    return out


def _case_cached(body, st, seed: int, condition: str, sigma, triangles, scan_triangles: int, cache: Path,
                 family: str = "mixed", allow_heldout: bool = True):
    """``refinement_data.make_case``, cached as arrays in ``cache`` (the registration is the slow part)."""
    from ..core.learned.refine_maps import make_context
    from ..core.inputs.scan import ScanData
    from .refinement_data import RefinementCase, make_case

    tag = f"{condition}{sigma if sigma is not None else triangles}"
    prefix = "case" if family == "mixed" else f"{family}_case"
    path = cache / f"{prefix}{seed}_{tag}_t{scan_triangles}.npz"
    if path.is_file():
        z = np.load(path)
        colors = z["colors"] if z["colors"].size else None
        target = ScanData.from_arrays({"vertices": z["scan_vertices"], "faces": z["scan_faces"]}, orient=False).target
        return RefinementCase(z["positions"], make_context(st, z["template"]), target, colors, z["gt_vertices"],
                              z["gt_faces"], json.loads(str(z["info"])))
    case = make_case(body, st, seed, condition, scan_triangles, sigma, triangles, family, allow_heldout)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, positions=case.positions, template=case.context.template,
             scan_vertices=case.target.vertices, scan_faces=case.target.faces,
             colors=np.zeros(0) if case.colors is None else case.colors, gt_vertices=case.gt_vertices,
             gt_faces=case.gt_faces, info=np.asarray(json.dumps(case.info)))
    tmp.replace(path)
    return case


def refinement_bench(weights: str | Path | None = None, n_subjects: int = 8, json_path=None, plot=None,
                     scan_triangles: int = 30_000, iterations=(1, 2), strong_smoothing: int = 120,
                     cache: str | Path = "build/learned/bench_refinement", cases_only: bool = False,
                     family: str = "mixed", residual_weights: str | Path | None = None) -> dict:
    """Held-out refinement benchmark: subjects ``BENCH_SEED0 + i`` (both families), each scanned
    with dense depth noise of 0.3 % and 0.7 % of the body height and at about 3k triangles
    (``refinement_data.make_case``), registered with their true parameters. Compared: the
    registration as is ("none"), Laplacian smoothing as the refiner's input ("smoothed", the
    network's smoothing) and stronger ("smoothed xK"), the refiner with 1 and 2 passes, and
    one pass through the shard repair that ``refine_result`` applies ("refined x1 + repair":
    what ``register --refine 1`` gives).
    Also the CPU time of one refine call (the renders included). The registered cases are
    cached in ``cache`` (``cases_only``: just fill it, e.g. while training).
    ``family`` "dressed": the dressed family's held-out subjects (seeds from 100000: held-out
    subjects and garments) instead. When the residual refiner's weights exist
    (``residual_weights``, default the shipped ``refinement_residual.npz``; issue 24 fifth
    pass): "residual x1" and "residual x1 + repair" too, and ``residual_choice``."""
    from ..core.body import load_body_model
    from ..core.learned.refine_maps import smoothed_surface
    from ..core.learned.refinement_net import LearnedRefiner
    from ..core.registration.subtemplate import build_subtemplate
    from ..core.learned.residual_refine import ResidualRefiner
    from ..services.learned import REFINE_RESIDUAL_NAME, REFINE_WEIGHTS_NAME, default_weights
    from .dressed import SPLIT_SEEDS

    seed0 = SPLIT_SEEDS["heldout"][0] if family == "dressed" else BENCH_SEED0
    residual_weights = Path(residual_weights) if residual_weights else default_weights(REFINE_RESIDUAL_NAME)
    residual = ResidualRefiner(residual_weights) if residual_weights.is_file() else None
    body = load_body_model("anny")
    st = build_subtemplate(body)
    weights = Path(weights) if weights else default_weights(REFINE_WEIGHTS_NAME)
    cache = Path(cache)
    if cases_only:
        for i in range(n_subjects):
            for _, condition, sigma, triangles in REFINE_CONDITIONS:
                _case_cached(body, st, seed0 + i, condition, sigma, triangles, scan_triangles, cache, family)
        return {"cached": str(cache), "subjects": n_subjects}
    refiner = LearnedRefiner(weights)
    smooth = int(refiner.config["smooth_iterations"])
    from ..core.registration.pipeline import refined_without_shards
    from .evidence import choose_refinement

    names = ["none", "smoothed", f"smoothed x{strong_smoothing}"] + [f"refined x{k}" for k in iterations]
    names += [f"refined x{iterations[0]} + repair"] + (["residual x1", "residual x1 + repair"] if residual else [])
    unet_repaired = f"refined x{iterations[0]} + repair"
    rows, times = [], {k: [] for k in iterations}
    t0 = time.perf_counter()
    for i in range(n_subjects):
        seed = seed0 + i
        for label, condition, sigma, triangles in REFINE_CONDITIONS:
            case = _case_cached(body, st, seed, condition, sigma, triangles, scan_triangles, cache, family)
            colors = None if case.colors is None else case.colors[:, :3]
            methods = {"none": case.positions,
                       "smoothed": smoothed_surface(case.context, case.positions, smooth)[0],
                       f"smoothed x{strong_smoothing}": smoothed_surface(case.context, case.positions,
                                                                          strong_smoothing)[0]}
            for k in iterations:
                t = time.perf_counter()
                methods[f"refined x{k}"] = refiner.refine(case.positions, case.context, case.target, colors, k)
                times[k].append(time.perf_counter() - t)
            methods[unet_repaired] = refined_without_shards(st, case.context.template, case.positions,
                                                            methods[f"refined x{iterations[0]}"],
                                                            case.context.template_normals)[0]
            if residual:
                methods["residual x1"] = residual.refine(case.positions, case.context, case.target)
                methods["residual x1 + repair"] = refined_without_shards(
                    st, case.context.template, case.positions, methods["residual x1"], case.context.template_normals)[0]
            errs = refinement_errors(case, methods, smooth)
            rows.append({"seed": seed, "family": case.info["family"], "condition": label,
                         **{f"{m}_{q}": round(e[q], 3) for m, e in errs.items() for q in QUANTITIES}})
    summary = {}
    for label, *_ in REFINE_CONDITIONS + (("all",),):
        sel = [r for r in rows if label == "all" or r["condition"] == label]
        summary[label] = {m: {q: round(float(np.mean([r[f"{m}_{q}"] for r in sel])), 3)
                              for q in QUANTITIES} for m in names}
    allm = summary["all"]
    baselines = names[:3]
    best = min(baselines, key=lambda m: allm[m]["mean_mm"])
    best_ref = min([m for m in names[3:] if m.startswith("refined")], key=lambda m: allm[m]["mean_mm"])  # the U-Net
    gain = 1.0 - allm[best_ref]["mean_mm"] / allm[best]["mean_mm"]
    out = {"subjects": n_subjects, "family": family, "seeds": f"{seed0}..{seed0 + n_subjects - 1}",
           "cases": len(rows), "weights": str(weights),
           "weights_meta": {k: refiner.meta.get(k) for k in ("steps", "final", "data")},
           "smooth_iterations": smooth, "summary": summary, "best_baseline": best, "best_refined": best_ref,
           "refined_gain_vs_best_baseline": round(float(gain), 4),
           "normal_gain_vs_best_baseline": round(float(1.0 - allm[best_ref]["normal_deg"] /
                                                       min(allm[m]["normal_deg"] for m in baselines)), 4),
           "choice": choose_refinement(allm, unet_repaired, baselines),
           "residual_weights": str(residual_weights) if residual else None,
           "residual_meta": {k: residual.meta.get(k) for k in ("family", "scale", "smooth_sweeps", "base_smooth")}
           if residual else None,
           "residual_choice": choose_refinement(allm, "residual x1 + repair", baselines) if residual else None,
           "refine_call_s": {f"x{k}": {"median": round(float(np.median(v)), 3), "max": round(float(np.max(v)), 3)}
                             for k, v in times.items()},
           "seconds": round(time.perf_counter() - t0, 1), "per_case": rows}
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(out, indent=1))
    if plot:
        from .plots import bar_plot

        groups = [f"{label}: {q}" for label, *_ in REFINE_CONDITIONS for q in ("mm", "deg/10")]
        bars = {m: [v for label, *_ in REFINE_CONDITIONS
                    for v in (summary[label][m]["mean_mm"], summary[label][m]["normal_deg"] / 10)] for m in names}
        bar_plot(plot, groups, bars, f"refinement, {n_subjects} held-out subjects: distance to the clean surface "
                 "(mm) and normal error (degrees / 10)", "mm | deg/10", size=(1100, 440))
    return out
