"""What a scan's Embree BVH costs, and which hits its rays get, on synthetic scans of several
sizes: ``python -m shert_addon.devkit.embree_bench [--sizes 10000 200000 536606 2000000]
[--json FILE] [--save-hits DIR] [--compare-hits DIR]``.

For each scan (seed 1): ``MeshTarget``'s build seconds (best of 3: the copy into Embree and
the commit) and the seconds of the SNS query (``cast_pair``: 2 rays per sub-template vertex,
posed by the subject's true parameters; best of 2); for reference embreex's ``TriangleMesh``
copy and Embree's commit timed apart.  ``--save-hits`` writes each scan and every ray's hit
(face and distance); ``--compare-hits`` reads such a folder (written by another version of
the code, e.g. ``git archive`` of an older commit with this file copied in), casts on the
scans saved there (so both versions see the same triangles) and says how many rays hit the
same face at the same distance.  Uses only ``MeshTarget(V, F)``,
``build_time``, ``build_options`` and ``cast_pair``, so any version of the package runs it."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ..core.body import load_body_model
from ..core.mesh_ops import vertex_normals
from ..core.registration.sns import SNSSettings
from ..core.registration.subtemplate import build_subtemplate
from ..core.registration.targets import MeshTarget


def _time_query(target, points, normals, query_range, repeat=2):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = target.cast_pair(points, normals, query_range)
        best = min(best, time.perf_counter() - t)
    return best, out


def _embreex_parts(vertices: np.ndarray, faces: np.ndarray) -> tuple[float, float]:
    """(seconds of embreex's TriangleMesh copy, seconds of Embree's commit) for one scene."""
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    scene = rtcs.EmbreeScene()
    t0 = time.perf_counter()
    TriangleMesh(scene, vertices.astype(np.float32), faces.astype(np.int32))
    t1 = time.perf_counter()
    scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32), dists=np.zeros(1, np.float32))
    return t1 - t0, time.perf_counter() - t1


def _compare(face: np.ndarray, t: np.ndarray, ref: dict) -> dict:
    same_face = face == ref["face"]
    both = same_face & (face >= 0)
    return {"same_face": round(float(same_face.mean()), 6),
            "same_face_and_t": bool(same_face.all() and np.array_equal(t[both], ref["t"][both])),
            "max_t_difference": float(np.abs(t[both] - ref["t"][both]).max(initial=0.0))}


def embree_bench(sizes=(10_000, 200_000, 536_606, 2_000_000), seed: int = 1, save_hits: str | None = None,
                 compare_hits: str | None = None) -> list[dict]:
    from .subjects import make_subject, random_params

    body = load_body_model("anny")
    st = build_subtemplate(body)
    rows = []
    for size in sizes:
        ref = None
        if compare_hits:  # the saved scan (of the subject of these parameters)
            params = random_params(body, seed)
            with np.load(Path(compare_hits) / f"hits_{size}.npz") as z:
                ref = {k: z[k] for k in z.files}
            V, F = ref["vertices"], ref["faces"]
        else:
            subject = make_subject(body, seed=seed, scan_triangles=size)
            params, V, F = subject.params, subject.scan.vertices, subject.scan.faces
            del subject
        posed = st.pose(params.shape, params.pose)
        normals = vertex_normals(posed.vertices, st.faces)
        qr = SNSSettings().range_for(posed.vertices, float(np.ptp(posed.rest_vertices[:, 2])))
        builds = []
        for _ in range(3):
            target = MeshTarget(V, F)
            builds.append(target.build_time)
        copy_s, commit_s = _embreex_parts(V, F)
        q_s, (tt, face, _) = _time_query(target, posed.vertices, normals, qr)
        row = {"scan_faces": int(len(F)), "rays": int(2 * len(normals)), "build_s": round(min(builds), 4),
               "query_s": round(q_s, 4), "build_plus_query_s": round(min(builds) + q_s, 4),
               "embreex_copy_s": round(copy_s, 4), "embree_commit_s": round(commit_s, 4),
               "build_options": target.build_options}
        if ref is not None:
            row.update(_compare(face, tt, ref))
        if save_hits:
            Path(save_hits).mkdir(parents=True, exist_ok=True)
            np.savez_compressed(Path(save_hits) / f"hits_{size}.npz", vertices=V, faces=F, face=face, t=tt)
        rows.append(row)
        print(json.dumps(row), flush=True)
        del target
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 200_000, 536_606, 2_000_000])
    ap.add_argument("--json")
    ap.add_argument("--save-hits", metavar="DIR")
    ap.add_argument("--compare-hits", metavar="DIR")
    a = ap.parse_args(argv)
    rows = embree_bench(a.sizes, save_hits=a.save_hits, compare_hits=a.compare_hits)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
