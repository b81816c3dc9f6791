"""A detected skirt kept as a garment mesh on the rig (issue 23 item 6): cut from the scan
without the legs, skinned with the body's weights, posed by the rig with the legs; in
Blender a second object on the armature, gone again when building fails; said in the
report; the skirt looked for once per command."""
import numpy as np
import pytest

from shert_addon.core.body import lbs
from shert_addon.core.registration import garment_mesh as gm
from shert_addon.core.registration.garments import detect_skirt

HIP = np.array([0.09, 0.0, 0.8])  # the left hip joint of the toy body (metres, Z up)


def tube(z0, z1, r0, r1, cx=0.0, n_around=64, n_along=24):
    """An open tube (surface of revolution) from height z0 (radius r0) to z1 (r1) about x = cx."""
    t = np.linspace(0.0, 1.0, n_along + 1)
    a = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    r, z = r0 + (r1 - r0) * t, z0 + (z1 - z0) * t
    v = np.stack([cx + r[:, None] * np.cos(a), r[:, None] * np.sin(a), np.broadcast_to(z[:, None], (len(t), len(a)))],
                 -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_along), np.arange(n_around), indexing="ij")
    p, q = i * n_around + j, i * n_around + (j + 1) % n_around
    f = np.concatenate([np.stack([p, q, p + n_around], -1), np.stack([q, q + n_around, p + n_around], -1)])
    return v, f.reshape(-1, 3)


def join(*parts):
    vs, fs, n = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


@pytest.fixture(scope="module")
def skirted():
    """A toy dressed person 1.7 m tall: two leg tubes (bones 1, 2), a torso (bone 0) and a
    cone skirt from the hips (0.8 m) to a hem at 0.45 m around the legs. Returns the scan
    (vertices, faces), the face ranges of the skirt, the body (vertices, skin indices,
    weights) and the skirt's band."""
    legs = [tube(0.0, 0.82, 0.06, 0.065, cx) for cx in (HIP[0], -HIP[0])]
    torso = tube(0.8, 1.7, 0.16, 0.15, n_along=36)
    skirt = tube(0.45, 0.8, 0.32, 0.17, n_along=30)
    v, f = join(*legs, torso, skirt)
    skirt_faces = np.arange(len(f) - len(skirt[1]), len(f))
    body_v, _ = join(*legs, torso)
    n_leg = len(legs[0][0])
    bone = np.r_[np.full(n_leg, 1), np.full(n_leg, 2), np.zeros(len(torso[0]), int)]
    band = detect_skirt(v, f)
    assert band is not None
    return v, f, skirt_faces, (body_v, bone[:, None].astype(np.int32), np.ones((len(bone), 1), np.float32)), band


def test_the_garment_covers_the_skirt_and_not_the_legs(skirted):
    v, f, skirt_faces, (body_v, _, _), band = skirted
    on = gm.largest_piece(f, gm.garment_faces(v, f, band, body_v, np.zeros(len(body_v), bool)))
    kept = np.flatnonzero(on)
    assert np.isin(kept, skirt_faces).all()  # no leg or torso face
    centroid_z = v[f[skirt_faces]].mean(axis=1)[:, 2]
    inside = skirt_faces[centroid_z < band.z_top - 0.01]
    assert np.isin(inside, kept).mean() > 0.95  # the skirt up to the hips
    # a hand: the faces within HAND_M of an arm's vertices stay the body's, the rest of the skirt does not
    from scipy.spatial import cKDTree

    arms = body_v[:, 0] > 0.0  # (pretend the left leg were an arm)
    left = gm.garment_faces(v, f, band, body_v, arms)
    gap, nearest = cKDTree(body_v).query(v[f[kept]].mean(axis=1))
    hand = arms[nearest] & (gap < gm.HAND_M)
    assert hand.sum() > 20 and not left[kept[hand]].any()
    assert left[kept[~hand]].all() and (arms[nearest] & ~hand).sum() > 100  # a wide skirt beside the "hand" kept


def test_blended_weights_sum_to_one_and_pose_the_skirt_with_the_legs(skirted):
    v, f, skirt_faces, (body_v, idx, w), band = skirted
    on = gm.largest_piece(f, gm.garment_faces(v, f, band, body_v, np.zeros(len(body_v), bool)))
    gv, gf, _ = gm._compact(v, f[on])
    gi, gw = gm.blended_skin(gv, gf, body_v, idx, w, n_bones=3)
    assert gi.shape == gw.shape == (len(gv), min(gm.MAX_INFLUENCES, 3))
    np.testing.assert_allclose(gw.sum(axis=1), 1.0, atol=1e-6)
    assert gi.min() >= 0 and gi.max() < 3
    rest_pose = np.tile(np.eye(4), (3, 1, 1))
    rest = lbs.unskin_vertices(gv, gi, gw, rest_pose)
    np.testing.assert_allclose(rest, gv, atol=1e-9)  # the rest pose unposes to itself
    # a stride: the left leg swings 25 degrees forward (-Y) about its hip
    c, s = np.cos(np.radians(25)), np.sin(np.radians(25))
    turn = np.eye(4)
    turn[:3, :3] = [[1, 0, 0], [0, c, s], [0, -s, c]]
    turn[:3, 3] = HIP - turn[:3, :3] @ HIP
    posed = rest_pose.copy()
    posed[1] = turn
    garment = gm.GarmentMesh(gv, rest, gf, gi, gw, None, np.flatnonzero(on))
    moved = garment.posed(posed) - gv
    leg_moved = lbs.skin_vertices(body_v, idx, w, posed) - body_v
    hem = gv[:, 2] < 0.5
    left_hem, right_hem = hem & (gv[:, 0] > 0.15), hem & (gv[:, 0] < -0.15)
    near_left = leg_moved[(body_v[:, 0] > 0) & (np.abs(body_v[:, 2] - 0.48) < 0.03)].mean(axis=0)
    step = moved[left_hem].mean(axis=0)
    assert step[1] < 0 and np.dot(step, near_left) / np.dot(near_left, near_left) > 0.5  # goes with the left leg
    assert np.linalg.norm(moved[right_hem], axis=1).mean() < 0.3 * np.linalg.norm(near_left)  # the right side stays


def test_top_influences_keeps_the_heaviest_bones_renormalised():
    import scipy.sparse as sp

    w = sp.csr_matrix(np.array([[0.1, 0.5, 0.0, 0.3, 0.1], [0.0, 0.0, 1.0, 0.0, 0.0]]))
    idx, val = gm.top_influences(w, 2)
    assert set(idx[0]) == {1, 3} and np.isclose(val[0][list(idx[0]).index(1)], 0.5 / 0.8)
    assert idx[1][np.argmax(val[1])] == 2 and np.isclose(val[1].sum(), 1.0)


def toy_result(anny_body, anny_subtemplate):
    """A registration result of the anny sub-template on its own posed body (no SNS), with
    a small garment skinned to the thighs."""
    from shert_addon.core.body import Pose
    from shert_addon.core.inputs.params import BodyParams
    from shert_addon.core.registration.pipeline import RegistrationResult

    st = anny_subtemplate
    params = BodyParams("anny", anny_body.default_shape(), Pose.zero(anny_body.n_bones))
    posed = st.pose(params.shape, params.pose)
    n = st.n_vertices
    result = RegistrationResult(st, params, posed.vertices, posed.rest_vertices, posed.vertices, np.zeros(n),
                                np.zeros(n, bool), np.zeros(n, bool), 0.0, {})
    result.garment = "skirt"
    v, f = tube(0.5, 0.9, 0.25, 0.17, n_around=24, n_along=6)
    thighs = [anny_body.bone_index(b) for b in anny_body.bone_names if "upperleg" in b.lower()][:2]
    gi = np.array([[thighs[0], thighs[1]]] * len(v), np.int32)
    gw = np.where(v[:, :1] > 0, [[0.8, 0.2]], [[0.2, 0.8]]).astype(np.float32)
    colors = np.tile([0.2, 0.3, 0.8, 1.0], (len(v), 1)).astype(np.float32)
    result.garment_mesh = gm.GarmentMesh(v, v.copy(), f, gi, gw, colors, np.arange(len(f)))
    return result


def test_the_report_says_the_garment_was_kept(anny_body, anny_subtemplate):
    from shert_addon.services.registration import build_report

    result = toy_result(anny_body, anny_subtemplate)
    st = anny_subtemplate
    report = build_report(result, 100, (result.posed_vertices, st.faces), "scan", n_points=None)
    block = report["garment"]
    assert block["detected"] == "skirt" and block["kept_as_mesh"] is True
    assert block["vertices"] == len(result.garment_mesh.vertices) and block["faces"] == len(result.garment_mesh.faces)
    result.garment_mesh = None  # garment "template": the legs alone
    assert build_report(result, 100, (result.posed_vertices, st.faces), "scan", n_points=None)["garment"][
        "kept_as_mesh"] is False


def test_the_garment_object_is_on_the_rig_and_a_failure_leaves_nothing(anny_body, anny_subtemplate, monkeypatch,
                                                                       tmp_path):
    import bpy

    from shert_addon.blender import garment as blender_garment
    from shert_addon.blender.io import reset_scene
    from shert_addon.services import scene
    from shert_addon.services.registration import Registered

    result = toy_result(anny_body, anny_subtemplate)
    reset_scene()
    rig = scene.posed_body_rig("anny", "", result.params)
    obj = scene.make_result_object(Registered(result, None, "none"), rig, "subject")
    garment = bpy.data.objects.get("subject_shert_garment")
    assert garment is not None and garment.parent is rig and obj.parent is rig
    mod = [m for m in garment.modifiers if m.type == "ARMATURE"]
    assert mod and mod[0].object is rig
    assert {g.name for g in garment.vertex_groups} >= {anny_body.bone_names[i] for i in
                                                       np.unique(result.garment_mesh.skin_indices)}
    assert garment.data.color_attributes.get("Color") is not None and garment.data.materials
    # posing a thigh moves the garment (the Armature modifier reads its vertex groups)
    thigh = anny_body.bone_names[int(result.garment_mesh.skin_indices[0, 0])]
    rig.pose.bones[thigh].rotation_mode = "XYZ"
    rig.pose.bones[thigh].rotation_euler = (0.6, 0.0, 0.0)
    bpy.context.view_layer.update()
    evaluated = garment.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
    co = np.array([v.co[:] for v in evaluated.vertices])
    garment.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh_clear()
    assert np.abs(co - result.garment_mesh.rest_vertices).max() > 0.02
    # exported with the result (what ``register`` writes: the rig and its children)
    import json
    import struct

    from shert_addon.blender.io import export_objects

    path = export_objects([rig], tmp_path / "r.glb")
    data = path.read_bytes()
    n = struct.unpack("<I", data[12:16])[0]
    gltf = json.loads(data[20:20 + n])
    nodes = {node.get("name"): node for node in gltf["nodes"]}
    assert "skin" in nodes["subject_shert_garment"] and "skin" in nodes["subject_shert"]
    primitive = gltf["meshes"][nodes["subject_shert_garment"]["mesh"]]["primitives"][0]
    assert "COLOR_0" in primitive["attributes"] and "JOINTS_0" in primitive["attributes"]

    reset_scene()
    rig = scene.posed_body_rig("anny", "", result.params)
    scene.make_result_object(Registered(toy_result(anny_body, anny_subtemplate), None, "none"), rig, "warm")
    before = {k: set(getattr(bpy.data, k)) for k in ("objects", "meshes", "materials")}  # the template cache loaded

    def broken(*args, **kwargs):
        raise RuntimeError("no colours today")

    monkeypatch.setattr(blender_garment.mesh, "set_vertex_colors", broken)
    with pytest.raises(RuntimeError, match="no colours"):
        scene.make_result_object(Registered(result, None, "none"), rig, "subject")
    assert {k: set(getattr(bpy.data, k)) for k in before} == before
    reset_scene()


def test_the_skirt_is_looked_for_once_per_command(monkeypatch):
    """The fit's detection (``FitResult.details["garment"]``, a band or None) is what
    ``register`` hands the registration, which then does not look again; without it the
    registration looks itself (once), and "follow" never looks."""
    from types import SimpleNamespace

    from shert_addon.core.registration.garments import DETECT
    from shert_addon.core.registration.pipeline import RegistrationSettings
    from shert_addon.services import register_command, registration

    calls = []
    monkeypatch.setattr(registration, "detect_skirt", lambda *a, **k: calls.append(1) or "found here")
    scan = SimpleNamespace(vertices=np.zeros((3, 3)), faces=np.zeros((1, 3), int))
    settings = RegistrationSettings()
    assert registration.skirt_band(scan, settings, True, None) is None and not calls
    assert registration.skirt_band(scan, settings, True, "the fit's") == "the fit's" and not calls
    assert registration.skirt_band(scan, settings, True, DETECT) == "found here" and len(calls) == 1
    settings.garment = "follow"
    assert registration.skirt_band(scan, settings, True, "the fit's") is None and len(calls) == 1

    seen = {}
    monkeypatch.setattr(register_command, "register_scan", lambda *a, **k: seen.update(k) or "registered")
    fit = SimpleNamespace(details={"garment": "the fit's band"})
    target = register_command.Target(scan, None, "scan", fit=fit)
    request = register_command.RegisterRequest(out="r.glb", scan="scan.ply", options={"texture": 0})
    assert register_command.register_target(request, None, None, target, lambda f, m: None)[0] == "registered"
    assert seen["band"] == "the fit's band"
    given = register_command.Target(scan, None, "scan")  # body parameters given: no fit, detected in the registration
    register_command.register_target(request, None, None, given, lambda f, m: None)
    assert seen["band"] is DETECT


def test_the_legs_under_a_kept_garment_stay_inside_it_and_on_the_body(anny_body, anny_subtemplate):
    """No bulge: the hidden legs' outward offsets (the completion's, carried from the clothes
    around) are dropped, and where the body would poke through the garment it is pulled in
    behind it; the other vertices do not move, and the rest pose still poses onto them."""
    from shert_addon.core import mesh_ops
    from shert_addon.core.body.limbs import limb_mask, vertex_limbs

    result = toy_result(anny_body, anny_subtemplate)
    st = anny_subtemplate
    limbs, names = vertex_limbs(anny_body.bone_names, st.skin_indices, st.skin_weights)
    thighs = limb_mask(limbs, names, ("thigh",))
    normals = mesh_ops.vertex_normals(result.template_posed, st.faces)
    bulged = result.template_posed + np.where(thighs, 0.02, 0.0)[:, None] * normals  # a 2 cm bulge
    result.posed_vertices, result.displacement, result.excluded = bulged, np.where(thighs, 0.02, 0.0), thighs
    before = result.posed_vertices.copy()
    # the garment: the thighs' own surface 1 cm in (the fitted body pokes 1 cm through it)
    inner = thighs[st.faces].all(axis=1)
    cut = gm._compact(result.template_posed - 0.01 * normals, st.faces[inner])
    garment = gm.GarmentMesh(cut[0], cut[0], cut[1], np.zeros((len(cut[0]), 1), np.int32),
                             np.ones((len(cut[0]), 1), np.float32), None, np.flatnonzero(inner))
    pulled = gm.settle_under(result, garment)
    assert pulled > 0.5 * thighs.sum()
    d = result.displacement
    covered = thighs & np.isin(np.arange(st.n_vertices), st.faces[inner]) & ~mesh_ops.dilate_vertex_mask(
        ~thighs, st.adjacency, 3)
    assert d[thighs].max() <= 1e-9 and np.median(d[covered]) < -0.012  # behind the garment, not on it
    np.testing.assert_array_equal(result.posed_vertices[~thighs], before[~thighs])
    skinning = st.pose(result.params.shape, result.params.pose).skinning
    np.testing.assert_allclose(lbs.skin_vertices(result.rest_vertices, st.skin_indices, st.skin_weights, skinning),
                               result.posed_vertices, atol=1e-6)


def test_a_tight_skirt_is_not_kept_on_a_crouch(anny_body, anny_subtemplate):
    """A tight skirt's outline is what horizontal thighs make low down in a crouch: the
    registration keeps such a band only on a body whose thighs are upright."""
    from types import SimpleNamespace

    from shert_addon.core.body import Pose
    from shert_addon.core.inputs.params import BodyParams
    from shert_addon.core.registration.garments import SkirtBand, upright_thighs
    from shert_addon.core.registration.pipeline import RegistrationSettings
    from shert_addon.services.registration import skirt_band

    standing = BodyParams("anny", anny_body.default_shape(), Pose.zero(anny_body.n_bones))
    rotations = np.zeros((anny_body.n_bones, 3))
    for bone in ("upperleg01.L", "upperleg01.R"):
        rotations[anny_body.bone_index(bone)] = (1.5, 0.0, 0.0)  # thighs forward, as in a crouch
    crouch = BodyParams("anny", anny_body.default_shape(), Pose(rotations, np.zeros(3)))
    assert upright_thighs(anny_body, standing) and not upright_thighs(anny_body, crouch)
    scan = SimpleNamespace(vertices=np.zeros((3, 3)), faces=np.zeros((1, 3), int))
    tight = SkirtBand(0.4, 0.8, 0.4, np.zeros(2), np.zeros((3, 4, 4), bool), tight=True)
    wide = SkirtBand(0.4, 0.8, 0.4, np.zeros(2), np.zeros((3, 4, 4), bool))
    settings = RegistrationSettings()
    assert skirt_band(scan, settings, True, tight, anny_body, standing) is tight
    assert skirt_band(scan, settings, True, tight, anny_body, crouch) is None
    assert skirt_band(scan, settings, True, wide, anny_body, crouch) is wide  # a wide skirt's rule is unchanged


def fused_or_skirted(skirt: bool):
    """A toy 1.7 m person with thin lower legs to 0.5 m and then either a tight skirt (one
    tube about the middle, the legs unseen inside it) or baggy trousers (two wide leg tubes
    that touch in the middle: one outline, two loops) up to the hips at 0.8 m."""
    lower = [tube(0.0, 0.52, 0.05, 0.05, cx) for cx in (HIP[0], -HIP[0])]
    upper = [tube(0.5, 0.82, 0.17, 0.17)] if skirt else [tube(0.5, 0.82, 0.093, 0.093, cx) for cx in (HIP[0], -HIP[0])]
    return join(*lower, *upper, tube(0.8, 1.7, 0.15, 0.15, n_along=36))


def test_baggy_trousers_fused_below_the_crotch_are_not_a_tight_skirt(monkeypatch):
    """Trousers whose legs make one outline pass the tight-skirt rule; their slices above the
    hem still enclose two leg loops (a skirt's ring one), so no skirt is detected."""
    from shert_addon.core.registration import garments

    v, f = fused_or_skirted(skirt=True)
    band = detect_skirt(v, f)
    assert band is not None and band.tight and abs(band.z_bottom - 0.5) < 0.04
    v, f = fused_or_skirted(skirt=False)
    assert detect_skirt(v, f) is None
    monkeypatch.setattr(garments, "LEG_LOOP_CELLS", 10 ** 6)  # without the loops' test: the false skirt
    assert detect_skirt(v, f) is not None


def test_the_garment_reaches_up_over_a_completed_body_above_its_top(skirted):
    """Above the band's top the scan is the garment where the body does not sample it: far
    from the body, or (``sampled``) nearest a completed body vertex, so a completed crotch
    does not show above the garment's top edge."""
    v, f, skirt_faces, _, band = skirted
    centroids = v[f].mean(axis=1)
    z = centroids[:, 2]
    body = np.delete(centroids, skirt_faces, axis=0)  # a body as dense as the scan, on its torso and legs
    torso = np.setdiff1d(np.flatnonzero((z > 0.8) & (z < band.z_top + gm.TOP_M)), skirt_faces)
    none = np.zeros(len(body), bool)
    plain = gm.garment_faces(v, f, band, body, none, body_faces=np.zeros((1, 3), int))
    assert not plain[torso].any()  # the torso on the body: its own
    sampled = ~((body[:, 2] > 0.8) & (body[:, 2] < 0.84))  # the body completed there
    grown = gm.garment_faces(v, f, band, body, none, body_faces=np.zeros((1, 3), int), sampled=sampled)
    assert grown[torso[z[torso] < 0.835]].all() and not grown[torso[z[torso] > 0.85]].any()
    np.testing.assert_array_equal(grown[skirt_faces], plain[skirt_faces])
