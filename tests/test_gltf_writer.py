"""Our own glTF / GLB writer (``core.outputs.gltf_writer``): the file passes our checker,
skins in numpy as core LBS does, and Blender's importer reads it back posed as the core
poses it, posed again after import as core LBS and Blender's exporter's file, with its
UVs, texture, morph targets and the kept garment. Small data: the anny base mesh.

Blender's importer makes its own rest pose and bind from the file (bones re-oriented, the
mesh and its shape keys stored neither at the file's rest nor at its pose), for our file and
Blender's exporter's alike: so the imported pose is compared with core LBS, and a new pose
after import (each bone's pose moved by ``D_j = world2_j world_j^-1``) and the shape keys
between our file and Blender's exporter's."""
from __future__ import annotations

import json

import bpy
import numpy as np
import pytest

from shert_addon.blender import armature as arm
from shert_addon.blender import mesh as bmesh
from shert_addon.blender.io import ExportFileError, export_objects, import_objects, reset_scene
from shert_addon.blender.material import image_pixels, make_texture_material
from shert_addon.blender.shape_keys import set_shape_keys
from shert_addon.core.body import Pose, lbs
from shert_addon.core.body.shape_targets import model_targets
from shert_addon.core.inputs.gltf_file import check_gltf_file, read_gltf
from shert_addon.core.outputs.gltf_writer import (Y_UP, MeshPart, Skeleton, gltf_document, influence_sets,
                                                  split_vertices)

POSE_TOL_M = 2e-5  # float32 positions, weights and matrices of a 1.7 m body: ~1e-6 m typical
BLENDER_TOL_M = 1e-4  # Blender's exporter's file against core LBS (its own float32 rounding of 9 weights)


def _garment(body, rest, skin_i, skin_w):
    """A skirt-like piece of the body (faces below the hips), compacted, with colours."""
    keep = rest[body.faces].mean(axis=1)[:, 2] < np.percentile(rest[:, 2], 45)
    used = np.unique(body.faces[keep])
    index = np.full(len(rest), -1)
    index[used] = np.arange(len(used))
    colors = np.random.default_rng(3).random((len(used), 4))
    colors[:, 3] = 1.0
    return dict(rest=rest[used] * 1.02, faces=index[body.faces[keep]], skin_i=skin_i[used], skin_w=skin_w[used],
                colors=colors)


@pytest.fixture(scope="module")
def case(anny_body):
    """The content (skeleton, parts) and the same as Blender objects in the scene."""
    body = anny_body
    shape = body.default_shape()
    rng = np.random.default_rng(7)
    pose = Pose(rng.normal(0, 0.15, (body.n_bones, 3)), np.array([0.05, -0.02, 0.9]))
    frames = body.rest_frames(shape)
    world, skinning = lbs.forward_kinematics(frames, body.parents, pose.matrices(), pose.translation)
    rest = body.rest_vertices(shape)
    texture = rng.random((32, 48, 3)).astype(np.float32)
    morphs = [(t.name, t.offsets, t.value) for t in model_targets(body, shape)][:2]
    g = _garment(body, rest, body.skin_indices, body.skin_weights)
    skeleton = Skeleton("Body", list(body.bone_names), np.asarray(body.parents), frames, world)
    parts = [MeshPart("r_shert", rest, body.faces, body.skin_indices, body.skin_weights, corner_uvs=body.corner_uvs,
                      morphs=morphs, material="r_shert_texture", texture=texture),
             MeshPart("r_shert_garment", g["rest"], g["faces"], g["skin_i"], g["skin_w"], colors=g["colors"],
                      material="r_shert_garment")]
    reset_scene()
    rig = arm.new_armature("Body", body.bone_names, body.parents, frames, body.bone_lengths(frames))
    arm.set_pose(rig, pose, body.bone_names)
    obj = bmesh.new_mesh_object("r_shert", rest, body.faces, body.corner_uvs)
    bmesh.set_vertex_groups(obj, body.bone_names, body.skin_indices, body.skin_weights, quantize=None)
    arm.bind_mesh(obj, rig)
    set_shape_keys(obj, [(name, off, 0.0, 1.0, w) for name, off, w in morphs])
    make_texture_material(obj, texture, "r_shert_texture")
    gob = bmesh.new_mesh_object("r_shert_garment", g["rest"], g["faces"])
    bmesh.set_vertex_groups(gob, body.bone_names, g["skin_i"], g["skin_w"], quantize=None)
    bmesh.set_vertex_colors(gob, g["colors"].astype(np.float32), "Color")
    arm.bind_mesh(gob, rig)
    posed = lbs.skin_vertices(rest, body.skin_indices, body.skin_weights, skinning)
    garment_posed = lbs.skin_vertices(g["rest"], g["skin_i"], g["skin_w"], skinning)
    return dict(body=body, rig=rig, skeleton=skeleton, parts=parts, pose=pose, frames=frames, posed=posed,
                skinning=skinning, world=world,
                garment=g, garment_posed=garment_posed, texture=texture, morphs=morphs)


@pytest.fixture(scope="module")
def files(case, tmp_path_factory):
    """The scene written by our writer (.glb and .gltf) and by Blender's exporter (.glb)."""
    d = tmp_path_factory.mktemp("gltf_writer")
    content = (case["skeleton"], case["parts"])
    out = {"ours": export_objects([case["rig"]], d / "ours.glb", content=content),
           "ours_gltf": export_objects([case["rig"]], d / "ours.gltf", content=content),
           "blender": export_objects([case["rig"]], d / "blender.glb")}
    return out


def _file_skinning(path):
    """Each mesh's vertices skinned in numpy from the file alone (node TRS hierarchy, inverse
    bind matrices, JOINTS_n / WEIGHTS_n), in the file's Y-up frame: {mesh name: (V, 3)}."""
    from shert_addon.core.inputs.gltf_file import _Buffers, _values

    gltf, binary = read_gltf(path)
    buffers = _Buffers(path, gltf, binary)

    def values(i):
        return _values(path, gltf, buffers, gltf["accessors"][i], "test")

    nodes = gltf["nodes"]
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    local = []
    for n in nodes:
        m = np.eye(4)
        x, y, z, w = n.get("rotation", [0, 0, 0, 1])
        m[:3, :3] = _quat_matrix(w, x, y, z)
        m[:3, 3] = n.get("translation", [0, 0, 0])
        local.append(m)

    def world(i):
        return local[i] if i not in parent else world(parent[i]) @ local[i]

    skin = gltf["skins"][0]
    ibm = values(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    joint_mats = np.stack([world(j) @ ibm[k] for k, j in enumerate(skin["joints"])])
    out = {}
    for mesh in gltf["meshes"]:
        attrs = mesh["primitives"][0]["attributes"]
        pos = values(attrs["POSITION"]).astype(np.float64)
        sets = sorted(k for k in attrs if k.startswith("JOINTS_"))
        joints = np.concatenate([values(attrs[k]) for k in sets], axis=1).astype(np.int64)
        weights = np.concatenate([values(attrs[k.replace("JOINTS", "WEIGHTS")]) for k in sets], axis=1)
        out[mesh["name"]] = lbs.skin_vertices(pos, joints, weights, joint_mats)
    return gltf, out


def _quat_matrix(w, x, y, z):
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_the_file_passes_our_checker_and_skins_as_core_lbs(case, files):
    for key in ("ours", "ours_gltf"):
        check_gltf_file(files[key])
    gltf, skinned = _file_skinning(files["ours"])
    prim = gltf["meshes"][0]["primitives"][0]
    assert {"POSITION", "NORMAL", "TEXCOORD_0", "JOINTS_0", "JOINTS_1", "WEIGHTS_0", "WEIGHTS_1"} <= set(prim["attributes"])
    assert gltf["meshes"][0]["extras"]["targetNames"] == [m[0] for m in case["morphs"]]
    assert "COLOR_0" in gltf["meshes"][1]["primitives"][0]["attributes"]
    assert [n["name"] for n in gltf["nodes"][-3:]] == ["r_shert", "r_shert_garment", "Body"]
    source, _, _ = split_vertices(case["body"].faces, case["body"].corner_uvs, case["body"].n_vertices)
    expected = case["posed"][source] @ Y_UP.T  # the file is Y up
    assert np.abs(skinned["r_shert"] - expected).max() < POSE_TOL_M
    assert np.abs(skinned["r_shert_garment"] - case["garment_posed"] @ Y_UP.T).max() < POSE_TOL_M
    # the .gltf holds the same document, its buffer and PNG beside it
    text = json.loads(files["ours_gltf"].read_text())
    assert text["buffers"][0]["uri"] == "ours.bin" and text["images"][0]["uri"].endswith(".png")
    assert (files["ours_gltf"].parent / text["images"][0]["uri"]).is_file()
    _, skinned_gltf = _file_skinning(files["ours_gltf"])
    assert np.abs(skinned_gltf["r_shert"] - skinned["r_shert"]).max() == 0


def test_influence_sets_merge_repeats_and_normalise():
    idx = np.array([[3, 3, 1, 0, 2], [0, 1, 2, 3, 4]])
    w = np.array([[0.2, 0.3, 0.1, 0.0, 0.4], [0.1, 0.1, 0.1, 0.1, 0.2]])
    joints, weights = influence_sets(idx, w, 5)
    assert joints.shape == (2, 8) and weights.dtype == np.float32
    assert joints[0, :3].tolist() == [3, 2, 1] and np.allclose(weights[0, :3], [0.5, 0.4, 0.1])
    assert np.allclose(weights.sum(axis=1), 1.0) and np.all(weights[0, 3:] == 0)
    assert joints[1, 0] == 4 and np.isclose(weights[1, 0], 2 / 6)


def test_split_vertices_once_per_distinct_uv():
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uvs = np.array([[[0, 0], [1, 0], [1, 1]], [[0.5, 0.5], [1, 1], [0, 1]]], np.float32)
    source, new_faces, file_uvs = split_vertices(faces, uvs, 4)
    assert source.tolist() == [0, 1, 2, 3, 0]  # vertex 0 has two UVs: one extra vertex
    assert np.array_equal(file_uvs[new_faces], uvs)
    assert np.array_equal(source[new_faces], faces)


def _imported(path):
    reset_scene()
    objs = import_objects(path)
    rigs = [o for o in objs if o.type == "ARMATURE"]
    meshes = {o.name: o for o in objs if o.type == "MESH"}
    return rigs, meshes


def _evaluated(obj) -> np.ndarray:
    return bmesh.mesh_arrays(obj, world=True, evaluated=True)["vertices"]


def _match(got: np.ndarray, expected: np.ndarray) -> np.ndarray:
    """Distances from each imported vertex to the nearest expected one (the importer may
    reorder or split vertices)."""
    from scipy.spatial import cKDTree

    return cKDTree(expected).query(got)[0]


def test_blender_reads_it_back_posed_with_uvs_texture_morphs_and_garment(case, files):
    rigs, meshes = _imported(files["ours"])
    assert len(rigs) == 1 and set(meshes) == {"r_shert", "r_shert_garment"}
    body_obj, garment = meshes["r_shert"], meshes["r_shert_garment"]
    assert len(rigs[0].data.bones) == case["body"].n_bones
    assert all(any(m.type == "ARMATURE" and m.object is rigs[0] for m in o.modifiers) for o in meshes.values())
    got = _evaluated(body_obj)
    assert _match(got, case["posed"]).max() < POSE_TOL_M and len(got) >= case["body"].n_vertices
    assert _match(_evaluated(garment), case["garment_posed"]).max() < POSE_TOL_M
    # UVs: each imported corner's UV is the template corner's at the same place
    data = bmesh.mesh_arrays(body_obj, world=True, evaluated=True)
    assert data["corner_uvs"] is not None
    from scipy.spatial import cKDTree

    centres = case["posed"][case["body"].faces].mean(axis=1)
    _, face = cKDTree(centres).query(data["vertices"][data["faces"]].mean(axis=1))
    assert np.abs(data["corner_uvs"] - case["body"].corner_uvs[face]).max() < 1e-5
    # the texture, 8-bit
    images = [n.image for m in body_obj.data.materials if m and m.node_tree for n in m.node_tree.nodes
              if n.type == "TEX_IMAGE" and n.image is not None]
    assert images and tuple(images[0].size) == (48, 32)
    assert np.abs(image_pixels(images[0])[..., :3] - case["texture"]).max() <= 0.5 / 255 + 1e-6
    # morph targets as shape keys: names and values (their offsets: see the test against Blender's file)
    keys = body_obj.data.shape_keys.key_blocks
    assert [k.name for k in keys][1:] == [m[0] for m in case["morphs"]]
    assert all(np.isclose(keys[name].value, value) for name, _, value in case["morphs"])
    # the garment's colours (the importer keeps them per corner, 8-bit sRGB) and its material
    colors = garment.data.color_attributes
    assert len(colors) and garment.data.materials
    values = np.empty(len(colors[0].data) * 4, np.float32)
    colors[0].data.foreach_get("color_srgb", values)
    values = values.reshape(-1, 4)
    g = case["garment"]
    vi = _nearest(_evaluated(garment), case["garment_posed"])  # imported vertex -> garment vertex
    if colors[0].domain == "CORNER":
        loops = np.empty(len(garment.data.loops), np.int64)
        garment.data.loops.foreach_get("vertex_index", loops)
        expected = g["colors"][vi[loops], :3]
    else:
        expected = g["colors"][vi, :3]
    assert np.abs(values[:, :3] - expected).max() < 4e-3


def _nearest(got, expected):
    from scipy.spatial import cKDTree

    return cKDTree(expected).query(got)[1]


def _pose_imported(rig, names, delta: np.ndarray) -> None:
    """Move each bone j's pose (armature space) by ``delta[j]`` (4, 4): what it deforms moves
    by ``delta[j]`` (parents first; the imported bones' own orientation does not matter)."""
    from mathutils import Matrix

    bones, pose_bones = rig.data.bones, rig.pose.bones
    rest = {n: np.array(bones[n].matrix_local) for n in names}
    posed = {n: delta[j] @ np.array(pose_bones[n].matrix) for j, n in enumerate(names)}
    for name in names:  # J ~ 100 bones
        parent = bones[name].parent
        basis = np.linalg.inv(rest[name]) @ posed[name] if parent is None else \
            np.linalg.inv(rest[name]) @ rest[parent.name] @ np.linalg.inv(posed[parent.name]) @ posed[name]
        pose_bones[name].rotation_mode = "QUATERNION"
        pose_bones[name].matrix_basis = Matrix(basis.tolist())
    bpy.context.view_layer.update()


@pytest.fixture(scope="module")
def posed_again(case, files):
    """{file: (its imported result's vertices as imported, after a new pose, its shape keys'
    offsets by vertex position)}."""
    body = case["body"]
    pose2 = Pose(np.random.default_rng(11).normal(0, 0.3, (body.n_bones, 3)), np.array([0.0, 0.1, 1.0]))
    world2, _ = lbs.forward_kinematics(case["frames"], body.parents, pose2.matrices(), pose2.translation)
    delta = world2 @ lbs.rigid_inverse(case["world"])
    got = {}
    for which in ("ours", "blender"):
        rigs, meshes = _imported(files[which])
        assert np.allclose(np.array(rigs[0].matrix_world), np.eye(4))
        obj = meshes["r_shert"]
        before = _evaluated(obj)
        keys = obj.data.shape_keys.key_blocks
        basis = np.array([v.co[:] for v in keys[0].data])
        offsets = {k.name: np.array([v.co[:] for v in k.data]) - basis for k in keys[1:]}
        _pose_imported(rigs[0], list(body.bone_names), delta)
        got[which] = (before, _evaluated(obj), offsets)
    return got


@pytest.mark.parametrize("which", ["ours", "blender"])
def test_the_imported_pose_is_core_lbs(case, posed_again, which):
    before, _, _ = posed_again[which]
    assert _match(before, case["posed"]).max() < (POSE_TOL_M if which == "ours" else BLENDER_TOL_M)


def test_ours_and_blenders_exporter_agree_after_a_new_pose_and_in_their_shape_keys(case, posed_again):
    from scipy.spatial import cKDTree

    (b_ours, ours, keys_ours), (b_blender, blender, keys_blender) = posed_again["ours"], posed_again["blender"]
    assert np.linalg.norm(ours - b_ours, axis=1).max() > 0.05  # the new pose moves the body
    d, i = cKDTree(blender).query(ours)
    assert d.max() < BLENDER_TOL_M
    _, i = cKDTree(b_blender).query(b_ours)  # the same vertices, by their imported position
    for name, off in keys_ours.items():
        assert np.abs(off).max() > 1e-3 and np.abs(off - keys_blender[name][i]).max() < BLENDER_TOL_M


def test_a_bad_path_gives_the_same_error_as_blenders_exporter(tmp_path):
    """A missing folder, or a folder where the file should be: the same error either way, and
    no temporary file left."""
    reset_scene()
    frames = np.eye(4)[None]
    rig = arm.new_armature("R", ["b"], np.array([-1]), frames, np.array([0.1]))
    v, f = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]])
    obj = bmesh.new_mesh_object("m", v, f)
    bmesh.set_vertex_groups(obj, ["b"], np.zeros((3, 1), int), np.ones((3, 1), np.float32), quantize=None)
    arm.bind_mesh(obj, rig)
    content = (Skeleton("R", ["b"], np.array([-1]), frames, frames),
               [MeshPart("m", v, f, np.zeros((3, 1), int), np.ones((3, 1)))])
    (tmp_path / "taken.glb").mkdir()
    for target in (tmp_path / "missing" / "r.glb", tmp_path / "taken.glb"):
        errors = []
        for c in (None, content):
            with pytest.raises((ExportFileError, OSError)) as info:
                export_objects([rig], target, content=c)
            errors.append((type(info.value), str(info.value)))
        assert errors[0] == errors[1]
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left
    export_objects([rig], tmp_path / "fine.glb", content=content)
    check_gltf_file(tmp_path / "fine.glb")


def test_the_document_names_what_a_viewer_needs(case):
    doc, data, images = gltf_document(case["skeleton"], case["parts"], embed=False)
    assert doc["buffers"][0]["byteLength"] == len(data) and len(data) % 4 == 0
    assert images and images[0][1][:8] == b"\x89PNG\r\n\x1a\n"
    weights = doc["meshes"][0]["primitives"][0]["attributes"]
    assert weights["JOINTS_0"] != weights["JOINTS_1"]
    position = doc["accessors"][weights["POSITION"]]
    assert "min" in position and "max" in position


def test_the_writer_leaves_its_arrays_as_they_were(anny_body):
    idx, w = anny_body.skin_indices.copy(), anny_body.skin_weights.copy()
    influence_sets(anny_body.skin_indices, anny_body.skin_weights.astype(np.float64), anny_body.n_bones)
    influence_sets(anny_body.skin_indices, anny_body.skin_weights, anny_body.n_bones)
    assert np.array_equal(idx, anny_body.skin_indices) and np.array_equal(w, anny_body.skin_weights)


def test_the_run_content_is_the_scene_register_builds(anny_body, anny_subtemplate, tmp_path):
    """``services.result_file.result_content`` (what ``register`` writes) describes the objects
    ``scene.make_result_object`` builds: the rig's rest and posed bones, the result's rest
    vertices, shape keys and texture, the kept garment; and its file reads back posed."""
    from test_garment_mesh import toy_result

    from shert_addon.services import scene
    from shert_addon.services.register_command import result_file_content
    from shert_addon.services.registration import Registered

    result = toy_result(anny_body, anny_subtemplate)
    rng = np.random.default_rng(5)
    result.params.pose = Pose(rng.normal(0, 0.1, (anny_body.n_bones, 3)), np.array([0.0, 0.0, 0.95]))
    st = anny_subtemplate
    posed = st.pose(result.params.shape, result.params.pose)
    result.posed_vertices, result.rest_vertices = posed.vertices, posed.rest_vertices
    texture = rng.random((16, 16, 3)).astype(np.float32)
    reset_scene()
    rig = scene.posed_body_rig("anny", "", result.params)
    obj = scene.make_result_object(Registered(result, texture, "image"), rig, "subject")
    registered = Registered(result, texture, "image")
    skeleton, parts = result_file_content(registered, rig.name, "subject", tmp_path / "r.glb")
    assert result_file_content(registered, rig.name, "subject", tmp_path / "r.obj") is None
    assert np.abs(arm.rest_matrices(rig, anny_body.bone_names) - skeleton.rest_frames).max() < 1e-5
    flat = np.empty(len(rig.pose.bones) * 16, np.float32)
    rig.pose.bones.foreach_get("matrix", flat)
    order = [rig.pose.bones.find(n) for n in anny_body.bone_names]
    assert np.abs(flat.reshape(-1, 4, 4).transpose(0, 2, 1)[order] - skeleton.world).max() < 1e-5
    assert [p.name for p in parts] == [obj.name, "subject_shert_garment"]
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertices.foreach_get("co", co)
    assert np.abs(co.reshape(-1, 3) - parts[0].rest_vertices).max() < 1e-6
    keys = obj.data.shape_keys.key_blocks
    assert [k.name for k in keys][1:] == [m[0] for m in parts[0].morphs]
    assert parts[0].material == obj.data.materials[0].name and parts[0].texture is texture
    path = export_objects([rig], tmp_path / "r.glb", content=(skeleton, parts))
    check_gltf_file(path)
    _, skinned = _file_skinning(path)
    source, _, _ = split_vertices(st.faces, st.corner_uvs, st.n_vertices)
    assert np.abs(skinned[obj.name] - result.posed_vertices[source] @ Y_UP.T).max() < POSE_TOL_M
