"""Vertex-level completion samples for the biharmonic-correction model (``core.learned.residual_fill``).

One sample per development subject of the dressed family (``completion_data.subject_sample``:
scan, SNS with the true parameters, large back / arm cuts on a share of the scans): what
the completer saw, at the sub-template's vertices: ``displacement`` (N,) metres, ``known``
(N,) bool, ``star_vertices`` / ``star_normals`` (N, 3) and the parts the registration took
from the template (``replace``). Cached per seed as ``<cache>/dressed_vertex<seed>_t<T>.npz``.
Held-out dressed seeds are refused (``completion_data._dressed``).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .completion_data import subject_sample

DATA_VERSION = 1


def _file(cache: Path, seed: int, scan_triangles: int) -> Path:
    return cache / f"dressed_vertex{seed}_t{scan_triangles}_v{DATA_VERSION}.npz"


def build_vertex_dataset(body, subtemplate, seeds, cache: str | Path, scan_triangles: int = 60_000,
                         progress=print) -> list[dict]:
    """One dict per seed (keys above, plus ``seed``), made once and cached in ``cache``."""
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    out, t0 = [], time.perf_counter()
    for seed in seeds:
        path = _file(cache, int(seed), scan_triangles)
        if not path.is_file():
            d = subject_sample(body, subtemplate, int(seed), scan_triangles, family="dressed").data
            tmp = path.with_name(path.stem + ".tmp.npz")
            np.savez_compressed(tmp, displacement=d.displacement.astype(np.float32), known=d.known,
                                star_vertices=d.star_vertices.astype(np.float32),
                                star_normals=d.star_normals.astype(np.float32),
                                replace=np.asarray(list(d.replace or ()), dtype=str))
            tmp.replace(path)
        z = np.load(path)
        out.append({"seed": int(seed), **{k: z[k] for k in z.files}})
        if progress:
            progress(f"subject {seed}: {out[-1]['known'].mean():.2f} known ({time.perf_counter() - t0:.0f} s)")
    return out


if __name__ == "__main__":  # python -m shert_addon.devkit.residual_data CACHE FIRST LAST
    import sys

    from ..core.body import load_body_model
    from ..core.registration.subtemplate import build_subtemplate

    body = load_body_model("anny")
    build_vertex_dataset(body, build_subtemplate(body), range(int(sys.argv[2]), int(sys.argv[3])), sys.argv[1])
