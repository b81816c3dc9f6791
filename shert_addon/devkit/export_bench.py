"""Export presets at full resolution: ``python -m shert_addon.devkit.export_bench``.

An anny result (the body's own posed sub-template standing in for a registration, 194,075
vertices, 1024 texture, its four phenotype shape keys) is written with each preset and
re-imported with Blender's importers; prints time, size and how far the re-imported posed
surface lies from Blender's."""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from ..core.registration.pipeline import RegistrationResult
from ..services import bodies, scene
from ..services.registration import Registered
from .subjects import random_params


def _result(seed: int = 3):
    body = bodies.get_body("anny")
    st = bodies.get_subtemplate(body)
    params = random_params(body, seed=seed, pose_scale=0.4)
    rig = scene.posed_body_rig("anny", "", params)
    rest, posed = st.rest_vertices(params.shape), st.pose(params.shape, params.pose).vertices
    none = np.zeros(st.n_vertices, bool)
    result = RegistrationResult(st, params, posed, rest, posed, np.zeros(st.n_vertices), none, none, 0.0, {})
    image = np.random.default_rng(seed).uniform(size=(1024, 1024, 3)).astype(np.float32)
    obj = scene.make_result_object(Registered(result, image, "vertex_colors"), rig, "bench",
                                   texture=scene.TextureOptions(1024))
    return rig, obj


def bench_export() -> list[dict]:
    from scipy.spatial import cKDTree

    from ..blender.export_presets import PRESETS
    from ..blender.io import import_objects, reset_scene
    from ..blender.result import remove_objects
    from ..blender.mesh import mesh_arrays

    reset_scene()
    rig, obj = _result()
    posed = mesh_arrays(obj, world=True, evaluated=True)["vertices"]
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for name in (None, *PRESETS):
            suffix = ".glb" if name is None else PRESETS[name].suffix
            path = Path(d) / f"{name or 'default'}{suffix}"
            t = time.perf_counter()
            scene.export_result(obj, path, name)
            t_export = time.perf_counter() - t
            t = time.perf_counter()
            new = import_objects(path)
            t_import = time.perf_counter() - t
            mesh_obj = next(o for o in new if o.type == "MESH")
            dist = cKDTree(posed).query(mesh_arrays(mesh_obj, world=True, evaluated=True)["vertices"])[0]
            rows.append(dict(preset=name or "(none: .glb)", export_s=round(t_export, 2), import_s=round(t_import, 2),
                             size_mb=round(path.stat().st_size / 1e6, 1), median_mm=round(1000 * np.median(dist), 3),
                             max_mm=round(1000 * dist.max(), 2)))
            remove_objects(new)
    for row in rows:
        print(" | ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    return rows


if __name__ == "__main__":
    bench_export()
