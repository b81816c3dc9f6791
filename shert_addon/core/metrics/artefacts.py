"""The artefact figure: how rough the result is against the scan's own roughness at the same
place (ridges, crater rims and crumples show as a result rougher than the scan under it).

Roughness at a point is the surface variation of its neighbourhood (Pauly et al.'s
lambda_0 / (lambda_0 + lambda_1 + lambda_2) of the covariance of the ``k`` nearest surface
samples: 0 on a plane, larger on creases and bumps; dimensionless), measured with the same
kernel on both meshes: each is sampled area-uniformly at the same density (``spacing``),
so ``k`` samples cover the same disc on both. Centres: sampled result vertices; the
scan's roughness is taken at the scan sample nearest each centre. Centres farther than
``max_gap`` from the scan (the scan has a hole there) are left out.

Pure numpy / scipy.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .measures import face_areas_chunked, sample_surface


def surface_variation(points: np.ndarray, tree: cKDTree, centres: np.ndarray, k: int) -> np.ndarray:
    """(C,) surface variation of the ``k`` samples of ``points`` (indexed by ``tree``) nearest
    each centre (C, 3)."""
    _, idx = tree.query(centres, k=k)
    nb = points[idx]  # (C, k, 3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("cki,ckj->cij", nb, nb) / k
    ev = np.linalg.eigvalsh(cov)  # ascending
    return ev[:, 0] / np.maximum(ev.sum(axis=1), 1e-30)


def artefact_figure(result_vertices: np.ndarray, result_faces: np.ndarray, scan_vertices: np.ndarray,
                    scan_faces: np.ndarray, seam: np.ndarray | None = None, n_centres: int = 4000,
                    spacing: float = 0.004, k: int = 48, max_gap: float = 0.02, floor: float = 2e-3,
                    max_samples: int = 400_000, seed: int = 0) -> dict:
    """{"ratio_p50", "ratio_p90", "result_p50", "scan_p50", "centres", and with ``seam`` (N,)
    bool (result vertices where sampled and completed regions meet) "seam_ratio_p50",
    "seam_ratio_p90", "seam_centres"}: per centre the ratio (result roughness + floor) /
    (scan roughness + floor) (``floor``: a plane's noise level, so flat-on-flat reads 1),
    its median and 90th percentile. Centres: ``n_centres`` area-uniform result samples, and
    up to half as many more on the seam band. Meshes in metres; ``spacing`` metres between samples
    (the kernel: ``k`` samples, a disc of about sqrt(k / pi) * spacing radius, 1.6 cm)."""
    rng = np.random.default_rng(seed)
    rv = np.asarray(result_vertices, np.float64)
    sv = np.asarray(scan_vertices, np.float64)
    samples, owner = {}, None
    for name, v, f in (("result", rv, result_faces), ("scan", sv, scan_faces)):
        areas = face_areas_chunked(v, f)  # once: the sample count's and the sampler's
        n = int(np.clip(float(areas.sum()) / spacing ** 2, k * 4, max_samples))
        samples[name], face = sample_surface(v, f, n, seed, areas)
        owner = face if name == "result" else owner
    # sliding-midpoint trees: quicker to build, the same (exact) neighbours
    trees = {name: cKDTree(p, balanced_tree=False, compact_nodes=False) for name, p in samples.items()}
    # centres area-uniform on the result (its vertices crowd the hands and face), plus seam ones
    pick = rng.choice(len(samples["result"]), size=min(n_centres, len(samples["result"])), replace=False)
    on_seam = None
    if seam is not None:
        on_seam = np.asarray(seam, bool)[np.asarray(result_faces)[owner]].any(axis=1)
        seam_idx = np.flatnonzero(on_seam)
        if seam_idx.size:
            pick = np.union1d(pick, rng.choice(seam_idx, size=min(n_centres // 2, seam_idx.size), replace=False))
    centres = samples["result"][pick]
    gap, near = trees["scan"].query(centres)
    keep = gap <= max_gap
    centres, pick, near = centres[keep], pick[keep], near[keep]
    if not len(centres):
        return {"centres": 0}
    r = surface_variation(samples["result"], trees["result"], centres, k)
    s = surface_variation(samples["scan"], trees["scan"], samples["scan"][near], k)
    ratio = (r + floor) / (s + floor)
    out = {"ratio_p50": float(np.median(ratio)), "ratio_p90": float(np.percentile(ratio, 90)),
           "result_p50": float(np.median(r)), "scan_p50": float(np.median(s)), "centres": int(len(centres))}
    if on_seam is not None:
        on = on_seam[pick]
        out["seam_centres"] = int(on.sum())
        if on.any():
            out.update(seam_ratio_p50=float(np.median(ratio[on])), seam_ratio_p90=float(np.percentile(ratio[on], 90)))
    return {k_: (round(v, 4) if isinstance(v, float) else v) for k_, v in out.items()}


def seam_band(completed: np.ndarray, adjacency, rings: int = 3) -> np.ndarray:
    """(N,) bool vertices within ``rings`` of both a completed and a sampled vertex."""
    from ..mesh_ops import dilate_vertex_mask

    completed = np.asarray(completed, bool)
    return dilate_vertex_mask(completed, adjacency, rings) & dilate_vertex_mask(~completed, adjacency, rings)
