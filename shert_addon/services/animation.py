"""Motion onto a result's armature (``core.motion``): an AMASS-style SMPL-X motion becomes a
Blender Action, retargeted by joint name onto anny; the command line's file-to-file version."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..blender import armature as arm
from ..blender.action import pose_action
from ..core.inputs import motion as mo
from . import bodies
from .errors import UsageError
from .bodies import SHAPE_KEY

ANIMATION_SUFFIXES = (".blend", ".glb", ".gltf", ".fbx")


def animate_rig(rig, motion_path, up: str = "Z") -> dict:
    """Key the motion file on SHERT body armature ``rig`` (a result's rig) as a new Action named
    after the file. SMPL-X rigs take SMPL-X's poses and translation exactly; anny is retargeted
    (``motion.ANNY_BONES``; the root moves by the motion's displacement from its first frame)."""
    body = bodies.body_of_rig(rig)
    motion = mo.load_motion(motion_path, up)
    names = list(body.bone_names)
    smplx = body.name == "smplx"
    mapping = {j: j for j in mo.JOINT_NAMES} if smplx else mo.ANNY_BONES
    g = mo.world_rotations(motion, mo.SMPLX_PARENTS)
    rotations = mo.retarget(g, names, np.asarray(body.parents), arm.rest_matrices(rig, names), mapping,
                            align_rest=not smplx)
    start = arm.get_pose(rig, names).translation
    pelvis = body.joints(np.asarray(rig[SHAPE_KEY]))[0] if smplx else None
    translations = mo.root_translations(motion, pelvis, start)
    action = pose_action(rig, rotations, translations, motion.fps, Path(motion_path).stem, names)
    mapped = sum(b in names for b in mapping.values())
    return {"action": action.name, "frames": motion.n_frames, "fps": motion.fps, "bones_driven": int(mapped),
            "body_model": body.name}


def _rig_in_file():
    from ..blender.scene_query import result_rigs

    rigs = result_rigs()
    if len(rigs) != 1:
        raise UsageError(f"expected one SHERT result with its armature in the file, found {len(rigs)}")
    return rigs[0]


def animate_file(result_path, motion_path, out_path, up: str = "Z", overwrite: bool = False) -> dict:
    """Open a result ``.blend``, key the motion on its armature, write ``out_path``
    (.blend / .glb / .gltf / .fbx, the animation included)."""
    from ..blender.io import export_objects
    from ..core.inputs.io_guard import FilePlan, protecting
    from .files import check_output_file, check_result_blend, open_result_blend

    result_path, out_path = check_result_blend(result_path), Path(out_path)
    if not Path(motion_path).is_file():
        raise UsageError(f"motion {motion_path} does not exist")
    if out_path.suffix.lower() not in ANIMATION_SUFFIXES:
        raise UsageError(f"output {out_path.name}: use one of {', '.join(ANIMATION_SUFFIXES)}")
    check_output_file(out_path, overwrite)
    plan = FilePlan().read("result", result_path).read("motion", motion_path).write("--out", out_path)
    plan.check()
    mo.load_motion(motion_path, up)  # a bad motion fails before the file is opened
    with protecting(plan):
        open_result_blend(result_path, plan)
        rig = _rig_in_file()
        report = animate_rig(rig, motion_path, up)
        export_objects([rig], out_path)
    return {**report, "out": str(out_path)}
