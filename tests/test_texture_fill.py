"""Seam-aware fill of unseen texels (core.texture_fill): continuity across UV seams, no bleeding
between unrelated islands, the metrics; and the normal-checked colour lookup."""
import numpy as np
import pytest

from shert_addon.core.texture import uvmap
from shert_addon.core.registration.targets import MeshTarget
from shert_addon.core.texture.transfer import inpaint, transfer_texture
from shert_addon.core.texture.fill import (colour_errors, harmonic_vertex_fill, seam_aware_fill, seam_discontinuity, seam_edges)

R = 128


def grid_faces(nu, nv, wrap):
    """Faces of an nu x nv vertex grid (index u * nv + v), wrapping in u when ``wrap``."""
    us = np.arange(nu if wrap else nu - 1)
    vs = np.arange(nv - 1)
    u, v = np.meshgrid(us, vs, indexing="ij")
    u, v = u.ravel(), v.ravel()
    u1 = (u + 1) % nu
    a, b, c, d = u * nv + v, u1 * nv + v, u1 * nv + v + 1, u * nv + v + 1
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def angle_colour(theta):
    return np.stack([0.2 + 0.15 * np.cos(theta), 0.45 + 0.15 * np.sin(theta), 0.8 + 0 * theta], -1)


@pytest.fixture(scope="module")
def cylinder():
    """A cylinder cut into two UV islands (front / back half, two seams) above an unrelated red
    patch (island C, far away in 3D). The cylinder's upper half is seen, its lower half is not."""
    na, nh = 48, 24
    theta = np.arange(na) * 2 * np.pi / na
    h = np.linspace(0.0, 1.0, nh)
    cyl = np.stack([np.repeat(0.3 * np.cos(theta), nh), np.repeat(0.3 * np.sin(theta), nh),
                    np.tile(h, na)], 1)
    fc = grid_faces(na, nh, wrap=True)
    # per-corner angle: faces of the last column wrap to 2 pi
    ang = theta[fc // nh]
    ang = np.where((np.ptp(ang, axis=1, keepdims=True) > np.pi) & (ang < np.pi), ang + 2 * np.pi, ang)
    hv = h[fc % nh]
    front = ang.mean(axis=1) < np.pi
    u = np.where(front[:, None], 0.02 + 0.45 * ang / np.pi, 0.53 + 0.45 * (ang - np.pi) / np.pi)
    v = 0.32 + 0.64 * hv
    uv_c = np.stack([u, v], 2)
    # island C: a flat patch 2 m away, in the strip below A and B
    px, py = np.meshgrid(np.linspace(0, 1, 20), np.linspace(0, 1, 6), indexing="ij")
    patch = np.stack([px.ravel() + 2.0, py.ravel() * 0.2, np.zeros(px.size)], 1)
    fp = grid_faces(20, 6, wrap=False)
    uv_p = np.stack([0.02 + 0.96 * px.ravel()[fp], 0.03 + 0.25 * py.ravel()[fp]], 2)
    vertices = np.concatenate([cyl, patch])
    faces = np.concatenate([fc, fp + len(cyl)])
    uvs = np.concatenate([uv_c, uv_p])
    raster = uvmap.UVRaster.from_uvs(uvs, R, use_cache=False)
    # texel 3D points -> the true colour: angle pattern on the cylinder, red on the patch
    f = raster.texel_faces
    p = np.einsum("tk,tkd->td", raster.texel_bary, vertices[faces[f]])
    on_cyl = f < len(fc)
    truth = np.zeros((R * R, 3), np.float32)
    truth[raster.texels[on_cyl]] = angle_colour(np.arctan2(p[on_cyl, 1], p[on_cyl, 0]))
    truth[raster.texels[~on_cyl]] = (1.0, 0.0, 0.0)
    known = np.zeros(R * R, bool)
    known[raster.texels[~on_cyl | (p[:, 2] > 0.55)]] = True
    texture = np.where(known[:, None], truth, 0.0).reshape(R, R, 3)
    cyl_texels = np.zeros(R * R, bool)
    cyl_texels[raster.texels[on_cyl]] = True
    return dict(vertices=vertices, faces=faces, uvs=uvs, raster=raster, texture=texture,
                known=known.reshape(R, R), truth=truth.reshape(R, R, 3), cyl=cyl_texels.reshape(R, R))


def test_seam_edges_found(cylinder):
    s = seam_edges(cylinder["faces"], cylinder["uvs"])
    # two vertical seams of 23 edges each; the patch has none
    assert len(s) == 2 * 23
    f = cylinder["faces"]
    a = np.sort(np.stack([f[s[:, 0], s[:, 1]], f[s[:, 0], (s[:, 1] + 1) % 3]], 1), axis=1)
    b = np.sort(np.stack([f[s[:, 2], s[:, 3]], f[s[:, 2], s[:, 4]]], 1), axis=1)
    assert np.array_equal(a, b)


def test_fill_is_continuous_across_seams_and_does_not_bleed(cylinder):
    c = cylinder
    n = len(c["vertices"])
    new = seam_aware_fill(c["texture"], c["known"], c["faces"], c["uvs"], n, raster=c["raster"])
    old = inpaint(c["texture"], c["known"])
    known, cyl = c["known"], c["cyl"]
    assert np.array_equal(new[known], c["texture"][known])          # known texels kept
    assert np.isfinite(new).all()
    unseen = cyl & ~known
    # nothing of the red patch (island C, adjacent in UV) reaches the cylinder's fill
    max_red = c["truth"][cyl & known][:, 0].max()
    assert new[unseen][:, 0].max() <= max_red + 0.02
    assert old[unseen][:, 0].max() > max_red + 0.1                  # push-pull does bleed
    # continuous across the seams in the unseen part
    jump_new = seam_discontinuity(new, c["faces"], c["uvs"], texel_mask=unseen)
    jump_old = seam_discontinuity(old, c["faces"], c["uvs"], texel_mask=unseen)
    assert jump_new["n"] > 20
    assert jump_new["mean"] < 4.0 and jump_new["mean"] < 0.5 * jump_old["mean"]
    # and closer to the truth than push-pull where unseen
    e_new = colour_errors(new, c["truth"], known, c["raster"].mask)
    e_old = colour_errors(old, c["truth"], known, c["raster"].mask)
    assert e_new["seen"] == 0.0 and e_new["unseen"] < e_old["unseen"]


def test_seam_metric_sees_a_jump(cylinder):
    c = cylinder
    tex = c["truth"].copy()
    assert seam_discontinuity(tex, c["faces"], c["uvs"])["mean"] < 3.0
    # darken island B: the seams jump by ~ the offset
    b_cols = slice(int(0.5 * R), R)
    tex[: int(0.7 * R), b_cols] *= 0.5
    assert seam_discontinuity(tex, c["faces"], c["uvs"])["mean"] > 20.0


def test_harmonic_fill_unseen_component_gets_fill_colour():
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    colors = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    seen = np.array([True, True, False, False, False, False])
    out = harmonic_vertex_fill(faces, 6, colors, seen, fill_color=(0.1, 0.2, 0.3))
    assert np.allclose(out[2], [0.5, 0.5, 0.0])
    assert np.allclose(out[3:], [0.1, 0.2, 0.3])


def test_normal_check_keeps_the_other_limb_colour_out():
    """A 'torso' plane texel 5 mm from a facing 'arm' plane (its back, normal toward the torso):
    without the normal check the arm's colour is taken; with it, the texel stays unknown."""
    # result: torso patch at x = 0 facing +x, UVs over the whole texture
    res_v = np.array([[0, -0.1, -0.1], [0, 0.1, -0.1], [0, 0.1, 0.1], [0, -0.1, 0.1]], float)
    res_f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)[res_f]
    # scan: only the arm's inner face at x = 5 mm, facing -x (toward the torso), coloured green
    arm_v = res_v + [0.005, 0, 0]
    arm_f = res_f[:, ::-1]
    colors = np.tile([0.0, 1.0, 0.0, 1.0], (4, 1))
    target = MeshTarget(arm_v, arm_f)
    kw = dict(scan_vertex_colors=colors, resolution=32, rim_texels=0, target=target)
    _, unchecked = transfer_texture(res_v, res_f, uv, arm_v, arm_f, **kw)
    _, checked = transfer_texture(res_v, res_f, uv, arm_v, arm_f, normal_agreement=0.3, **kw)
    assert unchecked.mean() > 0.9
    assert not checked.any()
    # the same scan facing the torso's way is accepted
    target2 = MeshTarget(arm_v, res_f)
    _, ok = transfer_texture(res_v, res_f, uv, arm_v, res_f, normal_agreement=0.3,
                             **{**kw, "target": target2})
    assert ok.mean() > 0.9
