"""Register: SNS, culling and completion of the selected scan onto the active body."""
from __future__ import annotations

import bpy

from .common import Progress, active_body, select_only


def _scan_of(context, rig):
    scans = [o for o in context.selected_objects if o.type == "MESH" and o.parent is not rig]
    return scans[0] if len(scans) == 1 else None


class SHERT_OT_register_scan(bpy.types.Operator):
    """Register the selected scan mesh to the active body: a new rigged, UV-mapped mesh in the body's topology"""

    bl_idname = "shert.register_scan"
    bl_label = "Register to Body"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def description(cls, context, properties):
        return cls.__doc__

    def execute(self, context):
        from .. import scene_ops
        from ..blender.result import remove_objects

        rig = active_body(context)
        if rig is None:
            self.report({"ERROR"}, "Make a SHERT body armature active (Add Body), and select the scan too")
            return {"CANCELLED"}
        scan = _scan_of(context, rig)
        if scan is None:
            self.report({"ERROR"}, "Select exactly one scan mesh besides the body (Ctrl+click the body last)")
            return {"CANCELLED"}
        if context.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        settings = context.scene.shert
        if not settings.pack_texture and not bpy.data.filepath:
            self.report({"ERROR"}, "Save the .blend first (the texture is saved beside it), or enable Pack texture")
            return {"CANCELLED"}
        progress = Progress(context, "SHERT register")
        before = set(bpy.data.objects)
        try:
            texture = scene_ops.TextureOptions(int(settings.texture_resolution), settings.pack_texture,
                                               bpy.path.abspath("//") or None)
            obj, result = scene_ops.register_objects(scan, rig, settings.registration_settings(), progress,
                                                     context.collection, texture)
        except (ValueError, OSError) as exc:
            remove_objects([o for o in bpy.data.objects if o not in before])
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except Exception as exc:  # unexpected: still leave the scene as it was
            remove_objects([o for o in bpy.data.objects if o not in before])
            self.report({"ERROR"}, f"Registration failed: {exc.__class__.__name__}: {exc}")
            return {"CANCELLED"}
        finally:
            elapsed = progress.end()
        select_only(context, obj)
        self.report({"INFO"}, f"Registered {scan.name} -> {obj.name} in {elapsed:.1f} s "
                    f"(holes {100 * result.hole_fraction:.1f}% completed)")
        return {"FINISHED"}


CLASSES = (SHERT_OT_register_scan,)
