"""Shard culling and repair on or off, on tight-family subjects with their true body
parameters: ``python -m shert_addon.devkit.shard_bench [--seeds 0 3] [--scan-triangles 150000]``.

Prints, per subject and setting, the hole fraction, Chamfer outside holes and overall (cm,
against the ground truth), the distortion (share of shard faces) and the registration time.
"""
from __future__ import annotations

import argparse
import json
import time

from ..core.metrics import measures as metrics
from ..core.body import load_body_model
from ..core.registration.pipeline import Registrar, RegistrationSettings
from ..core.registration.subtemplate import build_subtemplate
from ..core.registration.targets import MeshTarget
from .subjects import make_subject


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 3])
    ap.add_argument("--scan-triangles", type=int, default=150_000)
    args = ap.parse_args(argv)
    body = load_body_model("anny")
    st = build_subtemplate(body)
    rows = []
    for seed in args.seeds:
        subject = make_subject(body, seed=seed, scan_triangles=args.scan_triangles)
        target = MeshTarget(subject.scan.vertices, subject.scan.faces)
        for t_stretch in (3.0, None):
            settings = RegistrationSettings()
            settings.sns.t_stretch = t_stretch
            t = time.perf_counter()
            r = Registrar(st, settings).register(target, subject.params)
            seconds = time.perf_counter() - t
            m = metrics.registration_metrics(r.posed_vertices, st.faces, subject.gt_vertices, subject.gt_faces,
                                             r.hole_mask, n_points=30_000)
            row = {"seed": seed, "shards": "culled + repaired" if t_stretch else "off",
                   "hole_fraction": round(float(r.hole_fraction), 4),
                   "chamfer_cm_outside_holes": round(m["chamfer_cm_outside_holes"], 4),
                   "chamfer_cm": round(m["chamfer_cm"], 4),
                   "distortion": round(metrics.distortion_fraction(r.template_posed, r.posed_vertices, st.faces,
                                                                   st.face_edges), 5),
                   "register_s": round(seconds, 3)}
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


if __name__ == "__main__":
    main()
