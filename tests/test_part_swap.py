"""Part substitution: the donor's face / hands on the target, a blended seam; operator and files."""
import bpy
import numpy as np
import pytest

from shert_addon.blender.io import export_objects, reset_scene
from shert_addon.blender.material import make_texture_material, scan_texture
from shert_addon.blender.mesh import mesh_arrays, new_mesh_object
from shert_addon.core import part_swap
from shert_addon.services import part_swap as swap_service
from shert_addon.services import scene

RINGS = 4


def offsets(st, seed):
    """A smooth per-vertex offset field (N, 3), a few mm, different per seed."""
    rng = np.random.default_rng(seed)
    v = st.rest_vertices(st.body.default_shape())
    return 0.004 * np.sin(v @ rng.normal(scale=20.0, size=(3, 3)) + rng.uniform(0, 6, 3))


def fake_result(name, st, shape, offset, colour):
    """A result object as Register leaves it (rest vertices, tagged, bound to a rig, textured)."""
    rig = scene.add_body("anny", with_mesh=False)
    obj = new_mesh_object(name, st.rest_vertices(shape) + offset, st.faces, st.corner_uvs)
    obj.parent = rig
    obj[scene.RESULT_KEY] = True
    obj["shert_shape"] = [float(x) for x in shape]
    make_texture_material(obj, np.broadcast_to(np.float32(colour), (256, 256, 3)), f"{name}_texture")
    return obj


def test_weights_ramp_over_rings(anny_subtemplate):
    st = anny_subtemplate
    w = part_swap.part_weights(st.vertex_part, st.body.part_labels, ("face", "hands"), st.adjacency, RINGS)
    inside = np.isin(st.vertex_part, [st.body.part_labels.index(p) for p in ("face", "hand.L", "hand.R")])
    assert (w[inside] == 1).all() and 0 < (w > 0).sum() - inside.sum()
    levels = np.unique(w)
    assert len(levels) == RINGS + 2  # 0, the ramp, 1
    a = st.adjacency.tocoo()
    assert np.abs(w[a.row] - w[a.col]).max() <= 1.0 / (RINGS + 1) + 1e-6  # one step per ring: no jump
    with pytest.raises(part_swap.PartSwapError, match="choose from"):
        part_swap.part_weights(st.vertex_part, st.body.part_labels, ("tail",), st.adjacency)


def test_swap_operator_and_files(addon, anny_body, anny_subtemplate, tmp_path):
    st = anny_subtemplate
    shape_t, shape_d = anny_body.default_shape(), anny_body.default_shape() + 0.3
    off_t, off_d = offsets(st, 1), offsets(st, 2)
    target = fake_result("target", st, shape_t, off_t, (1.0, 0.0, 0.0))
    donor = fake_result("donor", st, shape_d, off_d, (0.0, 0.0, 1.0))
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    donor.select_set(True)
    target.select_set(True)
    bpy.context.view_layer.objects.active = target
    assert bpy.ops.shert.swap_parts(parts={"face"}, rings=RINGS) == {"FINISHED"}
    swapped = bpy.context.view_layer.objects.active
    assert swapped.name == "target_swap" and swapped.parent is target.parent
    got = mesh_arrays(swapped, world=False)["vertices"] - st.rest_vertices(shape_t)
    w = part_swap.part_weights(st.vertex_part, st.body.part_labels, ("face",), st.adjacency, RINGS)
    np.testing.assert_allclose(got[w == 1], off_d[w == 1], atol=1e-6)  # the donor's face detail
    np.testing.assert_allclose(got[w == 0], off_t[w == 0], atol=1e-6)  # the rest untouched
    ramp = (w > 0) & (w < 1)
    np.testing.assert_allclose(got[ramp], (1 - w[ramp, None]) * off_t[ramp] + w[ramp, None] * off_d[ramp], atol=1e-6)
    tex = scan_texture(swapped)["image"]
    assert (tex[..., 2] > 0.99).mean() > 0.001 and (tex[..., 0] > 0.99).mean() > 0.3  # face texels blue, rest red
    # nothing is swapped from a non-result, and nothing new is left behind
    plain = new_mesh_object("plain", st.rest_vertices(shape_t), st.faces)
    n = len(bpy.data.objects)
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    plain.select_set(True)
    target.select_set(True)
    bpy.context.view_layer.objects.active = target
    with pytest.raises(RuntimeError, match="registered SHERT result"):
        bpy.ops.shert.swap_parts()
    assert len(bpy.data.objects) == n

    # the command line's path: two result files in, one out
    for name, shape, off, colour in (("target", shape_t, off_t, (1, 0, 0)), ("donor", shape_d, off_d, (0, 0, 1))):
        reset_scene()  # a .blend result file holds one result (register --out X.blend)
        export_objects([fake_result(name, st, shape, off, colour).parent], tmp_path / f"{name[0]}.blend")
    report = swap_service.swap_parts_files(tmp_path / "t.blend", tmp_path / "d.blend", tmp_path / "out.blend",
                                           ("hands",), RINGS)
    assert report["texture_blended"] and report["parts"] == ["hands"]
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "out.blend"))
    results = [o for o in bpy.data.objects if o.get(scene.RESULT_KEY)]
    assert [o.name for o in results] == ["target"] and results[0]["shert_swapped"]["donor"] == "donor"
