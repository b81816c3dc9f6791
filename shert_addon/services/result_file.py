"""The result file from the arrays a run already has: the rig, the registered mesh (UVs, every
influence, the texture, the body model's shape keys) and a kept garment, for the core glTF
writer (``core.outputs.gltf_writer``), which ``blender.io.export_objects`` uses for .glb /
.gltf in place of Blender's exporter."""
from __future__ import annotations

import numpy as np

from ..core.body import lbs
from ..core.body.shape_targets import model_targets, on_topology
from ..core.outputs.gltf_writer import MeshPart, Skeleton
from ..core.registration.pipeline import RegistrationResult


def result_skeleton(result: RegistrationResult, name: str) -> Skeleton:
    """The armature ``name`` as ``scene.posed_body_rig`` builds it: the body's rest frames for
    the result's shape, posed by its (refined) parameters."""
    body, params = result.subtemplate.body, result.params
    frames = body.rest_frames(params.shape)
    world, _ = lbs.forward_kinematics(frames, body.parents, params.pose.matrices(), params.pose.translation)
    return Skeleton(name, list(body.bone_names), np.asarray(body.parents), frames, world)


def result_parts(result: RegistrationResult, name: str, texture: np.ndarray | None,
                 image_file: str | None = None) -> list[MeshPart]:
    """The mesh ``<name>_shert`` (and ``<name>_shert_garment`` when the skirt was kept) as
    ``scene.make_result_object`` builds them: rest vertices in rig space, the sub-template's
    faces, UVs and weights, the model's shape keys, the texture (R, R, 3) sRGB or None."""
    st, params = result.subtemplate, result.params
    morphs = [(t.name, on_topology(st, t.offsets, st.n_vertices), t.value)
              for t in model_targets(st.body, np.asarray(params.shape, np.float64))]
    mesh_name = f"{name}_shert"
    parts = [MeshPart(mesh_name, result.rest_vertices, st.faces, st.skin_indices, st.skin_weights,
                      corner_uvs=st.corner_uvs, morphs=morphs,
                      material=f"{mesh_name}_texture" if texture is not None else None, texture=texture,
                      image_file=image_file)]
    garment = getattr(result, "garment_mesh", None)
    if garment is not None:
        parts.append(MeshPart(f"{name}_shert_garment", garment.rest_vertices, garment.faces, garment.skin_indices,
                              garment.skin_weights, colors=garment.colors,
                              material=f"{name}_shert_garment" if garment.colors is not None else None))
    return parts


def result_content(result: RegistrationResult, rig_name: str, name: str, texture: np.ndarray | None,
                   image_file: str | None = None) -> tuple[Skeleton, list[MeshPart]]:
    """(skeleton, parts): what ``blender.io.export_objects(..., content=...)`` writes."""
    return result_skeleton(result, rig_name), result_parts(result, name, texture, image_file)


__all__ = ["result_content", "result_parts", "result_skeleton"]
