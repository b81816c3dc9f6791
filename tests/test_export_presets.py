"""Export presets (unreal, unity, fbx-generic, gltf-web): each file is read back twice, raw
(FBX header and nodes through Blender's own FBX parser, GLB JSON) and through Blender's
importers, and checked for units, axes, skeleton, influences, texture and posing."""
import json
import struct

import bpy
import numpy as np
import pytest
from mathutils import Matrix
from scipy.spatial import cKDTree

from shert_addon.blender.export_presets import PRESETS
from shert_addon.blender.io import ExportFileError, reset_scene
from shert_addon.blender.mesh import mesh_arrays
from shert_addon.core.registration.pipeline import RegistrationResult
from shert_addon.devkit.subjects import random_params
from shert_addon.services import bodies, scene
from shert_addon.services.registration import Registered

MOVED_BONE = "upperarm01.L"


def make_result(body_kind="anny", smplx_path="", seed=3, texture=True, rig=None, params=None):
    """A result object made exactly as Register makes one, from the body's own posed
    sub-template standing in for a registration (no scan needed), on ``rig`` (default: a
    new armature posed by ``params``, default random). Returns (rig, result)."""
    body = bodies.get_body(body_kind, smplx_path)
    st = bodies.get_subtemplate(body)
    params = random_params(body, seed=seed, pose_scale=0.4) if params is None else params
    rig = scene.posed_body_rig(body_kind, smplx_path, params) if rig is None else rig
    rest = st.rest_vertices(params.shape)
    posed = st.pose(params.shape, params.pose).vertices
    none = np.zeros(st.n_vertices, bool)
    result = RegistrationResult(st, params, posed, rest, posed, np.zeros(st.n_vertices), none, none, 0.0, {})
    image = np.random.default_rng(seed).uniform(size=(64, 64, 3)).astype(np.float32) if texture else None
    obj = scene.make_result_object(Registered(result, image, "vertex_colors" if texture else "none"), rig, "subject",
                                   texture=scene.TextureOptions(64, enabled=texture))
    return rig, obj


@pytest.fixture(scope="module")
def lod(anny_body):
    """The base-resolution level of detail of an anny result (a result like any other, 12k
    vertices, so four exports stay fast), its rig moved and scaled in the world."""
    reset_scene()
    rig, obj = make_result()
    rig.matrix_world = Matrix.Translation((0.4, -0.2, 0.1)) @ Matrix.Scale(1000.0, 4)  # as if placed on a mm scan
    bpy.context.view_layer.update()
    lod2 = scene.make_lods(obj)[0]
    return rig, lod2


def test_results_and_lods_sit_on_a_placed_rig(anny_body):
    """A result made on a placed, turned and scaled armature (a fitted body on a mm or Y-up
    scan) and its levels of detail land on the armature: world = rig matrix @ posed."""
    reset_scene()
    placement = Matrix.Translation((0.4, -0.2, 0.1)) @ Matrix.Rotation(0.5, 4, "X") @ Matrix.Scale(1000.0, 4)
    body = bodies.get_body("anny")
    params = random_params(body, seed=3, pose_scale=0.4)
    rig = scene.posed_body_rig("anny", "", params)
    rig.matrix_world = placement
    bpy.context.view_layer.update()
    _, obj = make_result(rig=rig, params=params, texture=False)
    lods = scene.make_lods(obj)
    m = np.array(placement)
    posed = bodies.get_subtemplate(body).pose(params.shape, params.pose).vertices @ m[:3, :3].T + m[:3, 3]
    for o in (obj, *lods):
        got = mesh_arrays(o, world=True, evaluated=True)["vertices"]
        np.testing.assert_allclose(got, posed[: len(got)], atol=1e-3 * 1000.0 * 0.01)  # 0.01 mm at mm scale


def posed_in_rig_space(rig, obj) -> np.ndarray:
    world = mesh_arrays(obj, world=True, evaluated=True)["vertices"]
    inv = np.array(rig.matrix_world.inverted())
    return world @ inv[:3, :3].T + inv[:3, 3]


def rotate_bone_in_world(rig, bone: str, axis, angle: float) -> None:
    """Turn a pose bone by ``angle`` about the world ``axis`` through its head (the same
    motion whatever the bone's own axes, units or the rig's transform)."""
    pb = rig.pose.bones[bone]
    world = rig.matrix_world @ pb.matrix
    head = world.translation.copy()
    turn = Matrix.Translation(head) @ Matrix.Rotation(angle, 4, axis) @ Matrix.Translation(-head)
    pb.matrix = rig.matrix_world.inverted() @ turn @ world
    bpy.context.view_layer.update()


def fbx_header(path):
    """(GlobalSettings properties, [(model name, type, Lcl Scaling or None)], mesh vertex extent)."""
    from io_scene_fbx import parse_fbx

    root, _ = parse_fbx.parse(str(path))
    elems = {e.id: e for e in root.elems}
    props = next(e for e in elems[b"GlobalSettings"].elems if e.id == b"Properties70")
    settings = {p.props[0].decode(): p.props[4] for p in props.elems}
    models = []
    for m in (e for e in elems[b"Objects"].elems if e.id == b"Model"):
        p70 = [e for e in m.elems if e.id == b"Properties70"]
        values = {p.props[0].decode(): p.props[4:] for p in p70[0].elems} if p70 else {}
        models.append((m.props[1].split(b"\x00")[0].decode(), m.props[2].decode(), values.get("Lcl Scaling")))
    geometry = next(e for e in elems[b"Objects"].elems if e.id == b"Geometry" and e.props[2] == b"Mesh")
    vertices = np.array(next(e for e in geometry.elems if e.id == b"Vertices").props[0]).reshape(-1, 3)
    has_video = any(e.id == b"Video" and any(c.id == b"Content" and len(c.props[0]) > 1000 for c in e.elems)
                    for e in elems[b"Objects"].elems)
    return settings, models, np.ptp(vertices, axis=0), has_video


def glb_json(path) -> dict:
    data = path.read_bytes()
    length = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20: 20 + length])


def reimport(path):
    before = set(bpy.data.objects)
    if path.suffix == ".glb":
        bpy.ops.import_scene.gltf(filepath=str(path), disable_bone_shape=True)
    else:
        bpy.ops.import_scene.fbx(filepath=str(path))
    new = [o for o in bpy.data.objects if o not in before]
    return new, next(o for o in new if o.type == "MESH"), next(o for o in new if o.type == "ARMATURE")


def influences(obj, rig) -> tuple[int, float]:
    """(max bone weights on a vertex, worst |sum - 1|) of a mesh's deform groups."""
    bones = {b.name for b in rig.data.bones}
    deform = np.array([g.name in bones for g in obj.vertex_groups])
    counts, worst = 0, 0.0
    for v in obj.data.vertices:  # test-side check, 12k vertices
        w = [g.weight for g in v.groups if deform[g.group] and g.weight > 0]
        counts = max(counts, len(w))
        worst = max(worst, abs(sum(w) - 1.0))
    return counts, worst


@pytest.mark.parametrize("name", list(PRESETS))
def test_preset_file_reimports_at_engine_scale_with_its_rig(lod, name, anny_body, tmp_path):
    rig, obj = lod
    preset = PRESETS[name]
    path = tmp_path / f"body{preset.suffix}"
    posed = posed_in_rig_space(rig, obj)
    height = np.ptp(posed[:, 2])
    names_before = {o.name for o in bpy.data.objects}
    scene.export_result(obj, path, name)
    assert {o.name for o in bpy.data.objects} == names_before  # the temporary copy is gone, names restored
    assert rig.matrix_world.to_scale()[0] == pytest.approx(1000.0)  # the user's rig untouched

    # the file itself: units, up axis, node scales, texture inside
    if preset.suffix == ".fbx":
        settings, models, extent, has_video = fbx_header(path)
        assert settings["UnitScaleFactor"] == pytest.approx(100.0 / preset.units_per_metre)
        assert settings["UpAxis"] == (2 if preset.up == "Z" else 1)
        assert has_video  # texture embedded
        model_types = [t for _, t, _ in models]
        assert model_types.count("LimbNode") == anny_body.n_bones  # no leaf bones added
        if name == "unreal":  # centimetres in the data, every node at scale 1
            assert all(s is None or np.allclose(s, 1.0) for _, _, s in models)
            rest = np.array([v.co for v in obj.data.vertices])
            assert extent == pytest.approx(100.0 * np.ptp(rest, axis=0), rel=1e-4)
    else:
        doc = glb_json(path)
        prim = doc["meshes"][0]["primitives"][0]
        assert "JOINTS_0" in prim["attributes"] and "JOINTS_1" not in prim["attributes"]
        assert doc["images"] and "bufferView" in doc["images"][0]  # texture inside the GLB
        assert len(doc["skins"][0]["joints"]) == anny_body.n_bones
        names = [t for t in doc["meshes"][0].get("extras", {}).get("targetNames", [])]
        assert "weight max" in names

    # Blender's importer: height in metres, skeleton, influences, then posing
    new, mesh_obj, rig2 = reimport(path)
    try:
        got = mesh_arrays(mesh_obj, world=True, evaluated=True)["vertices"]
        assert np.ptp(got[:, 2]) == pytest.approx(height, abs=2e-3)
        assert len(rig2.data.bones) == anny_body.n_bones
        parents = {b.name: b.parent.name if b.parent else None for b in rig2.data.bones}
        for j, bone in enumerate(anny_body.bone_names):
            p = anny_body.parents[j]
            assert parents[bone] == (anny_body.bone_names[p] if p >= 0 else None)
        count, worst = influences(mesh_obj, rig2)
        assert count <= preset.max_influences and worst < 2e-3
        if preset.suffix == ".fbx":  # bone axes kept (+Y along the bone, towards its child)
            m1 = np.array([np.array(rig.data.bones[b].matrix_local)[:3, 1] for b in anny_body.bone_names])
            m2 = np.array([np.array((rig2.matrix_world @ rig2.data.bones[b].matrix_local).to_3x3().normalized())[:, 1]
                           for b in anny_body.bone_names])
            assert np.degrees(np.arccos(np.clip((m1 * m2).sum(1), -1, 1))).max() < 1.0
        # same surface, and the same motion when one bone turns by the same world rotation
        d, near = cKDTree(posed).query(got)  # in the armature's frame: the export drops the rig's placement
        assert np.median(d) < 2e-4 and d.max() < 6e-3  # 4-weight presets drop the smallest weights
        rotate_bone_in_world(rig2, MOVED_BONE, (0.0, 1.0, 0.0), 0.6)
        saved = rig.pose.bones[MOVED_BONE].matrix.copy()
        rotate_bone_in_world(rig, MOVED_BONE, (0.0, 1.0, 0.0), 0.6)
        moved = posed_in_rig_space(rig, obj)
        rig.pose.bones[MOVED_BONE].matrix = saved
        bpy.context.view_layer.update()
        moved2 = mesh_arrays(mesh_obj, world=True, evaluated=True)["vertices"]
        motion, motion2 = moved[near] - posed[near], moved2 - got
        assert np.abs(motion).max() > 0.05  # the arm did move
        err = np.linalg.norm(motion2 - motion, axis=1)
        assert np.median(err) < 2e-4 and np.percentile(err, 99) < 6e-3
    finally:
        bpy.data.batch_remove(new)


def test_preset_refuses_the_wrong_suffix_and_writes_nothing(lod, tmp_path):
    rig, obj = lod
    with pytest.raises(ExportFileError, match="writes .fbx"):
        scene.export_result(obj, tmp_path / "body.glb", "unreal")
    with pytest.raises(ExportFileError, match="unknown export preset"):
        scene.export_result(obj, tmp_path / "body.fbx", "godot")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("name", ["unreal", "gltf-web"])
def test_preset_carries_the_armature_action(lod, name, tmp_path):
    """An Action (Apply Motion) goes along, scaled with the rig (Unreal: cm), one take."""
    from shert_addon.blender.action import pose_action

    rig, obj = lod
    body = bodies.body_of_rig(rig)
    saved = arm_pose(rig, body)
    rot = np.zeros((4, body.n_bones, 3))
    rot[:, body.bone_index(MOVED_BONE), 1] = np.linspace(0.0, 1.0, 4)
    move = np.stack([np.linspace(0.0, 0.3, 4), np.zeros(4), np.zeros(4)], axis=1)
    action = pose_action(rig, rot, move, 30, "walk")
    try:
        bpy.context.scene.frame_set(4)
        want = posed_in_rig_space(rig, obj)
        path = tmp_path / f"walk{PRESETS[name].suffix}"
        actions = set(bpy.data.actions)
        scene.export_result(obj, path, name)
        assert set(bpy.data.actions) == actions and bpy.context.scene.frame_start == 1  # copy removed, range back
        new, mesh_obj, rig2 = reimport(path)
        assert rig2.animation_data is not None and rig2.animation_data.action is not None
        bpy.context.scene.frame_set(4)
        got = mesh_arrays(mesh_obj, world=True, evaluated=True)["vertices"]
        d, _ = cKDTree(want).query(got)
        assert np.median(d) < 2e-4 and d.max() < 0.02  # gltf-web: 4 weights on a raised arm
        bpy.data.batch_remove(new + [a for a in bpy.data.actions if a is not action])
    finally:
        rig.animation_data.action = None
        bpy.data.actions.remove(action)
        from shert_addon.blender.armature import set_pose

        set_pose(rig, saved, body.bone_names)


def arm_pose(rig, body):
    from shert_addon.blender.armature import get_pose

    return get_pose(rig, body.bone_names)


def test_ui_preset_items_are_the_presets():
    from shert_addon.ui.op_lod_export import PRESET_ITEMS

    assert [i[0] for i in PRESET_ITEMS[1:]] == list(PRESETS)


def test_export_command_writes_the_preset_file_or_nothing(lod, tmp_path, capsys):
    """Last in the module: the command opens the saved file in place of the scene."""
    from shert_addon import cli

    name = lod[1].name
    blend = tmp_path / "result.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)
    out = tmp_path / "body.fbx"
    assert cli.run(["export", str(blend), "--out", str(tmp_path / "body.glb"), "--preset", "unity"]) == 2
    assert cli.run(["export", str(blend), "--out", str(out), "--preset", "unity", "--object", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert [l for l in err if l.startswith("shert: error:")] == [
        "shert: error: preset unity writes .fbx files: name the output body.fbx",
        "shert: error: no SHERT result named 'nope' in the file"]
    assert not out.exists() and not (tmp_path / "body.glb").exists()
    assert cli.run(["export", str(blend), "--out", str(out), "--preset", "unity", "--object", name]) == 0
    text = capsys.readouterr().out  # (capsys also catches the exporter's prints, which the CLI sends to fd 2)
    report = json.loads(text[text.index('{\n "out"'):])
    assert report["max_influences"] == 4 and report["object"] == name and "weight max" in report["shape_keys"]
    assert out.is_file() and fbx_header(out)[0]["UnitScaleFactor"] == pytest.approx(100.0)
    assert cli.run(["export", str(blend), "--out", str(out), "--preset", "unity", "--object", name]) == 2  # exists
