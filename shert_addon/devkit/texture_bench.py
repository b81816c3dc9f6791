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
texels) and the times of transfer and fill. ``--photos``: the ground truth photographed
by 1 (front) and 4 ring cameras (1024 px, ray cast), projected onto the result with the
occlusion test and filled: projection time, seen share, colour errors.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.spatial import cKDTree

from ..core.body.limbs import vertex_limbs
from ..core.registration.pipeline import Registrar
from ..core.registration.targets import MeshTarget
from ..core.texture.transfer import NORMAL_AGREEMENT, inpaint, transfer_texture
from ..core.texture.fill import colour_errors, seam_aware_fill, seam_discontinuity
from ..core.texture import uvmap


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


def ring_cameras(centre: np.ndarray, n: int, distance: float = 2.5, size: int = 1024, fov_deg: float = 50.0):
    """``n`` cameras (OpenCV convention) on a horizontal ring around ``centre`` (3,) at body
    height, looking at it; the first from -Y (the body's front)."""
    from ..core.texture.photo import Camera

    f = 0.5 * size / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    cams = []
    for a in np.arange(n) * 2 * np.pi / n:
        c = centre + distance * np.array([np.sin(a), -np.cos(a), 0.0])
        z = (centre - c) / np.linalg.norm(centre - c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        r = np.stack([x, y, z])
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r, -r @ c
        cams.append(Camera(K, m, size, size))
    return cams


def render_vertex_colours(cam, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, target=None):
    """(H, W, 4) photograph of a vertex-coloured mesh by ray casting (flat light; alpha 0 = background)."""
    from ..core.mesh_ops import triangle_barycentrics

    target = target or MeshTarget(vertices, faces)
    ys, xs = np.mgrid[0:cam.height, 0:cam.width]
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1)
    d = (pix @ np.linalg.inv(cam.K).T) @ cam.world_to_camera[:3, :3]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(cam.centre, d.shape)
    t, face, _ = target.cast(o.astype(np.float32), d.astype(np.float32))
    img = np.zeros((xs.size, 4), np.float32)
    hit = np.flatnonzero(face >= 0)
    p = o[hit] + t[hit, None] * d[hit]
    w = triangle_barycentrics(p, np.asarray(vertices, np.float64)[faces[face[hit]]])
    img[hit, :3] = np.einsum("kc,kcd->kd", w, colors[faces[face[hit]]])
    img[hit, 3] = 1.0
    return img.reshape(cam.height, cam.width, 4)


def photo_rows(v, st, gt_vertices, gt_faces, gt_colors, res_colors, resolutions, n_views=(1, 4)) -> list[dict]:
    """Photographs of the ground truth (ring cameras) projected onto the result: time, colour
    errors seen / unseen after the seam-aware fill, seen share."""
    from ..core.texture.photo import project_photos

    out = []
    target = MeshTarget(gt_vertices, gt_faces)
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    for n in n_views:
        cams = ring_cameras(centre, n)
        views = [(render_vertex_colours(c, gt_vertices, gt_faces, gt_colors, target), c) for c in cams]
        for R in resolutions:
            raster = uvmap.UVRaster.from_uvs(st.corner_uvs, R)
            truth = texel_truth(raster, st.faces, res_colors)
            t = time.perf_counter()
            tex, known, _ = project_photos(v, st.faces, st.corner_uvs, views, R)
            t_proj = time.perf_counter() - t
            filled = seam_aware_fill(tex, known, st.faces, st.corner_uvs, len(v), raster=raster)
            err = colour_errors(filled, truth, known, raster.mask)
            row = dict(views=n, resolution=R, image_px=cams[0].width, project_s=round(t_proj, 3),
                       seen_share=round(err["n_seen"] / max(1, err["n_seen"] + err["n_unseen"]), 3),
                       seen_err=round(err["seen"], 2), unseen_err=round(err["unseen"], 2),
                       seam_all=round(seam_discontinuity(filled, st.faces, st.corner_uvs)["mean"], 2))
            print(json.dumps({"photos": row}), flush=True)
            out.append(row)
    return out


def run_subject(body, subtemplate, seed: int, resolutions=(1024, 2048), scan_triangles: int = 150_000,
                photos: bool = False) -> list[dict]:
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
    if photos:
        rows += photo_rows(v, st, subject.gt_vertices, subject.gt_faces, gt_colors, res_colors, resolutions)
    return rows


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--resolutions", type=int, nargs="+", default=[1024, 2048])
    ap.add_argument("--scan-triangles", type=int, default=150_000)
    ap.add_argument("--photos", action="store_true", help="also: photographs of the truth (1 and 4 views)")
    args = ap.parse_args(argv)
    from ..core.body import load_body_model
    from ..core.registration.subtemplate import build_subtemplate

    body = load_body_model("anny")
    st = build_subtemplate(body)
    rows = []
    for seed in args.seeds:
        rows += run_subject(body, st, seed, tuple(args.resolutions), args.scan_triangles, args.photos)
    return rows


if __name__ == "__main__":
    main()
