"""Embree build options against ray-query cost on synthetic scans of several sizes:
``python -m shert_addon.devkit.embree_bench [--sizes 10000 200000 536606 2000000]``.

For each scan: build seconds (shared buffers + commit; and embreex's own TriangleMesh copy
for reference) and seconds for the SNS query (2 rays per sub-template vertex, posed by the
subject's true parameters), with the fraction of hits identical to the default build
(medium quality, robust).  ``near_template``: the fraction of scan triangles whose centroid
lies in a voxel (edge = query range) next to one the posed sub-template occupies, i.e. what
culling the scan to the rays' reach before the build would keep (and the seconds it costs)."""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ..core.body import load_body_model
from ..core.mesh_ops import vertex_normals
from ..core.registration.sns import SNSSettings
from ..core.registration.subtemplate import build_subtemplate
from ..core.registration.targets import MeshTarget

CONFIGS = [("medium", True, False), ("low", True, False), ("high", True, False), ("medium", False, False),
           ("low", False, False), ("medium", True, True), ("low", True, True)]


def near_template_fraction(template_vertices, scan_vertices, scan_faces, cell: float) -> tuple[float, float]:
    """(fraction of scan triangles within about one ``cell`` of the template, seconds)."""
    from scipy.ndimage import binary_dilation

    t = time.perf_counter()
    lo = template_vertices.min(0) - 2 * cell
    dims = np.ceil((template_vertices.max(0) + 2 * cell - lo) / cell).astype(int) + 1
    occ = np.zeros(dims, bool)
    occ[tuple(((template_vertices - lo) / cell).astype(int).T)] = True
    occ = binary_dilation(occ)
    ic = np.floor((scan_vertices[scan_faces].mean(1) - lo) / cell).astype(int)
    inside = np.all((ic >= 0) & (ic < dims), 1)
    keep = np.zeros(len(ic), bool)
    keep[inside] = occ[tuple(ic[inside].T)]
    return float(keep.mean()), time.perf_counter() - t


def _time_query(target, points, normals, query_range, repeat=2):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = target.cast_pair(points, normals, query_range)
        best = min(best, time.perf_counter() - t)
    return best, out


def embree_bench(sizes=(10_000, 200_000, 536_606, 2_000_000), seed: int = 1) -> list[dict]:
    from .subjects import make_subject

    body = load_body_model("anny")
    st = build_subtemplate(body)
    rows = []
    for size in sizes:
        subject = make_subject(body, seed=seed, scan_triangles=size)
        V, F = subject.scan.vertices, subject.scan.faces
        posed = st.pose(subject.params.shape, subject.params.pose)
        normals = vertex_normals(posed.vertices, st.faces)
        qr = SNSSettings().range_for(posed.vertices, float(np.ptp(posed.rest_vertices[:, 2])))
        near, near_s = near_template_fraction(posed.vertices, V, F, qr)
        ref = None
        t = time.perf_counter()
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh
        scene = rtcs.EmbreeScene()
        TriangleMesh(scene, V.astype(np.float32), F.astype(np.int32))
        scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32), dists=np.zeros(1, np.float32))
        embreex_s = time.perf_counter() - t
        for quality, robust, compact in CONFIGS:
            builds = []
            for _ in range(2):
                target = MeshTarget(V, F, quality=quality, robust=robust, compact=compact)
                builds.append(target.build_time)
            q_s, (tt, face, _) = _time_query(target, posed.vertices, normals, qr)
            if ref is None:
                ref = (tt, face)
            rows.append({"scan_faces": int(len(F)), "quality": quality, "robust": robust, "compact": compact,
                         "build_s": round(min(builds), 4), "query_s": round(q_s, 4),
                         "build_plus_query_s": round(min(builds) + q_s, 4),
                         "same_hits": round(float((face == ref[1]).mean()), 6),
                         "embreex_trianglemesh_build_s": round(embreex_s, 4), "rays": int(2 * len(normals)),
                         "shared_buffers": target.build_options["shared_buffers"],
                         "near_template": round(near, 4), "near_template_s": round(near_s, 3)})
            print(json.dumps(rows[-1]), flush=True)
        del subject, target
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 200_000, 536_606, 2_000_000])
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    rows = embree_bench(a.sizes)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
