"""Scene-level steps shared by the operators and the command line: add a body,
read/write its parameters, turn a registration into a result object, make levels of
detail, place a fitted body. Each step either completes or leaves the scene as it was."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np

from ..blender import armature as arm
from ..blender import mesh
from ..blender.volume import SCAN_TYPES
from ..blender.result import build_body_armature, build_result_objects, remove_objects
from ..blender.scene_query import RESULT_KEY
from ..core.body import BodyModel, Pose
from ..core.inputs.params import BodyParams
from ..core.registration.pipeline import RegistrationError, RegistrationResult, RegistrationSettings
from ..core.inputs.scan import ScanData
from ..core.inputs.scan_checks import ScanError, check_mesh
from ..core.inputs.scan_geometry import check_geometry
from ..core.registration.subdivision import subdivide
from . import bodies, shape_keys
from .bodies import SHAPE_KEY, rig_shape
from .fitting import landmark_weights, landmarks_record
from .registration import Registered, register_scan
from .texturing import apply_texture, scan_arrays_of

BODY_MESH_KEY = "shert_body_mesh"
LANDMARKS_KEY = "shert_landmarks"  # JSON: the fit's detected landmarks (services.fitting.landmarks_record)


@dataclass
class TextureOptions:
    """Texture of a result: resolution (texels per side), pack into the .blend or save a PNG
    in ``directory``; enabled=False skips texturing."""

    resolution: int = 1024
    pack: bool = True
    directory: str | None = None
    enabled: bool = True


def add_body(kind: str = "anny", smplx_path: str = "", gender: str = "neutral", collection=None,
             with_mesh: bool = True):
    """An armature for the body model (with its skinned base mesh as a child). Returns the armature."""
    body = bodies.get_body(kind, smplx_path, gender)
    shape = body.default_shape()
    name = "SMPL-X" if body.name == "smplx" else "Body"
    rig = build_body_armature(body, shape, Pose.zero(body.n_bones), name, collection)
    created = [rig]
    try:
        if with_mesh:
            body_mesh = mesh.new_mesh_object(f"{name}_mesh", body.rest_vertices(shape), body.faces,
                                             body.corner_uvs, collection)
            created.append(body_mesh)
            mesh.set_vertex_groups(body_mesh, body.bone_names, body.skin_indices, body.skin_weights, quantize=None)
            arm.bind_mesh(body_mesh, rig)
            body_mesh[BODY_MESH_KEY] = True
        bodies.tag_rig(rig, body)
        rig[SHAPE_KEY] = [float(x) for x in shape]
        sync_shape_sliders(rig, body)
    except Exception:
        remove_objects(created)
        raise
    return rig


def rig_params(rig) -> BodyParams:
    """Shape and current pose of a SHERT body armature."""
    body = bodies.body_of_rig(rig)
    return BodyParams(body.name, rig_shape(rig, body), arm.get_pose(rig, body.bone_names))


def body_meshes(rig):
    return [c for c in rig.children if c.type == "MESH" and c.get(BODY_MESH_KEY)]


def set_rig_shape(rig, shape: np.ndarray) -> None:
    """Change a body's shape: its bones' rest frames and its body mesh follow; the pose is kept."""
    body = bodies.body_of_rig(rig)
    shape = np.asarray(shape, dtype=np.float64)
    pose = arm.get_pose(rig, body.bone_names)
    frames = body.rest_frames(shape)
    arm.set_rest_frames(rig, body.bone_names, frames, body.bone_lengths(frames))
    for child in body_meshes(rig):
        co = np.ascontiguousarray(body.rest_vertices(shape), dtype=np.float32)
        child.data.vertices.foreach_set("co", co.ravel())
        child.data.update()
    rig[SHAPE_KEY] = [float(x) for x in shape]
    sync_shape_sliders(rig, body)
    arm.set_pose(rig, pose, body.bone_names)


def sync_shape_sliders(rig, body: BodyModel) -> None:
    """Mirror the shape into the panel's sliders (when the add-on's properties are registered)."""
    settings = getattr(rig, "shert_body", None)
    if settings is None:
        return
    settings.updating = True
    try:
        shape = rig_shape(rig, body)
        if [s.name for s in settings.shape] != list(body.shape_names):
            settings.shape.clear()
            for name in body.shape_names:
                settings.shape.add().name = name
        for item, value in zip(settings.shape, shape):
            item.value = float(value)
    finally:
        settings.updating = False


def apply_params(rig, params: BodyParams) -> None:
    body = bodies.body_of_rig(rig)
    if params.body_model != body.name:
        raise ValueError(f"parameters are for {params.body_model!r}, the selected body is {body.name!r}")
    set_rig_shape(rig, params.shape)
    arm.set_pose(rig, params.pose, body.bone_names)


def posed_body_rig(kind: str, smplx_path: str, params: BodyParams, gender: str = "neutral", collection=None):
    """A new body armature (no body mesh) shaped and posed by ``params``; removed again on failure."""
    rig = add_body(kind, smplx_path, gender, collection, with_mesh=False)
    try:
        apply_params(rig, params)
    except Exception:
        remove_objects([rig])
        raise
    return rig


def scan_in_rig_space(scan_obj, rig) -> ScanData:
    """The scan object's arrays (``texturing.scan_arrays_of``: after modifiers) with its
    vertices in the armature's local space, checked."""
    if scan_obj is None or scan_obj.type not in SCAN_TYPES:
        raise ScanError("select the scan: a mesh or volume object")
    data = scan_arrays_of(scan_obj)
    check_mesh(data["vertices"], data["faces"], repr(scan_obj.name))
    check_geometry(data["vertices"], data["faces"], "m", repr(scan_obj.name))
    inv = np.array(rig.matrix_world.inverted(), dtype=np.float64)
    data["vertices"] = data["vertices"] @ inv[:3, :3].T + inv[:3, 3]
    return ScanData.from_arrays(data)


@dataclass
class ResultBuild:
    """The first phase of a result object (``build_result_object``): ``obj`` bound to ``rig``,
    not yet textured; ``rig_before``: the rig's parameters before the refit's were applied
    (None: the rig was left as it was); ``seconds``: how long building took."""

    obj: object
    rig: object
    rig_before: BodyParams | None = None
    seconds: float = 0.0
    garment: object = None  # the kept skirt or dress ``<name>_shert_garment`` (None: none)


def _params_before_refit(rig, result: RegistrationResult) -> BodyParams | None:
    """The rig's parameters when the fit <-> SNS rounds refined the body and the rig does not
    hold the refined ones yet (the command line builds it from them), else None."""
    if not any(r.get("kept") for r in result.refit):
        return None
    before, params = rig_params(rig), result.params
    if np.allclose(before.shape, params.shape) and \
            np.allclose(before.pose.rotations, params.pose.rotations, atol=1e-6) and \
            np.allclose(before.pose.translation, params.pose.translation, atol=1e-7):
        return None
    return before


def build_result_object(registered: Registered, rig, name: str, collection=None,
                        settings: RegistrationSettings | None = None) -> ResultBuild:
    """Phase 1 of a result: the registered mesh ``<name>_shert`` bound to ``rig`` (posed as
    the scan), with its custom properties and shape keys but no texture yet (the texture may
    still be being made: ``texture_result_object`` adds it). When the fit <-> SNS rounds
    refined the body (``result.refit``), ``rig`` takes the refined shape and pose first. On
    failure nothing new is left, the rig is as it was and a pending texture is given up."""
    result, params = registered.result, registered.result.params
    t = time.perf_counter()
    build = ResultBuild(None, rig, _params_before_refit(rig, result))
    try:
        if build.rig_before is not None:
            apply_params(rig, params)
        _, build.obj = build_result_objects(result, name, collection or rig.users_collection[0], rig=rig)
        obj = build.obj
        obj[RESULT_KEY] = True
        obj["shert_settings"] = _settings_record(settings or RegistrationSettings())
        obj["shert_params"] = {"rotations": params.pose.rotations.ravel().tolist(),
                               "translation": params.pose.translation.tolist()}
        shape_keys.add_model_keys(obj, result.subtemplate.body, params.shape)
        if result.garment_mesh is not None:
            from ..blender.garment import build_garment_object

            build.garment = build_garment_object(result.garment_mesh, rig, result.subtemplate.body.bone_names, name,
                                                 collection or rig.users_collection[0])
    except Exception:
        registered.discard()  # a texture still being made is not needed any more
        undo_result_object(build)
        raise
    build.seconds = time.perf_counter() - t
    return build


def texture_result_object(build: ResultBuild, registered: Registered, texture: TextureOptions | None = None):
    """Phase 2 of a result: wait for the registration's texture (``registered.wait_texture``:
    made meanwhile in the texture thread) and show it on ``build.obj`` through a material
    (packed or saved per ``texture``). Records the timings; returns the object. A failure
    leaves the object without its texture: the caller undoes the build (``undo_result_object``)."""
    texture = texture or TextureOptions()
    t = time.perf_counter()
    made = registered.wait_texture()
    waited = time.perf_counter() - t
    if texture.enabled and made is not None:
        apply_texture(build.obj, made, registered.texture_source, texture.pack, texture.directory)
    timings = registered.result.timings
    timings["texture_wait_s"] = waited  # how long the objects waited for a background texture
    timings["blender_objects_s"] = build.seconds + time.perf_counter() - t - waited
    return build.obj


def undo_result_object(build: ResultBuild) -> None:
    """Undo ``build_result_object``: the object removed, the rig back to its parameters before."""
    if build.garment is not None:
        from ..blender.garment import remove_garment_object

        remove_garment_object(build.garment)
        build.garment = None
    if build.obj is not None:
        remove_objects([build.obj])
        build.obj = None
    if build.rig_before is not None:
        apply_params(build.rig, build.rig_before)


def make_result_object(registered: Registered, rig, name: str, collection=None,
                       texture: TextureOptions | None = None, settings: RegistrationSettings | None = None):
    """The registered mesh ``<name>_shert`` bound to ``rig`` with its texture material: both
    phases (``build_result_object``, then ``texture_result_object``) in one go. Returns the
    object; on failure nothing new is left and the rig is as it was."""
    build = build_result_object(registered, rig, name, collection, settings)
    try:
        return texture_result_object(build, registered, texture)
    except Exception:
        registered.discard()
        undo_result_object(build)
        raise


def register_objects(scan_obj, rig, settings: RegistrationSettings | None = None, progress=None,
                     collection=None, texture: TextureOptions | None = None) -> tuple[object, RegistrationResult]:
    """Register ``scan_obj`` to the body ``rig`` in one go (the synchronous Register): a new
    textured mesh ``<scan>_shert`` parented to the rig. Returns (result object, core result);
    on failure nothing new is left."""
    t_click = time.perf_counter()
    body = bodies.body_of_rig(rig)
    texture = texture or TextureOptions()
    registered = register_scan(scan_in_rig_space(scan_obj, rig), bodies.get_subtemplate(body), rig_params(rig),
                               settings, texture.resolution if texture.enabled else None, progress, texture_async=True)
    obj = make_result_object(registered, rig, scan_obj.name, collection, texture, settings)
    registered.result.timings["register_to_rigged_object_s"] = time.perf_counter() - t_click
    return obj, registered.result


def _settings_record(settings: RegistrationSettings) -> dict:
    """The result's ``shert_settings`` custom property: the recorded settings
    (``services.settings.record``), unset ones (None) left out."""
    from . import settings as schema

    return {k: v for k, v in schema.record(settings).items() if v is not None}


def make_lods(result_obj) -> list:
    """Base-resolution and once-subdivided copies of a registered mesh, sharing its rig,
    vertex groups and UVs (a prefix of its vertices, thanks to the preserved order)."""
    rig = result_obj.parent
    body = bodies.body_of_rig(rig)
    st = bodies.get_subtemplate(body)
    data = mesh.mesh_arrays(result_obj, world=False)
    if len(data["vertices"]) != st.n_vertices:
        raise RegistrationError(f"{result_obj.name!r} does not have the sub-template's {st.n_vertices} vertices")
    created = []
    try:
        for levels_down, label in ((2, "LOD2"), (1, "LOD1")):
            verts, faces = st.level_of_detail(data["vertices"], levels_down)
            uvs = subdivide(body.faces, body.n_vertices, body.corner_uvs, 2 - levels_down).corner_uvs
            obj = mesh.new_mesh_object(f"{result_obj.name}_{label}", verts, faces, uvs, result_obj.users_collection[0])
            created.append(obj)
            n = len(verts)
            mesh.set_vertex_groups(obj, body.bone_names, st.skin_indices[:n], st.skin_weights[:n], quantize=None)
            arm.bind_mesh(obj, rig)
            for mat in result_obj.data.materials:
                obj.data.materials.append(mat)
            obj[RESULT_KEY] = True
            if result_obj.data.shape_keys is not None:
                shape_keys.add_model_keys(obj, body, rig_shape(rig, body))
    except Exception:
        remove_objects(created)
        raise
    return created


def frame_matrix(frame) -> np.ndarray:
    """(4, 4) armature world matrix that puts a body fitted in a scan's normalised frame
    (``normalised = scale * R @ world``) back onto the scan in world space."""
    m = np.eye(4)
    m[:3, :3] = frame.rotation.T / frame.scale
    return m


def place_fitted_body(fit, rig=None, kind: str = "anny", smplx_path: str = "", gender: str = "neutral",
                      collection=None):
    """Shape and pose ``rig`` (or a new body armature) by a FitResult and place it on the scan
    in world space. Returns the armature; a new one is removed again on failure."""
    created = rig is None
    if created:
        rig = add_body(kind, smplx_path, gender, collection)
    try:
        arm.set_world_matrix(rig, frame_matrix(fit.frame))
        apply_params(rig, fit.params)
        rig["shert_fit_score"] = float(fit.score)
        rig["shert_fit_warnings"] = "; ".join(fit.warnings)
        rig["shert_fit_start"] = str(fit.details.get("start", ""))
        from ..core.fitting.priors import joint_bones

        rig[LANDMARKS_KEY] = json.dumps(landmarks_record(fit, joint_bones(bodies.body_of_rig(rig))))
    except Exception:
        if created:
            remove_objects([*rig.children, rig])
        raise
    return rig


def fit_scan_arrays_of(scan_obj) -> dict:
    """What Fit reads of a scan object: world-space arrays after modifiers, exactly as
    Register reads it (``texturing.scan_arrays_of``), checked."""
    if scan_obj is None or scan_obj.type not in SCAN_TYPES:
        raise ScanError("select the scan: a mesh or volume object")
    data = scan_arrays_of(scan_obj)
    check_mesh(data["vertices"], data["faces"], repr(scan_obj.name))  # its geometry: fitting.fit_scan_arrays
    return data


def load_params_file(rig, path) -> list[str]:
    """Shape and pose ``rig`` from a parameters file (SHERT .json, SMPL-X .npz / .pkl / .json).
    Returns what loading changed (e.g. clamped shape values), for the user."""
    from ..core.inputs.params import load_body_params

    params = load_body_params(path, bodies.body_of_rig(rig))
    apply_params(rig, params)
    return params.notes


def save_params_file(rig, path) -> None:
    """Write ``rig``'s shape and pose (.json; SMPL-X bodies also .npz / .pkl)."""
    from ..core.inputs.io_guard import check_destination
    from ..core.inputs.params import save_body_params

    check_destination(path, "parameters file")
    save_body_params(path, rig_params(rig), bodies.body_of_rig(rig))


def export_result(result_obj, path, preset: str | None = None):
    """Write a result with its armature and texture (.glb / .gltf / .fbx / .obj / .blend), or
    with ``preset`` (unreal, unity, fbx-generic, gltf-web: ``blender.export_presets``) the
    result alone on its armature, as that engine takes it."""
    from ..blender.io import export_objects

    if preset:
        from ..blender.export_presets import export_with_preset

        return export_with_preset(result_obj.parent, result_obj, path, preset)
    return export_objects([result_obj.parent, result_obj], path)


def data_snapshot() -> dict:
    """What exists in bpy.data now (objects, meshes, armatures, materials, images, actions, ...),
    for ``remove_data_since``."""
    from ..blender.data_snapshot import data_snapshot as snapshot

    return snapshot()


def remove_data_since(before: dict) -> int:
    """Remove every data-block created since ``data_snapshot()`` returned ``before`` (a failed
    step's rollback); returns how many."""
    from ..blender.data_snapshot import remove_created_since

    return remove_created_since(before)


def landmark_empties(rig, collection=None) -> tuple[list, int]:
    """Empties named after the bones at the fit's detected landmarks (world space), in a
    collection "<rig> landmarks": move one and fit again to pin that joint (Fit reads empties
    named after bones). An empty of that name that already exists (perhaps moved by the
    user) is kept as it is. Returns (new empties, how many were kept)."""
    from ..blender.scene_query import landmark_empties as make_empties

    record = json.loads(rig.get(LANDMARKS_KEY, "{}") or "{}")
    points = record.get("landmarks", {})
    if not points:
        raise ValueError(f"{rig.name} has no detected landmarks: fit it with the keypoint detector, or add "
                         "empties named after bones by hand")
    return make_empties(rig, points, record.get("confidence", {}), collection)


def refit_landmarks(rig, objects) -> tuple[dict, dict, list[str]]:
    """What Refit pins: the empties among ``objects`` named after ``rig``'s bones, as points
    {bone: (3,)} in the rig's local space (the frame of its parameters), their weights and
    the edited ones (moved away from the fit's recorded landmark, or placed by hand: they weigh
    most, ``core.fitting.EDITED_WEIGHT``; see ``fitting.landmark_weights``)."""
    from ..core.fitting import EDITED_WEIGHT

    names = set(bodies.body_of_rig(rig).bone_names)
    world = {o.name: np.array(o.matrix_world.translation, dtype=np.float64) for o in objects
             if o.type == "EMPTY" and o.name in names}
    record = json.loads(rig.get(LANDMARKS_KEY, "{}") or "{}")
    scale = float(np.linalg.norm(np.array(rig.matrix_world, dtype=np.float64)[:3, 0]))  # 1 mm in world units
    weights, edited = landmark_weights(world, record.get("landmarks", {}), record.get("confidence", {}),
                                       EDITED_WEIGHT, tolerance=1e-3 * scale)
    inv = np.array(rig.matrix_world.inverted(), dtype=np.float64)
    local = {n: inv[:3, :3] @ p + inv[:3, 3] for n, p in world.items()}
    return local, weights, edited


def apply_refit(rig, fit) -> None:
    """Pose and shape ``rig`` by a refit (parameters in its own space: it stays where it is)
    and record the new score and warnings."""
    apply_params(rig, fit.params)
    rig["shert_fit_score"] = float(fit.score)
    rig["shert_fit_warnings"] = "; ".join(fit.warnings)
