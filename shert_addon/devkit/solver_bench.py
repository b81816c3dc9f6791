"""The fills' sparse SPD solvers side by side: ``python -m shert_addon.devkit.solver_bench
[--json out.json]``.

Registers and textures the demo subject (seed 0, 200k triangles, true parameters) once,
recording every system the hole completion, the shard repair and the seam-aware texture fill
hand to ``sparse_solve.solve_spd``; then solves each with QDLDL (LDL^T, AMD ordering) and with
SuperLU (the caller's fallback: symmetric ordering without pivoting for the bilaplacians,
COLAMD with pivoting for the texture's Laplacian), best of 3 each, and prints one JSON line
per system: caller, unknowns, nonzeros, seconds of each, and the largest difference of the
solutions relative to their size."""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def record_systems(seed: int = 0, scan_triangles: int = 200_000) -> list[dict]:
    """Every (caller, matrix, right-hand side, fallback) of one registration and texture."""
    from ..core.registration import completion
    from ..core.texture import fill as texture_fill
    from ..core.inputs.scan import ScanData
    from ..core.registration.sparse_solve import solve_spd
    from ..services.files import prepare_body
    from ..services.registration import register_scan
    from .subjects import make_subject

    body, st = prepare_body("anny")
    subject = make_subject(body, seed=seed, scan_triangles=scan_triangles)
    systems: list[dict] = []

    def recorder(caller):
        def solve(a, rhs, use_qdldl=True, symmetric_superlu=True):
            systems.append(dict(caller=caller, a=a.copy(), rhs=np.array(rhs), symmetric_superlu=symmetric_superlu))
            return solve_spd(a, rhs, use_qdldl, symmetric_superlu)
        return solve

    saved = completion.solve_spd, texture_fill.solve_spd
    completion.solve_spd, texture_fill.solve_spd = recorder("completion"), recorder("texture fill")
    try:
        scan = ScanData(subject.scan.vertices, subject.scan.faces, subject.scan.colors)
        register_scan(scan, st, subject.params, texture_resolution=1024)
    finally:
        completion.solve_spd, texture_fill.solve_spd = saved
    for i, s in enumerate(systems):  # the first completion call fills the holes, the later ones repair shards
        if s["caller"] == "completion" and i > 0:
            s["caller"] = "shard repair"
    return systems


def _best(fn, repeat: int = 3) -> tuple[float, np.ndarray]:
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def solver_bench(seed: int = 0) -> list[dict]:
    from ..core.registration.sparse_solve import solve_spd, solver_name

    if solver_name() != "qdldl":
        raise SystemExit("qdldl is not installed: pip install -r requirements.txt")
    rows = []
    for s in record_systems(seed):
        a, rhs, sym = s["a"], s["rhs"], s["symmetric_superlu"]
        q_s, xq = _best(lambda: solve_spd(a, rhs))
        lu_s, xl = _best(lambda: solve_spd(a, rhs, use_qdldl=False, symmetric_superlu=sym))
        rows.append({"caller": s["caller"], "unknowns": int(a.shape[0]), "nonzeros": int(a.nnz),
                     "columns": 1 if rhs.ndim == 1 else int(rhs.shape[1]), "qdldl_s": round(q_s, 4),
                     "superlu_s": round(lu_s, 4), "superlu_variant": "symmetric" if sym else "colamd",
                     "superlu_over_qdldl": round(lu_s / max(q_s, 1e-9), 2),
                     "max_rel_diff": float(np.abs(xq - xl).max() / max(np.abs(xl).max(), 1e-300))})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    rows = solver_bench(args.seed)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
