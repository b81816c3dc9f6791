"""Part substitution between two registered results in the scene or in .blend files
(``core.part_swap``): a new result object, bound to the target's rig, with the donor's face
and/or hands (geometry, and texture when both have one of one size)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..blender import mesh
from ..blender.material import make_texture_material, scan_texture
from ..blender.result import remove_objects
from ..core.part_swap import DEFAULT_RINGS, PartSwapError, blend_textures, part_weights, swap_offsets
from . import bodies
from .errors import UsageError
from ..blender.scene_query import RESULT_KEY

SWAP_SUFFIXES = (".blend", ".glb", ".gltf", ".obj", ".fbx")


def _check_result(obj, role: str):
    if obj is None or obj.type != "MESH" or not obj.get(RESULT_KEY) or obj.parent is None:
        raise PartSwapError(f"the {role} must be a registered SHERT result bound to its body armature")
    return bodies.body_of_rig(obj.parent)


@dataclass
class SwapInputs:
    """What Swap Parts reads of the scene (main thread), for ``swap_arrays`` (any thread):
    both results' rest vertices and shapes, their textures (``scan_texture`` dicts, or None
    unless both have one of one size) and the target's faces."""

    subtemplate: object
    parts: tuple
    rings: int
    target_rest: np.ndarray
    target_shape: np.ndarray
    donor_rest: np.ndarray
    donor_shape: np.ndarray
    target_texture: dict | None = None
    donor_texture: dict | None = None
    faces: np.ndarray | None = None
    donor_name: str = ""


def read_swap(target, donor, parts=("face",), rings: int = DEFAULT_RINGS) -> SwapInputs:
    """Check ``target`` and ``donor`` (two registered results of one body model, at the
    sub-template's resolution) and read what the swap needs."""
    body = _check_result(target, "target")
    donor_body = _check_result(donor, "donor")
    if target == donor:
        raise PartSwapError("pick two different results (the donor is the target)")
    if body.name != donor_body.name:
        raise PartSwapError(f"the results come from different body models ({body.name}, {donor_body.name}): "
                            "parts swap only within one topology")
    st = bodies.get_subtemplate(body)
    t_rest = mesh.mesh_arrays(target, world=False)["vertices"]
    d_rest = mesh.mesh_arrays(donor, world=False)["vertices"]
    if len(t_rest) != st.n_vertices or len(d_rest) != st.n_vertices:
        raise PartSwapError(f"both results need the sub-template's {st.n_vertices} vertices (a level of detail?)")
    inputs = SwapInputs(st, tuple(parts), int(rings), t_rest, np.asarray(target["shert_shape"]), d_rest,
                        np.asarray(donor["shert_shape"]), donor_name=donor.name)
    t_tex, d_tex = scan_texture(target), scan_texture(donor)
    if t_tex is not None and d_tex is not None and t_tex["image"].shape == d_tex["image"].shape:
        inputs.target_texture, inputs.donor_texture = t_tex, d_tex
        inputs.faces = mesh.mesh_arrays(target, world=False)["faces"]
    return inputs


def swap_arrays(inputs: SwapInputs) -> tuple[np.ndarray, np.ndarray | None]:
    """The swapped rest vertices (N, 3) and the blended texture (R, R, 3), or None: arrays
    only (no bpy), for a worker thread."""
    st = inputs.subtemplate
    w = part_weights(st.vertex_part, st.body.part_labels, inputs.parts, st.adjacency, inputs.rings)
    new = swap_offsets(inputs.target_rest, st.rest_vertices(inputs.target_shape), inputs.donor_rest,
                       st.rest_vertices(inputs.donor_shape), w)
    if inputs.target_texture is None:
        return new, None
    image = blend_textures(inputs.target_texture["image"], inputs.donor_texture["image"], w, inputs.faces,
                           inputs.target_texture["corner_uvs"])
    return new, image[..., :3]


def write_swap(target, inputs: SwapInputs, vertices: np.ndarray, texture: np.ndarray | None, collection=None):
    """A copy of result ``target`` named ``<target>_swap`` holding ``vertices`` (and
    ``texture``), bound to the target's rig. Returns the new object; on failure nothing new
    is left."""
    obj = target.copy()
    obj.data = target.data.copy()
    obj.name = f"{target.name}_swap"
    try:
        (collection or target.users_collection[0]).objects.link(obj)
        obj.data.vertices.foreach_set("co", np.ascontiguousarray(vertices, np.float32).ravel())
        obj.data.update()
        obj["shert_swapped"] = {"donor": inputs.donor_name, "parts": ",".join(inputs.parts),
                                "rings": int(inputs.rings)}
        if texture is not None:
            make_texture_material(obj, texture, f"{obj.name}_texture", pack=True)
            obj["shert_swapped"]["texture"] = True
    except Exception:
        remove_objects([obj])
        raise
    return obj


def swap_parts(target, donor, parts=("face",), rings: int = DEFAULT_RINGS, collection=None):
    """A copy of result ``target`` with ``donor``'s parts (``core.part_swap.PART_GROUPS`` keys),
    blended over ``rings`` vertex rings; named ``<target>_swap``, bound to the target's rig:
    ``read_swap``, ``swap_arrays`` and ``write_swap`` in one go. Returns the new object; on
    failure nothing new is left."""
    inputs = read_swap(target, donor, parts, rings)
    vertices, texture = swap_arrays(inputs)
    return write_swap(target, inputs, vertices, texture, collection)


def swap_parts_files(target_path, donor_path, out_path, parts=("face",), rings: int = DEFAULT_RINGS,
                     overwrite: bool = False) -> dict:
    """Open result file ``target_path`` (.blend), take the result of ``donor_path`` (.blend),
    write the target's rig with the swapped result (instead of the target's) to ``out_path``."""
    from ..core.inputs.io_guard import FilePlan, protecting
    from .files import check_output_file, check_result_blend, open_result_blend

    out_path = Path(out_path)
    target_path = check_result_blend(target_path, "target result")
    donor_path = check_result_blend(donor_path, "donor result")
    if out_path.suffix.lower() not in SWAP_SUFFIXES:
        raise UsageError(f"output {out_path.name}: use one of {', '.join(SWAP_SUFFIXES)}")
    check_output_file(out_path, overwrite)
    plan = FilePlan().read("target", target_path).read("donor", donor_path).write("--out", out_path)
    plan.check()
    with protecting(plan):
        open_result_blend(target_path, plan)
        return _swap_open_files(target_path, donor_path, out_path, parts, rings)


def _swap_open_files(target_path: Path, donor_path: Path, out_path: Path, parts, rings: int) -> dict:
    """``swap_parts_files``'s work once the target .blend is open."""
    from ..blender.io import export_objects
    from ..blender.scene_query import append_objects, result_objects

    targets = result_objects(with_lods=False)
    if len(targets) != 1:
        raise UsageError(f"{target_path}: expected one SHERT result, found {len(targets)}")
    target = targets[0]
    appended = append_objects(donor_path)
    donors = result_objects(with_lods=False, objects=appended)
    if len(donors) != 1:
        remove_objects(appended)
        raise UsageError(f"{donor_path}: expected one SHERT result, found {len(donors)}")
    donor = donors[0]
    try:
        swapped = swap_parts(target, donor, parts, rings)
    finally:
        donor_name = donor.name
        remove_objects(appended)
    target_name, rig = target.name, target.parent
    remove_objects([target])
    swapped.name = target_name  # the file keeps its object names
    export_objects([rig], out_path)
    return {"out": str(out_path), "target": target_name, "donor": donor_name, "parts": list(parts),
            "rings": int(rings), "texture_blended": bool(swapped["shert_swapped"].get("texture", False))}
