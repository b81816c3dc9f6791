"""Exclusion masks (``SHERT exclude``, ``--exclude-attribute``): a prop painted out of a scan
registers as if it were not there, from arrays, from a Blender object and from a file."""
from __future__ import annotations

import json

import numpy as np
import pytest

from shert_addon.core.inputs.scan import ScanData
from shert_addon.core.inputs.scan_mask import EXCLUDE_NAME, MaskError, drop_excluded, excluded_faces
from shert_addon.devkit.subjects import make_subject


def panel(center, width, height, n=12):
    """A flat board facing -Y (what a scanner sees of a board held in front of the body): a
    (n + 1)^2 vertex grid, 2 n^2 triangles."""
    u, w = np.meshgrid(np.linspace(-0.5, 0.5, n + 1), np.linspace(-0.5, 0.5, n + 1), indexing="ij")
    verts = np.stack([u.ravel() * width, np.zeros(u.size), w.ravel() * height], 1) + center
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    quads = np.stack([i, i + n + 1, i + n + 2, i + 1], -1)
    return verts, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


@pytest.fixture(scope="module")
def scans(anny_body):
    """(subject, scan without the prop, scan with a board held against the chest and its mask).
    The board hides the chest behind it, so neither scan has chest surface there."""
    subject = make_subject(anny_body, seed=5, scan_triangles=60_000)
    v, f = subject.scan.vertices, subject.scan.faces
    joints = anny_body.pose(subject.params.shape, subject.params.pose).joints
    chest = joints[anny_body.bone_index("spine03")]
    front = v[(np.abs(v[:, 2] - chest[2]) < 0.05) & (np.abs(v[:, 0] - chest[0]) < 0.08)]
    center = np.array([chest[0], front[:, 1].min() - 0.015, chest[2]])  # -Y is the front
    size = np.array([0.24, 0.0, 0.2])
    c = v[f].mean(axis=1)
    hidden = (np.abs(c[:, [0, 2]] - center[[0, 2]]) < size[[0, 2]] / 2).all(axis=1) & (c[:, 1] < chest[1])
    f = f[~hidden]
    used = np.unique(f)
    v, f = v[used], np.searchsorted(used, f)
    bv, bf = panel(center, size[0], size[2])
    with_prop = {"vertices": np.concatenate([v, bv]), "faces": np.concatenate([f, bf + len(v)]),
                 "vertex_colors": None}
    mask = np.r_[np.zeros(len(v), bool), np.ones(len(bv), bool)]
    return subject, {"vertices": v, "faces": f, "vertex_colors": None}, with_prop, mask


def test_drop_excluded_compacts_and_keeps_order():
    v = np.arange(15, dtype=float).reshape(5, 3)
    f = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]])
    uvs = np.arange(18, dtype=float).reshape(3, 3, 2)
    data = {"vertices": v, "faces": f, "vertex_colors": np.eye(5, 4), "texture_uvs": uvs, "other": 7}
    same, n = drop_excluded(data, np.zeros(5, bool))
    assert n == 0 and same["faces"] is f
    out, n = drop_excluded(data, np.array([0, 0, 0, 0, 1], bool))  # vertex 4: its face goes, and it
    assert n == 1 and excluded_faces(f, np.array([0, 0, 0, 0, 1], bool)).tolist() == [False, False, True]
    np.testing.assert_array_equal(out["vertices"], v[:4])
    np.testing.assert_array_equal(out["faces"], f[:2])
    np.testing.assert_array_equal(out["vertex_colors"], np.eye(5, 4)[:4])
    np.testing.assert_array_equal(out["texture_uvs"], uvs[:2])
    assert out["other"] == 7
    out, n = drop_excluded(data, np.array([1, 0, 0, 0, 0], bool))  # vertex 0 unused afterwards: renumbered
    np.testing.assert_array_equal(out["vertices"], v[1:])
    np.testing.assert_array_equal(out["faces"], [[0, 1, 2], [1, 2, 3]])
    with pytest.raises(MaskError, match="whole scan"):
        drop_excluded(data, np.ones(5, bool))


def test_masked_prop_registers_as_if_absent(scans, anny_subtemplate):
    from shert_addon.services.registration import register_scan

    subject, plain, with_prop, mask = scans
    kept, n = drop_excluded(with_prop, mask)
    assert n == 2 * 12 * 12
    # the fit reads these arrays: identical to the scan without the prop, so its losses never see the prop
    np.testing.assert_array_equal(kept["vertices"], plain["vertices"])
    np.testing.assert_array_equal(kept["faces"], plain["faces"])

    def register(data):
        return register_scan(ScanData.from_arrays(data), anny_subtemplate, subject.params,
                             texture_resolution=None).result

    ref, masked, unmasked = register(plain), register(kept), register(with_prop)
    np.testing.assert_allclose(masked.posed_vertices, ref.posed_vertices, atol=1e-9)
    np.testing.assert_array_equal(masked.hole_mask, ref.hole_mask)
    # ... whereas the unmasked board is sampled: the chest moves onto it
    moved = np.linalg.norm(unmasked.posed_vertices - ref.posed_vertices, axis=1)
    assert moved.max() > 0.02 and (moved > 0.005).sum() > 200


def _scan_object(data, name="scan"):
    import bpy

    me = bpy.data.meshes.new(name)
    me.from_pydata(data["vertices"].tolist(), [], data["faces"].tolist())
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


@pytest.mark.parametrize("kind", ["vertex_group", "attribute", "colour"])
def test_scan_object_mask_is_read_after_modifiers(scans, kind):
    import bpy

    from shert_addon.blender.io import reset_scene
    from shert_addon.services.texturing import scan_arrays_of

    _, plain, with_prop, mask = scans
    reset_scene()
    obj = _scan_object(with_prop)
    ids = np.flatnonzero(mask)
    if kind == "vertex_group":
        obj.vertex_groups.new(name=EXCLUDE_NAME).add(ids.tolist(), 1.0, "REPLACE")
        obj.vertex_groups.new(name="other").add([0, 1, 2], 1.0, "REPLACE")
    elif kind == "attribute":
        attr = obj.data.attributes.new(EXCLUDE_NAME, "FLOAT", "POINT")
        attr.data.foreach_set("value", mask.astype(np.float32))
    else:  # painted white on black in a colour attribute of face corners
        attr = obj.data.color_attributes.new(EXCLUDE_NAME, "BYTE_COLOR", "CORNER")
        loops = np.empty(len(obj.data.loops), np.int32)
        obj.data.loops.foreach_get("vertex_index", loops)
        rgba = np.repeat(mask[loops].astype(np.float32)[:, None], 4, axis=1)
        rgba[:, 3] = 1.0
        attr.data.foreach_set("color_srgb", rgba.ravel())
    obj.modifiers.new("tri", "TRIANGULATE")  # read after modifiers, like every scan
    n_mods, n_groups = len(obj.modifiers), len(bpy.data.node_groups)
    data = scan_arrays_of(obj)
    assert data["excluded_faces"] == 2 * 12 * 12 and "left out" in data["notes"][0]
    np.testing.assert_allclose(data["vertices"], plain["vertices"], atol=1e-6)
    np.testing.assert_array_equal(data["faces"], plain["faces"])
    assert len(obj.modifiers) == n_mods and len(bpy.data.node_groups) == n_groups  # temporary helpers gone
    scan = ScanData.from_arrays(data)
    assert scan.repairs[0] == data["notes"][0] and scan.excluded_faces == 2 * 12 * 12


def write_ply(path, vertices, faces, values, name):
    head = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}", "property float x", "property float y",
            "property float z", f"property float {name}", f"element face {len(faces)}",
            "property list uchar int vertex_indices", "end_header"]
    rows = [f"{x:.6f} {y:.6f} {z:.6f} {w:g}" for (x, y, z), w in zip(vertices, values)]
    path.write_text("\n".join(head + rows + [f"3 {a} {b} {c}" for a, b, c in faces]) + "\n")


def test_file_attribute_masks_the_scan(scans, anny_body, tmp_path):
    """``--exclude-attribute``: a PLY vertex property read through Blender's importer gives the
    scan without the prop (what fit and register then read); a wrong name is one error line
    listing the file's attributes, and nothing is written."""
    from test_cli import assert_one_line_error, shert

    from shert_addon.core.inputs.params import save_body_params
    from shert_addon.services.files import read_scan_file

    subject, plain, with_prop, mask = scans
    write_ply(tmp_path / "prop.ply", with_prop["vertices"], with_prop["faces"], mask.astype(float), "hair_mask")
    data = read_scan_file(tmp_path / "prop.ply", "hair_mask")
    assert data["excluded_faces"] == 2 * 12 * 12 and "hair_mask" in data["notes"][0]
    np.testing.assert_allclose(data["vertices"], plain["vertices"], atol=1e-5)
    np.testing.assert_array_equal(data["faces"], plain["faces"])
    assert read_scan_file(tmp_path / "prop.ply")["excluded_faces"] == 0  # no mask asked: all of it
    save_body_params(tmp_path / "params.json", subject.params, anny_body)
    out = tmp_path / "r.glb"
    missing = shert("register", tmp_path / "prop.ply", "--out", out, "--body-params", tmp_path / "params.json",
                    "--exclude-attribute", "mask")
    assert_one_line_error(missing, "no per-vertex attribute 'mask' (it has: hair_mask")
    assert not out.exists()
