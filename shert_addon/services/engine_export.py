"""``export RESULT.blend --out FILE --preset ...``: a saved result written for a game engine
(``blender.export_presets``), checked before any work, the file written all or nothing."""
from __future__ import annotations

from pathlib import Path

from ..blender.export_presets import PRESETS
from . import bodies
from .errors import UsageError
from ..core.inputs.io_guard import FilePlan, protecting
from .files import check_output_file, check_result_blend, open_result_blend


def check_preset(name: str, out_path: Path) -> None:
    """UsageError unless ``name`` is a preset and ``out_path`` has its suffix."""
    if name not in PRESETS:
        raise UsageError(f"unknown preset {name!r}: use one of {', '.join(PRESETS)}")
    suffix = PRESETS[name].suffix
    if out_path.suffix.lower() != suffix:
        raise UsageError(f"preset {name} writes {suffix} files: name the output {out_path.stem}{suffix}")


def result_in_file(object_name: str | None = None):
    """The result to export in the open file: ``object_name``, else the result (bound to a
    SHERT armature) with the most vertices (the full resolution rather than a level of detail)."""
    from ..blender.scene_query import result_objects

    results = result_objects(on_body_rig=True)
    if object_name:
        results = [o for o in results if o.name == object_name]
        if not results:
            raise UsageError(f"no SHERT result named {object_name!r} in the file")
    if not results:
        raise UsageError("the file holds no SHERT result bound to its armature (register --out X.blend writes one)")
    return max(results, key=lambda o: len(o.data.vertices))


def export_file(result_path, out_path, preset: str, overwrite: bool = False, object_name: str | None = None,
                bake_pose_correctives: bool = False) -> dict:
    """Open a result ``.blend`` and write its result and armature to ``out_path`` with the
    preset; with ``bake_pose_correctives`` (SMPL-X) the current pose's correctives become a
    shape key first. Returns a report."""
    from . import scene, shape_keys

    result_path, out_path = check_result_blend(result_path), Path(out_path)
    check_preset(preset, out_path)
    check_output_file(out_path, overwrite)
    plan = FilePlan().read("result", result_path).write("--out", out_path)
    plan.check()
    with protecting(plan):
        open_result_blend(result_path, plan)
        obj = result_in_file(object_name)
        notes = []
        if bake_pose_correctives:
            notes.append(shape_keys.bake_pose_correctives(obj))
        scene.export_result(obj, out_path, preset)
    p = PRESETS[preset]
    keys = [k.name for k in obj.data.shape_keys.key_blocks[1:]] if obj.data.shape_keys else []
    return {"out": str(out_path), "preset": preset, "object": obj.name, "vertices": len(obj.data.vertices),
            "bones": len(obj.parent.data.bones), "units_per_metre": p.units_per_metre, "up": p.up,
            "max_influences": p.max_influences, "shape_keys": keys, "notes": notes}
