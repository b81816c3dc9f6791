"""Texture fill and transfer on synthetic subjects of known albedo:
``python -m shert_addon.devkit.texture_bench [--seeds 0 1] [--resolutions 1024 2048]``.

The albedo is known everywhere: a colour per limb (torso, head, each arm / hand / leg part;
so a texel that takes the neighbouring limb's colour is an error) times a smooth 3D
pattern. The virtual scan's vertices carry the albedo of the nearest ground-truth vertex;
the registered result's truth is the albedo of its own vertices, interpolated per texel.
"Before" is the previous texturing (lookup without normal check, push-pull fill over the
atlas); "after" is the normal-checked lookup with the seam-aware fill. Printed per
subject and resolution: colour error (8-bit levels) on seen / unseen texels and on the
template-replaced or completed region, the seam discontinuity (all seams; seams in unseen
texels) and the times of transfer and fill.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.spatial import cKDTree

from ..core.limbs import vertex_limbs
from ..core.pipeline import Registrar
from ..core.targets import MeshTarget
from ..core.texture import NORMAL_AGREEMENT, inpaint, transfer_texture
from ..core.texture_fill import colour_errors, seam_aware_fill, seam_discontinuity
from ..core import uvmap


def albedo(points: np.ndarray, limbs: np.ndarray) -> np.ndarray:
    """(K, 3) sRGB: a per-limb colour (-1 = torso) times a smooth pattern of the points (K, 3) m."""
    rng = np.random.default_rng(7)
    table = rng.uniform(0.25, 0.9, size=(64, 3))
    base = table[(np.asarray(limbs) + 1) % 64]
    p = np.asarray(points, np.float64)
    wave = 0.85 + 0.15 * np.sin(p @ np.array([31.0, 17.0, 23.0]))[:, None] * np.array([1.0, 0.6, -0.8])
    return np.clip(base * wave, 0.0, 1.0)


def texel_truth(raster: uvmap.UVRaster, faces: np.ndarray, vertex_colors: np.ndarray) -> np.ndarray:
    """(R, R, 3) per-vertex colours interpolated over the covered texels, padded outside them
    with the nearest covered texel (as the textures are)."""
    img, mask = uvmap.rasterize(vertex_colors, faces, raster)
    return uvmap.pad_islands(img, mask, None)[0]


def run_subject(body, subtemplate, seed: int, resolutions=(1024, 2048), scan_triangles: int = 150_000) -> list[dict]:
    """Register one synthetic subject and compare the two texturings at each resolution."""
    from .subjects import make_subject

    subject = make_subject(body, seed=seed, scan_triangles=scan_triangles)
    st = subtemplate
    limbs, _ = vertex_limbs(body.bone_names, st.skin_indices, st.skin_weights)
    n_gt = len(subject.gt_vertices)  # the once-subdivided body: a prefix of the sub-template
    gt_colors = albedo(subject.gt_vertices, limbs[:n_gt])
    scan = subject.scan
    _, near = cKDTree(subject.gt_vertices).query(scan.vertices)
    scan_colors = gt_colors[near]
    target = MeshTarget(scan.vertices, scan.faces)
    result = Registrar(st).register(target, subject.params)
    v = result.posed_vertices
    res_colors = albedo(v, limbs)
    rows = []
    for R in resolutions:
        raster = uvmap.UVRaster.from_uvs(st.corner_uvs, R)
        truth = texel_truth(raster, st.faces, res_colors)
        completed = uvmap.rasterize_vertex_mask(result.completed_mask, st.faces, raster)
        row = dict(seed=seed, resolution=R)
        for name, agree, fill in (("before", None, "pushpull"), ("after", NORMAL_AGREEMENT, "seam")):
            t = time.perf_counter()
            tex, known = transfer_texture(v, st.faces, st.corner_uvs, scan.vertices, scan.faces,
                                          scan_vertex_colors=scan_colors, resolution=R, target=target,
                                          normal_agreement=agree)
            t_transfer = time.perf_counter() - t
            t = time.perf_counter()
            out = inpaint(tex, known) if fill == "pushpull" else \
                seam_aware_fill(tex, known, st.faces, st.corner_uvs, len(v), raster=raster)
            t_fill = time.perf_counter() - t
            err = colour_errors(out, truth, known, raster.mask)
            err_completed = colour_errors(out, truth, np.zeros_like(known), raster.mask & completed)["unseen"]
            row[name] = dict(transfer_s=round(t_transfer, 3), fill_s=round(t_fill, 3),
                             seen_err=round(err["seen"], 2), unseen_err=round(err["unseen"], 2),
                             completed_err=round(err_completed, 2), seen_share=round(err["n_seen"] / max(
                                 1, err["n_seen"] + err["n_unseen"]), 3),
                             seam_all=round(seam_discontinuity(out, st.faces, st.corner_uvs)["mean"], 2),
                             seam_unseen=round(seam_discontinuity(out, st.faces, st.corner_uvs,
                                                                  texel_mask=raster.mask & ~known)["mean"], 2))
        row["truth_seam_all"] = round(seam_discontinuity(truth, st.faces, st.corner_uvs)["mean"], 2)
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--resolutions", type=int, nargs="+", default=[1024, 2048])
    ap.add_argument("--scan-triangles", type=int, default=150_000)
    args = ap.parse_args(argv)
    from ..core.body import load_body_model
    from ..core.subtemplate import build_subtemplate

    body = load_body_model("anny")
    st = build_subtemplate(body)
    rows = []
    for seed in args.seeds:
        rows += run_subject(body, st, seed, tuple(args.resolutions), args.scan_triangles)
    return rows


if __name__ == "__main__":
    main()
