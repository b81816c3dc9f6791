"""SNS stage timings at production size on analytic spheres (no body model):
``python -m shert_addon.devkit.sns_bench``."""
from __future__ import annotations

import time

import numpy as np

from ..core.mesh_ops import vertex_normals
from ..core.registration.sns import SNSSettings, SNSTemplate, run_sns
from ..core.registration.targets import MeshTarget


def uv_sphere(n_rings: int, n_segments: int, radius: float = 1.0):
    """UV sphere with single pole vertices: vertices ((n_rings-1)*n_segments+2, 3),
    faces (2*n_segments*(n_rings-1), 3) CCW outward."""
    th = np.linspace(0, np.pi, n_rings + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_segments, endpoint=False)
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    ring = np.stack([st * np.cos(ph), st * np.sin(ph),
                     np.broadcast_to(ct, (len(th), n_segments))], -1)
    V = np.concatenate([[[0, 0, 1]], ring.reshape(-1, 3), [[0, 0, -1]]]) * radius
    j = np.arange(n_segments)
    jn = (j + 1) % n_segments
    top = np.stack([np.zeros_like(j), 1 + j, 1 + jn], 1)
    nb = len(V) - 1
    last = 1 + (len(th) - 1) * n_segments
    bottom = np.stack([np.full_like(j, nb), last + jn, last + j], 1)
    i = np.arange(len(th) - 1)[:, None]
    a, b = 1 + i * n_segments + j, 1 + i * n_segments + jn
    c, dd = a + n_segments, b + n_segments
    quads = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                            np.stack([b, c, dd], -1).reshape(-1, 3)])
    return V, np.concatenate([top, quads, bottom]).astype(np.int64)


def bench_sns(n_template: int = 213_000, n_target_faces: int = 500_000, repeats: int = 3,
              seed: int = 0) -> dict:
    """Print and return stage timings (s) of SNS at production size.

    Template: unit UV sphere (~n_template vertices, ~2x faces); star copy =
    the same sphere stretched along z.  Target: noisy, bumpy sphere of radius
    ~1.03 with ~n_target_faces triangles and a cap cut away.
    """

    rng = np.random.default_rng(seed)
    seg = int(np.sqrt(2 * n_template))
    P, F = uv_sphere(seg // 2 + 1, seg)
    NP = P / np.linalg.norm(P, axis=1, keepdims=True)
    S = P * np.array([1.0, 1.0, 1.3])
    NS = vertex_normals(S, F)
    tseg = int(np.sqrt(n_target_faces / 0.79))  # the cap cut removes ~21 % of the faces
    TV, TF = uv_sphere(tseg // 2 + 1, tseg)
    u = TV / np.linalg.norm(TV, axis=1, keepdims=True)
    TV = u * (1.03 + 0.01 * np.sin(7 * u[:, :1]) * np.cos(5 * u[:, 1:2])
              + rng.normal(0, 2e-4, (len(TV), 1)))
    TF = TF[TV[TF].mean(axis=1)[:, 2] < 0.8]
    t0 = time.perf_counter()
    tpl = SNSTemplate(F, S, NS, P, NP)
    t_tpl = time.perf_counter() - t0
    settings = SNSSettings(query_range=0.1)
    best = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        target = MeshTarget(TV, TF)
        res = run_sns(target, settings=settings, template=tpl)
        wall = time.perf_counter() - t0
        tm = dict(build_target=target.build_time, **res.timings, wall=wall)
        best = tm if best is None or wall < best["wall"] else best
    print(f"SNS bench: template {len(P)} v / {len(F)} f, target {len(TF)} f, "
          f"template precompute {t_tpl:.3f} s, valid {res.vertex_valid.mean():.3f}")
    for k, v in best.items():
        print(f"  {k:14s} {v * 1000:8.1f} ms")
    best["template_precompute"] = t_tpl
    return best


if __name__ == "__main__":
    bench_sns()
