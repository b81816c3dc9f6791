"""How closely a registration onto a subject's SDF grid agrees with one onto the same subject as
a mesh: ``python -m shert_addon.devkit.sdf_bench`` (figures in docs/benchmarks.md)."""
from __future__ import annotations

import numpy as np

from ..core.inputs import sdf
from ..core.body import load_body_model
from ..core.registration.pipeline import Registrar
from ..core.registration.subtemplate import build_subtemplate
from ..core.registration.targets import ImplicitTarget, MeshTarget
from .subjects import make_subject


def sdf_agreement(seed: int = 0, scan_triangles: int = 200_000, voxels=(0.006, 0.004)) -> list[dict]:
    """Per voxel size (m): mean, median and 95th percentile (mm) of the per-vertex distance
    between the two results (the demo's subject by default)."""
    body = load_body_model("anny")
    registrar = Registrar(build_subtemplate(body))
    s = make_subject(body, seed=seed, scan_triangles=scan_triangles)
    mesh = registrar.register(MeshTarget(s.scan.vertices, s.scan.faces), s.params)
    rows = []
    for voxel in voxels:
        grid = sdf.mesh_to_sdf(s.scan.vertices, s.scan.faces, voxel)
        implicit = registrar.register(ImplicitTarget(grid), s.params)
        d = 1000.0 * np.linalg.norm(mesh.posed_vertices - implicit.posed_vertices, axis=1)
        rows.append({"voxel_mm": 1000.0 * voxel, "mean_mm": float(d.mean()), "median_mm": float(np.median(d)),
                     "p95_mm": float(np.percentile(d, 95))})
    return rows


if __name__ == "__main__":
    for row in sdf_agreement():
        print(" ".join(f"{k} {v:.2f}" for k, v in row.items()))
