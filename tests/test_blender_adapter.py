"""Tests of the Blender adapter (shert_addon/blender/) with the bpy module, headless."""
import base64
import json
import struct

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from shert_addon.blender import armature as ba  # noqa: E402
from shert_addon.blender import io as bio  # noqa: E402
from shert_addon.blender import mesh as bm  # noqa: E402
from shert_addon.blender import render as br  # noqa: E402
from shert_addon.core.body import lbs  # noqa: E402
from shert_addon.core.body.anny import AnnyBody  # noqa: E402
from shert_addon.core.body.base import Pose  # noqa: E402


def scene_counts():
    """Data-block counts (the render engine's own 'Render Result' image aside)."""
    counts = {name: len(getattr(bpy.data, name)) for name in ("objects", "meshes", "materials", "collections",
                                                              "armatures", "scenes", "cameras", "lights", "worlds")}
    counts["images"] = sum(img.type != "RENDER_RESULT" for img in bpy.data.images)
    return counts


@pytest.fixture(scope="module")
def scene():
    bio.reset_scene()
    assert len(bpy.data.objects) == 0
    yield
    bio.reset_scene()


@pytest.fixture(scope="module")
def rig(scene):
    """The anny base body as a mesh with exact vertex groups, bound to its armature."""
    body = AnnyBody()
    shape = body.default_shape()
    frames = body.rest_frames(shape)
    obj = bm.new_mesh_object("body", body.rest_vertices(shape), body.faces, body.corner_uvs)
    bm.set_vertex_groups(obj, body.bone_names, body.skin_indices, body.skin_weights, quantize=None)
    arm = ba.new_armature("rig", body.bone_names, body.parents, frames, body.bone_lengths(frames))
    ba.bind_mesh(obj, arm)
    return dict(body=body, shape=shape, frames=frames, mesh=obj, arm=arm)


def random_pose(n_bones, seed=0):
    rng = np.random.default_rng(seed)
    return Pose(rng.normal(scale=0.3, size=(n_bones, 3)), np.array([0.12, -0.2, 0.31]))


# ---------------------------------------------------------------- armature

def test_armature_rest_matrices_equal_frames(rig):
    rest = ba.rest_matrices(rig["arm"])
    frames, lengths = rig["frames"], rig["body"].bone_lengths(rig["frames"])
    err = np.abs(rest - frames).max(axis=(1, 2))
    # Blender keeps head, tail and roll in float32 and rebuilds the matrix from them: the
    # Y axis carries ~1e-7 * |tail| / length of rounding (short toe bones far from the
    # origin), and the roll math loses ~1e-7 / (1 + y) for bones pointing near -Y.
    extent = np.linalg.norm(frames[:, :3, 3], axis=1) + lengths
    tolerance = 2.5e-7 * (1.0 + extent / lengths) + 2.5e-7 / np.maximum(1.0 + frames[:, 1, 1], 1e-3)
    assert np.all(err < tolerance), np.max(err / tolerance)
    assert np.median(err) < 1e-6 and err.max() < 2e-5
    assert [b.name for b in rig["arm"].data.bones] == rig["body"].bone_names
    assert all(not b.use_connect for b in rig["arm"].data.bones)
    assert bpy.context.mode == "OBJECT"


def test_posing_parity_with_core(rig):
    body, pose = rig["body"], random_pose(rig["body"].n_bones)
    ba.set_pose(rig["arm"], pose)
    got = bm.mesh_arrays(rig["mesh"], evaluated=True)["vertices"]
    ref = body.pose(rig["shape"], pose).vertices
    assert np.abs(got - ref).max() < 1e-5
    rest = bm.mesh_arrays(rig["mesh"], evaluated=False)["vertices"]
    assert np.abs(rest - body.rest_vertices(rig["shape"])).max() < 1e-6  # original data untouched


def test_default_quantised_weights_stay_close(rig):
    body, pose = rig["body"], random_pose(rig["body"].n_bones, seed=1)
    other = bm.new_mesh_object("body q", body.rest_vertices(rig["shape"]), body.faces)
    try:
        bm.set_vertex_groups(other, body.bone_names, body.skin_indices, body.skin_weights)
        ba.bind_mesh(other, rig["arm"])
        ba.set_pose(rig["arm"], pose)
        got = bm.mesh_arrays(other, evaluated=True)["vertices"]
        assert np.abs(got - body.pose(rig["shape"], pose).vertices).max() < 1e-4
    finally:
        me = other.data
        bpy.data.objects.remove(other)
        bpy.data.meshes.remove(me)


def test_pose_round_trip(rig):
    pose = random_pose(rig["body"].n_bones, seed=2)
    ba.set_pose(rig["arm"], pose)
    back = ba.get_pose(rig["arm"])
    assert np.abs(lbs.rotvec_to_matrix(back.rotations) - pose.matrices()).max() < 1e-6
    assert np.abs(back.translation - pose.translation).max() < 1e-6
    assert all(pb.rotation_mode == "QUATERNION" for pb in rig["arm"].pose.bones)


def test_bind_keeps_world_placement_and_follows_armature(scene):
    frames = np.tile(np.eye(4), (2, 1, 1))
    frames[:, :3, :3] = lbs.rotvec_to_matrix(np.array([np.pi / 2, 0.0, 0.0]))  # bones point up +Z
    frames[1, :3, 3] = (0.0, 0.0, 1.0)
    arm = ba.new_armature("small rig", ["a", "b"], [-1, 0], frames, [1.0, 0.5])
    arm.location = (1.0, 2.0, 3.0)
    verts = np.array([[0.0, 0.0, 0.5], [0.1, 0.0, 1.5], [0.0, 0.1, 1.2]])
    obj = bm.new_mesh_object("small", verts, [[0, 1, 2]])
    obj.location = (1.0, 2.0, 3.0)
    bm.set_vertex_groups(obj, ["a", "b"], np.array([[0, 1], [1, 0], [0, 1]]),
                         np.array([[1.0, 0.0], [1.0, 0.0], [0.5, 0.5]]))
    bpy.context.view_layer.update()
    before = np.array(obj.matrix_world)
    mod = ba.bind_mesh(obj, arm)
    bpy.context.view_layer.update()
    assert np.allclose(np.array(obj.matrix_world), before)
    assert obj.parent == arm and mod.object == arm and not mod.use_bone_envelopes and not mod.use_deform_preserve_volume
    pose = Pose(np.array([[0.0, 0.0, 0.4], [0.3, 0.0, 0.0]]), np.array([0.05, -0.1, 0.2]))
    ba.set_pose(arm, pose)
    _, skinning = lbs.forward_kinematics(frames, np.array([-1, 0]), pose.rotations, pose.translation)
    ref = lbs.skin_vertices(verts, np.array([[0, 1], [1, 0], [0, 1]]),
                            np.array([[1.0, 0.0], [1.0, 0.0], [0.5, 0.5]]), skinning) + (1.0, 2.0, 3.0)
    assert np.abs(bm.mesh_arrays(obj, evaluated=True)["vertices"] - ref).max() < 1e-5
    assert np.allclose(ba.get_pose(arm).translation, pose.translation, atol=1e-6)


# ---------------------------------------------------------------- mesh

def test_mesh_round_trip(scene):
    rng = np.random.default_rng(3)
    verts = rng.normal(size=(40, 3))
    faces = np.array([rng.choice(40, 3, replace=False) for _ in range(60)])
    uvs = rng.random((60, 3, 2)).astype(np.float32)
    obj = bm.new_mesh_object("rt", verts, faces, uvs)
    obj.location = (0.0, 0.0, 2.0)
    bpy.context.view_layer.update()
    local = bm.mesh_arrays(obj, world=False)
    assert np.abs(local["vertices"] - verts).max() < 1e-6
    assert np.array_equal(local["faces"], faces) and local["faces"].dtype == np.int32
    assert np.array_equal(local["corner_uvs"], uvs)
    assert local["vertex_colors"] is None
    world = bm.mesh_arrays(obj, world=True)
    assert np.abs(world["vertices"] - (verts + (0, 0, 2))).max() < 1e-6
    colours = rng.random((40, 3))
    bm.set_vertex_colors(obj, colours)
    assert np.abs(bm.mesh_arrays(obj)["vertex_colors"][:, :3] - colours).max() < 1e-3
    with pytest.raises(ValueError):
        bm.new_mesh_object("bad", verts, faces + 40)


def test_point_attribute_and_vertex_groups(scene):
    verts = np.random.default_rng(4).normal(size=(6, 3))
    obj = bm.new_mesh_object("attr", verts, [[0, 1, 2], [3, 4, 5]])
    mask = np.array([True, False, True, True, False, False])
    bm.set_point_attribute(obj, "hole", mask, vertex_group="hole mask")
    got = np.zeros(6, dtype=bool)
    obj.data.attributes["hole"].data.foreach_get("value", got)
    assert np.array_equal(got, mask) and obj.data.attributes["hole"].domain == "POINT"
    values = np.linspace(0.0, 1.0, 6)
    bm.set_point_attribute(obj, "hole", values)  # replaces
    got = np.zeros(6, dtype=np.float32)
    obj.data.attributes["hole"].data.foreach_get("value", got)
    assert np.allclose(got, values)
    vg = obj.vertex_groups["hole mask"]
    assert sorted(v.index for v in obj.data.vertices for g in v.groups if g.group == vg.index) == [0, 2, 3]
    with pytest.raises(ValueError, match="vertex group name"):  # one namespace in Blender 5
        bm.set_point_attribute(obj, "hole mask", values)
    # repeated bone entries of a vertex add up; weights are quantised; zero weights left out
    bm.set_vertex_groups(obj, ["x", "y"], np.array([[0, 0]] * 3 + [[1, 0]] * 3),
                         np.array([[0.3, 0.2], [0.123456, 0.0], [1.0, 0.0], [0.5, 0.5], [0.0, 0.0], [1.0, 0.0]]))
    weights = {(v.index, obj.vertex_groups[g.group].name): g.weight for v in obj.data.vertices for g in v.groups}
    assert weights[(0, "x")] == pytest.approx(0.5, abs=1e-6)
    assert weights[(1, "x")] == pytest.approx(0.1235, abs=1e-6)
    assert weights[(3, "y")] == pytest.approx(0.5) and weights[(3, "x")] == pytest.approx(0.5)
    assert (4, "x") not in weights and (4, "y") not in weights


# ---------------------------------------------------------------- import

BOX_V = np.array([[x, y, z] for x in (0.5, 1.5) for y in (-1.0, 1.0) for z in (2.0, 5.0)], dtype=np.float64)
BOX_F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # (x, y, z) -> (x, -z, y)


def canonical(vertices, faces):
    """Triangles as sorted rows of corner coordinates, each rolled to start at its smallest corner."""
    t = np.round(np.asarray(vertices)[np.asarray(faces)], 5)
    first = np.lexsort((t[..., 2], t[..., 1], t[..., 0]), axis=-1)[:, 0]
    t = t[np.arange(len(t))[:, None], (first[:, None] + np.arange(3)) % 3].reshape(len(t), 9)
    return t[np.lexsort(t.T[::-1])]


def write_obj(path, v, f):
    lines = [f"v {a} {b} {c}" for a, b, c in v] + ["vt 0 0", "vt 1 0", "vt 0 1"]
    lines += [f"f {a + 1}/1 {b + 1}/2 {c + 1}/3" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def write_ply(path, v, f):
    head = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x", "property float y",
            "property float z", "property uchar red", "property uchar green", "property uchar blue",
            f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    body = [f"{a} {b} {c} 255 0 {i * 30}" for i, (a, b, c) in enumerate(v)] + [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_text("\n".join(head + body) + "\n")


def write_stl(path, v, f):
    out = ["solid box"]
    for tri in v[f]:
        out += ["facet normal 0 0 0", "outer loop"] + [f"vertex {a} {b} {c}" for a, b, c in tri]
        out += ["endloop", "endfacet"]
    path.write_text("\n".join(out + ["endsolid box"]) + "\n")


def write_gltf(path, v, f, binary):
    idx, pos = f.astype("<u4").tobytes(), v.astype("<f4").tobytes()
    blob = idx + pos
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 1}, "indices": 0}]}],
           "buffers": [{"byteLength": len(blob)}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(idx), "target": 34963},
                           {"buffer": 0, "byteOffset": len(idx), "byteLength": len(pos), "target": 34962}],
           "accessors": [{"bufferView": 0, "componentType": 5125, "count": int(f.size), "type": "SCALAR"},
                         {"bufferView": 1, "componentType": 5126, "count": len(v), "type": "VEC3",
                          "min": v.min(0).tolist(), "max": v.max(0).tolist()}]}
    if not binary:
        doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
        path.write_text(json.dumps(doc))
        return
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    blob += b"\0" * (-len(blob) % 4)
    chunks = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(blob), b"BIN\0") + blob
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks)


WRITERS = {"obj": write_obj, "ply": write_ply, "stl": write_stl,
           "glb": lambda p, v, f: write_gltf(p, v, f, True), "gltf": lambda p, v, f: write_gltf(p, v, f, False)}


@pytest.mark.parametrize("ext", sorted(WRITERS))
def test_import_round_trip(scene, tmp_path, ext):
    path = tmp_path / f"box.{ext}"
    WRITERS[ext](path, BOX_V, BOX_F)
    before = scene_counts()
    got = bio.import_mesh_file(path)
    assert scene_counts() == before
    assert got["vertices"].dtype == np.float64 and got["faces"].shape[1] == 3
    np.testing.assert_allclose(canonical(got["vertices"], got["faces"]), canonical(BOX_V, BOX_F), atol=1e-6)
    if ext == "obj":
        assert got["corner_uvs"] is not None and np.allclose(got["corner_uvs"][0], [[0, 0], [1, 0], [0, 1]])
    if ext == "ply":
        order = np.argsort(np.lexsort(got["vertices"].T[::-1]))  # both vertex lists in lexicographic order
        ref = np.argsort(np.lexsort(BOX_V.T[::-1]))
        colours = np.empty((8, 4))
        colours[order] = got["vertex_colors"]
        assert np.allclose(colours[ref][:, :3], np.c_[np.ones(8), np.zeros(8), np.arange(8) * 30 / 255], atol=2e-3)
    if ext in ("obj", "glb", "gltf"):  # importer defaults: the file's Y up becomes Z up
        converted = bio.import_mesh_file(path, file_axes=False)
        np.testing.assert_allclose(canonical(converted["vertices"], converted["faces"]),
                                   canonical(BOX_V @ Y_UP_TO_Z_UP.T, BOX_F), atol=1e-6)


@pytest.mark.parametrize("name, content, message", [
    ("missing.obj", None, "not found"),
    ("notes.txt", "hello", "unsupported scan format '.txt'"),
    ("empty.obj", "", "empty.obj is empty"),
    ("nothing.obj", "# no geometry\n", "contains no mesh"),
    ("points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces (a point cloud?)"),
    ("broken.ply", "not a ply file", "broken.ply is named .ply but holds a text file (not PLY)"),
    ("broken.glb", "not a glb file", "broken.glb is named .glb but holds a text file (not GLB)"),
])
def test_import_errors(scene, tmp_path, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    before = scene_counts()
    with pytest.raises(bio.ScanFileError) as info:
        bio.import_mesh_file(path)
    assert message in str(info.value) and "\n" not in str(info.value)
    assert isinstance(info.value, ValueError)
    assert scene_counts() == before


# ---------------------------------------------------------------- export

@pytest.mark.parametrize("ext", ["obj", "glb", "gltf"])
def test_export_round_trip(scene, tmp_path, ext):
    obj = bm.new_mesh_object("export box", BOX_V, BOX_F, np.random.default_rng(5).random((12, 3, 2)))
    try:
        out = bio.export_objects([obj], tmp_path / f"box.{ext}")
        assert out.is_file() and out.stat().st_size > 0
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary leftovers
        got = bio.import_mesh_file(out, file_axes=False)  # exporters write Y up; undo it
        np.testing.assert_allclose(canonical(got["vertices"], got["faces"]), canonical(BOX_V, BOX_F), atol=1e-5)
    finally:
        me = obj.data
        bpy.data.objects.remove(obj)
        bpy.data.meshes.remove(me)


def test_export_rig_formats(rig, tmp_path):
    ba.set_pose(rig["arm"], Pose.zero(rig["body"].n_bones))
    selected = sorted(o.name for o in bpy.context.selected_objects)
    for ext in ("glb", "fbx", "blend"):
        out = bio.export_objects([rig["arm"]], tmp_path / f"result.{ext}")
        assert out.is_file() and out.stat().st_size > 10000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.blend", "result.fbx", "result.glb"]
    assert sorted(o.name for o in bpy.context.selected_objects) == selected
    assert not bpy.data.filepath  # the open file kept its own (empty) path
    rest = rig["body"].rest_vertices(rig["shape"])
    back = bio.import_mesh_file(tmp_path / "result.glb", file_axes=False)  # skinned glTF, Y up undone
    assert np.abs(back["vertices"].min(0) - rest.min(0)).max() < 1e-5
    assert np.abs(back["vertices"].max(0) - rest.max(0)).max() < 1e-5
    with bpy.data.libraries.load(str(tmp_path / "result.blend")) as (data_from, _):
        assert {"body", "rig"} <= set(data_from.objects)
    with pytest.raises(bio.ExportFileError, match="cannot export to '.txt'"):
        bio.export_objects([rig["arm"]], tmp_path / "result.txt")


# ---------------------------------------------------------------- render

def test_preview_render(rig, tmp_path):
    body = rig["body"]
    rest = body.rest_vertices(rig["shape"])
    scan = bm.new_mesh_object("scan", rest + 0.005, body.faces)
    mask = rest[:, 2] > 0.3
    colours = np.where(mask[:, None], [0.9, 0.1, 0.1], [0.2, 0.4, 0.9])
    before = scene_counts()
    seconds = br.render_preview(tmp_path / "preview.png", [(scan, (0.7, 0.7, 0.7)), (rig["mesh"], None),
                                                           (rig["mesh"], colours)])
    assert scene_counts() == before and bpy.context.scene.name == "Scene"
    assert seconds > 0
    img = bpy.data.images.load(str(tmp_path / "preview.png"))
    try:
        assert tuple(img.size) == (1200, 800)
        px = np.empty(len(img.pixels), dtype=np.float32)
        img.pixels.foreach_get(px)
        rgb = px.reshape(-1, 4)[:, :3]
    finally:
        bpy.data.images.remove(img)
    background = rgb[0]
    assert np.mean(np.abs(rgb - background).sum(axis=1) > 0.05) > 0.05  # something was drawn
    reddish = (rgb[:, 0] > 0.5) & (rgb[:, 1] < 0.3) & (rgb[:, 2] < 0.3)
    bluish = (rgb[:, 2] > 0.4) & (rgb[:, 0] < 0.3)
    assert reddish.sum() > 500 and bluish.sum() > 500  # the mask colours show


def test_skinned_template_mesh_is_built_once_and_cached_exactly(scene, tmp_path, monkeypatch):
    """Result meshes copy one skinned template mesh: built with exact weights, then reused
    from memory, then (after Blender forgot it) from the .blend cache, same weights."""
    from types import SimpleNamespace

    from shert_addon.blender.result import skinned_template_mesh

    monkeypatch.setenv("SHERT_CACHE_DIR", str(tmp_path))
    st = SimpleNamespace(n_vertices=4, faces=np.array([[0, 1, 2], [0, 2, 3]]),
                         corner_uvs=np.arange(12, dtype=np.float32).reshape(2, 3, 2) / 12,
                         skin_indices=np.array([[0, 1], [1, 0], [0, 1], [1, 1]]),
                         skin_weights=np.array([[0.3, 0.7], [1.0, 0.0], [0.123456, 0.876544], [0.25, 0.5]]),
                         body=SimpleNamespace(bone_names=["a", "b"]))

    def weights(me):
        obj = bpy.data.objects.new("probe", me)
        out = {(v.index, obj.vertex_groups[g.group].name): g.weight for v in me.vertices for g in v.groups}
        bpy.data.objects.remove(obj)
        return out

    expected = {(0, "a"): np.float32(0.3), (0, "b"): np.float32(0.7), (1, "b"): 1.0, (2, "a"): np.float32(0.123456),
                (2, "b"): np.float32(0.876544), (3, "b"): 0.75}
    built = skinned_template_mesh(st)
    assert skinned_template_mesh(st) == built and built.users == 0
    got = weights(built)
    assert got == expected and len(built.uv_layers) == 1
    bpy.data.meshes.remove(built)
    assert len(list(tmp_path.glob("skinned_*.blend"))) == 1
    assert weights(skinned_template_mesh(st)) == got
