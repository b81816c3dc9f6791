"""The registration benchmark: ``python -m shert_addon bench`` (SNS and registration on a
large synthetic scan, and Blender's Shrinkwrap on the same pair)."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..core.body import load_body_model
from ..core.registration.pipeline import Registrar
from ..core.registration.subtemplate import build_subtemplate
from ..services.progress import console_progress
from ..services.memory import peak_rss_mb


def bench(json_path: str | Path | None = None, scan_triangles: int = 520_000, seed: int = 1,
          progress=console_progress) -> dict:
    """SNS and registration timings for the embedded sub-template against a large synthetic
    scan, plus Blender's Shrinkwrap on the same pair for comparison: three runs of each,
    interleaved, each building its own acceleration structure of the scan; the ratio is the
    best SNS over the best Shrinkwrap (and per run)."""
    from ..core.mesh_ops import vertex_normals
    from ..core.registration.sns import SNSTemplate, run_sns
    from ..core.registration.targets import MeshTarget
    from .subjects import make_subject

    t = time.perf_counter()
    body = load_body_model("anny")
    load_body_s = time.perf_counter() - t
    t = time.perf_counter()
    build_subtemplate(body, use_cache=False)
    subtemplate_build_s = time.perf_counter() - t
    build_subtemplate(body)  # make sure the cache exists
    t = time.perf_counter()
    st = build_subtemplate(body)
    subtemplate_cached_s = time.perf_counter() - t
    progress(0.0, f"building a {scan_triangles}-triangle synthetic scan")
    subject = make_subject(body, seed=seed, scan_triangles=scan_triangles)
    scan = subject.scan
    params = subject.params
    posed = st.pose(params.shape, params.pose)
    normals = vertex_normals(posed.vertices, st.faces)
    star = st.pose(params.shape, body.star_pose(params.shape)).vertices
    template = SNSTemplate(st.faces, star, vertex_normals(star, st.faces), adjacency=st.face_adjacency)
    progress(0.3, "timing SNS (BVH build + rays + both cullings + components) and Blender's Shrinkwrap, "
                  "interleaved")
    from ..blender.shrinkwrap import time_shrinkwrap

    sns_runs, shrink_runs, stages = [], [], []
    for _ in range(3):  # interleaved, each with a fresh scan structure (Embree BVH / Blender's BVH tree)
        t = time.perf_counter()
        target = MeshTarget(scan.vertices, scan.faces)
        sns = run_sns(target, posed.vertices, normals, template=template,
                      height=float(np.ptp(posed.rest_vertices[:, 2])))
        sns_runs.append(time.perf_counter() - t)
        stages.append({"bvh_build": target.build_time, **sns.timings})
        shrink_runs.append(time_shrinkwrap(posed.vertices, st.faces, scan.vertices, scan.faces))
    best = stages[int(np.argmin(sns_runs))]
    progress(0.7, "timing the whole registration (fresh registrar, no file I/O)")
    t = time.perf_counter()
    target = MeshTarget(scan.vertices, scan.faces)
    registration = Registrar(st).register(target, params)
    register_s = time.perf_counter() - t
    shrink_s = min(shrink_runs)
    out = {
        "sns_s": round(min(sns_runs), 4),
        "sns_runs_s": [round(x, 4) for x in sns_runs],
        "register_s": round(register_s, 4),
        "shrinkwrap_s": round(shrink_s, 4),
        "shrinkwrap_runs_s": [round(x, 4) for x in shrink_runs],
        "sns_over_shrinkwrap": round(min(sns_runs) / shrink_s, 3),  # best of 3 over best of 3
        "sns_over_shrinkwrap_runs": [round(a / b, 3) for a, b in zip(sns_runs, shrink_runs)],
        "sns_stages_s": {k: round(float(v), 4) for k, v in best.items()},
        "register_stages_s": {"bvh_build_s": round(target.build_time, 4),
                              **{k: round(float(v), 4) for k, v in registration.timings.items()}},
        "bvh_options": target.build_options,
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "template_vertices": int(st.n_vertices),
        "scan_faces": int(len(scan.faces)),
        "load_body_s": round(load_body_s, 4),
        "subtemplate_build_s": round(subtemplate_build_s, 4),
        "subtemplate_cached_s": round(subtemplate_cached_s, 4),
    }
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=1))
    return out
