"""Texture operators under the result: colour from camera photographs, the repaint mask,
and the diffusion repaint (worker thread, progress, Esc cancels; the texture changes only
when it finishes)."""
from __future__ import annotations

import bpy

from .common import diffusion_folder, run_reported
from .worker import WorkerOperator


def _result(context):
    obj = context.active_object
    return obj if obj is not None and obj.type == "MESH" else None


class SHERT_OT_texture_from_cameras(bpy.types.Operator):
    """Texture the active result from the photographs of the selected cameras (else every camera with a background image), hidden surfaces excluded; unseen texels are filled"""

    bl_idname = "shert.texture_from_cameras"
    bl_label = "Texture from Cameras"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from ..services import photo_texturing

        obj = _result(context)
        props = context.scene.shert
        if obj is None:
            self.report({"ERROR"}, "Select the result (active) and optionally the cameras to use")
            return {"CANCELLED"}
        if not props.pack_texture and not bpy.data.filepath:
            self.report({"ERROR"}, "Save the .blend first (the texture is saved beside it), or enable Pack texture")
            return {"CANCELLED"}
        picked = [o for o in context.selected_objects if o.type == "CAMERA"]
        cameras = photo_texturing.camera_objects(picked or context.scene.objects)

        def work():
            from ..services.files import guarding_open_files

            views = photo_texturing.views_from_cameras(cameras)
            with guarding_open_files():  # a texture PNG saved beside the .blend never replaces a file it uses
                rep = photo_texturing.texture_from_photos(obj, views, int(props.texture), "classical",
                                                          pack=props.pack_texture)
            return f"{obj.name}: textured from {rep['views']} camera(s), {100 * rep['seen_share_of_atlas']:.0f}% " \
                   "of the atlas seen"

        return run_reported(self, work)


class SHERT_OT_repaint_mask(bpy.types.Operator):
    """Add a black repaint mask to the active result and switch to Texture Paint: paint white where the texture is to be repainted"""

    bl_idname = "shert.repaint_mask"
    bl_label = "Paint Repaint Mask"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from ..services import repaint

        obj = _result(context)
        if obj is None:
            self.report({"ERROR"}, "Select a textured result")
            return {"CANCELLED"}

        def work():
            img = repaint.add_mask_image(obj)
            if not bpy.app.background and context.mode != "PAINT_TEXTURE":
                bpy.ops.object.mode_set(mode="TEXTURE_PAINT")
                settings = context.scene.tool_settings.image_paint
                settings.mode = "MATERIAL"
                brush = settings.brush
                if brush is not None:
                    brush.color = (1.0, 1.0, 1.0)
            return f"paint white on {img.name} where the texture is to be repainted"

        return run_reported(self, work)


class SHERT_OT_repaint_texture(WorkerOperator, bpy.types.Operator):
    """Repaint the active result's texture with the diffusion model of the add-on preferences: the painted mask (or the whole texture) from the prompt"""

    bl_idname = "shert.repaint_texture"
    bl_label = "Repaint Texture"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT repaint"

    def prepare(self, context):
        from ..services import repaint

        obj = _result(context)
        if obj is None:
            self.report({"ERROR"}, "Select a textured result")
            return None
        p = context.scene.shert
        self._obj_name = obj.name
        return repaint.prepare_repaint(obj, diffusion_folder(), repaint.options(
            p.repaint_prompt, p.repaint_negative, p.repaint_seed, p.repaint_steps, p.repaint_strength),
            p.repaint_region)

    def finish(self, context, payload):
        from ..services import repaint

        obj = bpy.data.objects.get(self._obj_name)
        repaint.apply_repaint(obj, payload)
        return f"{obj.name}: texture repainted"


CLASSES = (SHERT_OT_texture_from_cameras, SHERT_OT_repaint_mask, SHERT_OT_repaint_texture)
