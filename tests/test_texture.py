"""Texture transfer (scan colour -> the result's UV layout), push-pull inpainting and the
Blender texture material, on a registered synthetic subject."""
import time

import numpy as np
import pytest

from shert_addon.core.texture import uvmap
from shert_addon.core.metrics.measures import closest_points
from shert_addon.core.registration.pipeline import Registrar
from shert_addon.core.registration.targets import MeshTarget
from shert_addon.devkit.subjects import make_subject
from shert_addon.core.texture.transfer import NEUTRAL_SKIN, inpaint, transfer_texture

RES = 1024


def timed(label, fn, *args, **kwargs):
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    print(f"[timing] {label}: {time.perf_counter() - t:.3f} s")
    return out


def barycentric(points, tri):
    """Barycentrics of points (K, 3) in triangles (K, 3, 3) by least squares (test's own)."""
    e = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]], axis=2)  # (K, 3, 2)
    st = np.linalg.solve(np.einsum("kdi,kdj->kij", e, e), np.einsum("kdi,kd->ki", e, points - tri[:, 0]))
    return np.column_stack([1 - st.sum(1), st])


@pytest.fixture(scope="module")
def case(anny_body, anny_subtemplate):
    subject = make_subject(anny_body, seed=3, scan_triangles=120_000)
    scan = subject.scan
    result = Registrar(anny_subtemplate).register(MeshTarget(scan.vertices, scan.faces), subject.params)
    st = anny_subtemplate
    _, point, face = timed("exact closest scan points of the result's vertices", closest_points,
                           result.posed_vertices, scan.vertices, scan.faces)
    w = barycentric(point, scan.vertices[scan.faces[face]])
    on_scan = ~result.hole_mask & ~result.completed_mask
    return dict(subject=subject, scan=scan, result=result, faces=st.faces, uvs=st.corner_uvs,
                point=point, face=face, bary=w, on_scan=on_scan)


def cylinder_uvs(vertices, faces):
    """Per-corner cylindrical UVs (M, 3, 2) around the vertical axis through the mean; corners of
    faces across the seam get u + 1 (the lookup wraps)."""
    c = vertices.mean(axis=0)
    u = np.arctan2(vertices[:, 1] - c[1], vertices[:, 0] - c[0]) / (2 * np.pi) + 0.5
    z = vertices[:, 2]
    v = (z - z.min()) / np.ptp(z)
    cu = u[faces]
    cu = np.where((np.ptp(cu, axis=1, keepdims=True) > 0.5) & (cu < 0.5), cu + 1.0, cu)
    return np.stack([cu, v[faces]], axis=2)


def pattern(u, v):
    """(K, 3) smooth sRGB pattern, periodic in u (period 1)."""
    return np.stack([0.5 + 0.35 * np.sin(2 * np.pi * u), 0.5 + 0.35 * np.cos(2 * np.pi * 2 * v),
                     0.5 + 0.3 * np.sin(2 * np.pi * (u + 3 * v))], axis=1).astype(np.float32)


def pattern_image(h, w):
    """(h, w, 4) image of :func:`pattern` at texel centres (row 0 = top, v = 1)."""
    u = (np.arange(w) + 0.5) / w
    v = 1 - (np.arange(h) + 0.5) / h
    uu, vv = np.meshgrid(u, v)
    rgb = pattern(uu.ravel(), vv.ravel()).reshape(h, w, 3)
    return np.concatenate([rgb, np.ones((h, w, 1), np.float32)], axis=2)


@pytest.fixture(scope="module")
def image_scan(case):
    scan = case["scan"]
    uvs = cylinder_uvs(scan.vertices, scan.faces)
    return dict(vertices=scan.vertices, faces=scan.faces, uvs=uvs, image=pattern_image(256, 512))


def vertex_texture(texture, case):
    raster = uvmap.UVRaster.from_uvs(case["uvs"], texture.shape[0])
    return uvmap.resample_to_vertices(texture, case["faces"], case["uvs"], len(case["result"].posed_vertices), raster)


# ---------------------------------------------------------------- transfer


def test_vertex_colours_transfer(case):
    r, scan = case["result"], case["scan"]
    uvmap.clear_raster_cache()  # time the UV rasterisation too
    texture, known = timed(f"transfer_texture {RES} (vertex colours, incl. UV raster)", transfer_texture,
                           r.posed_vertices, case["faces"], case["uvs"], scan.vertices, scan.faces,
                           scan_vertex_colors=scan.colors, resolution=RES)
    texture, known = timed(f"transfer_texture {RES} (vertex colours, raster cached)", transfer_texture,
                           r.posed_vertices, case["faces"], case["uvs"], scan.vertices, scan.faces,
                           scan_vertex_colors=scan.colors, resolution=RES)
    full = timed(f"inpaint {RES}", inpaint, texture, known)
    raster = uvmap.UVRaster.from_uvs(case["uvs"], RES)
    assert not (known & ~raster.mask).any()  # only texels of the UV layout
    assert known[raster.mask].mean() > 0.85  # most of the body is seen by the scan
    got = vertex_texture(full, case)
    ref = np.einsum("kc,kcd->kd", case["bary"], scan.colors[scan.faces[case["face"]]])
    on = case["on_scan"]
    err = np.abs(got - ref)[on].mean(axis=1)
    flat = np.abs(ref[on] - ref[on].mean(axis=0)).mean(axis=1)
    print(f"[accuracy] vertex colours: mean abs error {err.mean():.4f} (p95 {np.percentile(err, 95):.4f}), "
          f"flat mean-colour texture {flat.mean():.4f}, over {on.sum()} vertices")
    # Bound: colours are read twice through bilinear filters (scan triangles ~4 mm, texels
    # ~2-3 mm on the body), which only blurs the stripe/check edges (contrast ~0.15): measured
    # ~0.001. 0.01 (2.5/255) leaves 10x headroom yet is 10x below a flat mean colour (~0.1),
    # and errors in the lookup break it: shifting the texture by 3 texels measured 0.017,
    # flipping its rows 0.10.
    assert err.mean() < 0.01
    assert flat.mean() > 5 * 0.01
    assert np.percentile(err, 95) < 0.03


def test_image_texture_transfers(case, image_scan):
    r = case["result"]
    texture, known = timed(f"transfer_texture {RES} (image texture)", transfer_texture,
                           r.posed_vertices, case["faces"], case["uvs"], image_scan["vertices"], image_scan["faces"],
                           scan_corner_uvs=image_scan["uvs"], scan_image=image_scan["image"], resolution=RES)
    got = vertex_texture(inpaint(texture, known), case)
    # expected: the pattern at the cylindrical coordinates of each vertex's closest scan point
    p, c = case["point"], image_scan["vertices"].mean(axis=0)
    z = image_scan["vertices"][:, 2]
    u = np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]) / (2 * np.pi) + 0.5
    ref = pattern(u, (p[:, 2] - z.min()) / np.ptp(z))
    on = case["on_scan"]
    err = np.abs(got - ref)[on].mean(axis=1)
    print(f"[accuracy] image texture: median abs error {np.median(err):.4f}, mean {err.mean():.4f}")
    # cylindrical u varies fast near the axis (between the legs): the mean carries those few
    # vertices, the median the rest; a wrong lookup (rows or UVs flipped) is off by ~0.2
    assert np.median(err) < 0.01
    assert err.mean() < 0.03


def test_far_or_colourless_texels_are_unknown(case):
    r, scan = case["result"], case["scan"]
    from shert_addon.core.mesh_ops import vertex_normals

    far = r.posed_vertices + 0.05 * vertex_normals(r.posed_vertices, case["faces"])  # 5 cm out
    _, known = transfer_texture(far, case["faces"], case["uvs"], scan.vertices, scan.faces,
                                scan_vertex_colors=scan.colors, resolution=256, max_distance=0.01)
    _, known_near = transfer_texture(r.posed_vertices, case["faces"], case["uvs"], scan.vertices, scan.faces,
                                     scan_vertex_colors=scan.colors, resolution=256)
    assert known.mean() < 0.1 * known_near.mean()
    texture, known = transfer_texture(r.posed_vertices, case["faces"], case["uvs"], scan.vertices, scan.faces,
                                      resolution=256)
    assert not known.any()
    full = inpaint(texture, known)
    np.testing.assert_array_equal(full, np.broadcast_to(NEUTRAL_SKIN, full.shape))


def test_scan_faces_without_uvs_are_uncoloured(case, image_scan):
    r = case["result"]
    uvs = image_scan["uvs"].copy()
    right = image_scan["vertices"][image_scan["faces"]].mean(axis=1)[:, 0] > 0  # the body's left half (+x)
    uvs[right] = np.nan  # as import_mesh_file gives faces of untextured parts
    args = (r.posed_vertices, case["faces"], case["uvs"], image_scan["vertices"], image_scan["faces"])
    _, part = transfer_texture(*args, scan_corner_uvs=uvs, scan_image=image_scan["image"], resolution=256)
    _, whole = transfer_texture(*args, scan_corner_uvs=image_scan["uvs"], scan_image=image_scan["image"],
                                resolution=256)
    assert not (part & ~whole).any() and 0.3 < part.sum() / whole.sum() < 0.7


def test_rim_of_the_known_region_is_eroded(case):
    r, scan = case["result"], case["scan"]
    args = (r.posed_vertices, case["faces"], case["uvs"], scan.vertices, scan.faces)
    _, raw = transfer_texture(*args, scan_vertex_colors=scan.colors, resolution=256, rim_texels=0)
    _, eroded = transfer_texture(*args, scan_vertex_colors=scan.colors, resolution=256, rim_texels=1.5)
    assert not (eroded & ~raw).any() and eroded.sum() < raw.sum()
    covered = uvmap.UVRaster.from_uvs(case["uvs"], 256).mask
    rim = uvmap.dilate_pixel_mask(covered & ~raw, 1.5)
    assert not (eroded & rim).any()
    assert (eroded == (raw & ~rim)).all()  # island borders themselves do not erode


# ---------------------------------------------------------------- inpainting


@pytest.mark.parametrize("shape", [(256, 256), (97, 130)])
def test_inpaint_keeps_known_and_fills_all(shape):
    rng = np.random.default_rng(0)
    tex = rng.random(shape + (3,), dtype=np.float32)
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    known = (np.sin(xx / 9.0) * np.cos(yy / 7.0) > 0.3) | (rng.random(shape) < 0.01)
    out = timed(f"inpaint {shape}", inpaint, np.where(known[..., None], tex, np.nan), known)
    assert out.shape == tex.shape and out.dtype == np.float32
    np.testing.assert_array_equal(out[known], tex[known])
    assert np.isfinite(out).all()
    lo, hi = tex[known].min(axis=0), tex[known].max(axis=0)
    assert (out >= lo - 1e-6).all() and (out <= hi + 1e-6).all()  # convex combinations of known values
    # filled texels vary smoothly: neighbours differ far less than the random known values do
    fill = ~known[:, 1:] & ~known[:, :-1]
    assert np.abs(np.diff(out, axis=1))[fill].mean() < 0.25 * np.abs(np.diff(tex, axis=1)).mean()


def test_inpaint_constant_region_stays_constant():
    known = np.zeros((200, 300), bool)
    known[40:90, 100:180] = True
    known[150:160, 10:20] = True
    tex = np.full((200, 300, 3), 7.0, np.float32)
    color = np.array([0.2, 0.5, 0.9], np.float32)
    tex[known] = color
    out = inpaint(tex, known)
    np.testing.assert_allclose(out, np.broadcast_to(color, out.shape), atol=1e-6)
    np.testing.assert_array_equal(out[known], tex[known])


def test_inpaint_without_known_texels():
    tex = np.zeros((64, 64, 3), np.float32)
    none = np.zeros((64, 64), bool)
    np.testing.assert_array_equal(inpaint(tex, none), np.broadcast_to(NEUTRAL_SKIN, tex.shape))
    np.testing.assert_array_equal(inpaint(tex, none, fill_color=(0.1, 0.2, 0.3)),
                                  np.broadcast_to(np.float32([0.1, 0.2, 0.3]), tex.shape))


# ---------------------------------------------------------------- Blender


@pytest.fixture()
def blender():
    bpy = pytest.importorskip("bpy")
    from shert_addon.blender import io as bio

    bio.reset_scene()
    yield bpy
    bio.reset_scene()


def quad_object(name="quad"):
    from shert_addon.blender.mesh import new_mesh_object

    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = v[f][..., :2]
    return new_mesh_object(name, v, f, uv, uv_name="body_uv")


def image_array(img):
    from shert_addon.blender.material import image_pixels

    return image_pixels(img)


def check_material(obj, mat, img):
    nodes = mat.node_tree.nodes
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    link = bsdf.inputs["Base Color"].links[0]
    assert link.from_node.type == "TEX_IMAGE" and link.from_node.image == img
    uv_node = link.from_node.inputs["Vector"].links[0].from_node
    assert uv_node.type == "UVMAP" and uv_node.uv_map == obj.data.uv_layers.active.name == "body_uv"
    out = next(n for n in nodes if n.type == "OUTPUT_MATERIAL")
    assert out.inputs["Surface"].links[0].from_node == bsdf
    assert obj.data.materials[0] == mat
    assert img.colorspace_settings.name == "sRGB" and not img.is_float


def test_texture_material_packed(blender):
    from shert_addon.blender.material import make_texture_material

    tex = np.random.default_rng(1).random((48, 64, 3), dtype=np.float32)
    obj = quad_object()
    mat, img = timed("make_texture_material 64x48", make_texture_material, obj, tex, "quad_tex", pack=True)
    check_material(obj, mat, img)
    assert tuple(img.size) == (64, 48) and img.packed_file is not None
    raw = np.empty(64 * 48 * 4, np.float32)
    img.pixels.foreach_get(raw)
    raw = raw.reshape(48, 64, 4)
    np.testing.assert_allclose(raw[::-1, :, :3], tex, atol=1 / 255 + 1e-6)  # Blender rows: bottom first
    np.testing.assert_allclose(image_array(img)[..., :3], tex, atol=1 / 255 + 1e-6)
    assert np.abs(image_array(img)[..., :3] - tex).max() > 1e-4  # really 8-bit, not float


def test_texture_material_saved_png(blender, tmp_path):
    from shert_addon.blender.material import make_texture_material

    tex = np.random.default_rng(2).random((32, 40, 3), dtype=np.float32)
    obj = quad_object()
    mat, img = make_texture_material(obj, tex, "quad_png", pack=False, directory=tmp_path)
    check_material(obj, mat, img)
    png = tmp_path / "quad_png.png"
    assert png.is_file() and img.packed_file is None
    assert blender.path.abspath(img.filepath) == str(png)
    img.reload()
    np.testing.assert_allclose(image_array(img)[..., :3], tex, atol=1 / 255 + 1e-6)
    # a saved .blend links the PNG by a relative path
    blend = tmp_path / "scene.blend"
    blender.ops.wm.save_as_mainfile(filepath=str(blend))
    _, img2 = make_texture_material(quad_object("q2"), tex, "beside_blend", pack=False)
    assert img2.filepath.startswith("//") and (tmp_path / "beside_blend.png").is_file()


def test_texture_material_saved_png_relative_folder(blender, tmp_path, monkeypatch):
    """``register scan.ply --out r.obj`` in the working folder: the texture's folder is ".",
    which Blender cannot save to as a bare relative name."""
    from shert_addon.blender.material import make_texture_material

    monkeypatch.chdir(tmp_path)
    tex = np.random.default_rng(4).random((16, 16, 3), dtype=np.float32)
    _, img = make_texture_material(quad_object("rel"), tex, "rel_png", pack=False, directory=".")
    assert (tmp_path / "rel_png.png").is_file() and img.packed_file is None


def test_glb_round_trip_keeps_the_texture(blender, tmp_path):
    from shert_addon.blender import io as bio
    from shert_addon.blender.material import make_texture_material, scan_texture

    tex = np.random.default_rng(3).random((64, 128, 3), dtype=np.float32)
    obj = quad_object()
    make_texture_material(obj, tex, "quad_tex", pack=True)
    path = timed("export .glb", bio.export_objects, [obj], tmp_path / "quad.glb")
    bio.reset_scene()
    blender.ops.import_scene.gltf(filepath=str(path))
    imported = next(o for o in blender.data.objects if o.type == "MESH")
    got = scan_texture(imported)
    assert got is not None
    img = next(n.image for n in imported.material_slots[0].material.node_tree.nodes if n.type == "TEX_IMAGE")
    assert tuple(img.size) == (128, 64)
    np.testing.assert_allclose(got["image"][..., :3], tex, atol=1 / 255 + 1e-6)
    assert got["corner_uvs"].shape == (2, 3, 2)


def test_apply_texture_and_textured_scan_file(blender, case, image_scan, tmp_path):
    from shert_addon.blender import io as bio
    from shert_addon.blender.material import make_texture_material
    from shert_addon.blender.mesh import new_mesh_object
    from shert_addon.core.inputs.scan import ScanData
    from shert_addon.core.texture.transfer import texture_from_scan
    from shert_addon.services.texturing import apply_texture, scan_arrays_of

    def result_texture(result, scan_dict, resolution):
        st = result.subtemplate
        return texture_from_scan(result.posed_vertices, st.faces, st.corner_uvs, ScanData.from_arrays(scan_dict),
                                 resolution)

    r = case["result"]
    # an image-textured scan object: arrays read back with its texture
    scan_obj = new_mesh_object("scan", image_scan["vertices"], image_scan["faces"], image_scan["uvs"])
    make_texture_material(scan_obj, image_scan["image"], "scan_tex", pack=True)
    scan = timed("scan_arrays_of (120k-triangle textured scan)", scan_arrays_of, scan_obj)
    np.testing.assert_allclose(scan["texture_image"], image_scan["image"], atol=1 / 255 + 1e-6)
    np.testing.assert_allclose(scan["texture_uvs"], image_scan["uvs"], atol=1e-6)
    # ... and through a file
    path = bio.export_objects([scan_obj], tmp_path / "scan.glb")
    data = timed("import_mesh_file(with_texture=True) .glb", bio.import_mesh_file, path, file_axes=False,
                  with_texture=True)
    assert data["texture_image"].shape == (256, 512, 4) and data["texture_uvs"].shape == (len(data["faces"]), 3, 2)
    assert "texture_image" not in bio.import_mesh_file(path)  # default behaviour unchanged

    res_obj = new_mesh_object("res", r.posed_vertices, case["faces"], case["uvs"])
    want, _, source = timed("texture_from_scan 512 (image scan)", result_texture, r, scan, 512)
    img = apply_texture(res_obj, want, source)
    assert res_obj["shert_texture_source"] == "image" and tuple(img.size) == (512, 512) and img.packed_file
    np.testing.assert_allclose(image_array(img)[..., :3], want, atol=1 / 255 + 1e-6)
    # the file's scan (own vertex order, file axes undone) gives the same texture
    from_file, _, _ = result_texture(r, data, 512)
    assert np.abs(from_file - want).mean() < 0.005

    bare = dict(vertices=image_scan["vertices"], faces=image_scan["faces"], vertex_colors=None, corner_uvs=None)
    img = apply_texture(res_obj, *result_texture(r, bare, 128)[::2])
    assert res_obj["shert_texture_source"] == "none"
    np.testing.assert_allclose(image_array(img)[..., :3], np.broadcast_to(NEUTRAL_SKIN, (128, 128, 3)),
                               atol=1 / 255)
    coloured = dict(bare, vertex_colors=case["scan"].colors)
    apply_texture(res_obj, *result_texture(r, coloured, 128)[::2])
    assert res_obj["shert_texture_source"] == "vertex_colors"
