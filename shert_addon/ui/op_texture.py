"""Texture operators under the result: colour from camera photographs, the repaint mask,
and the diffusion repaint (the array work in the worker thread: progress, Esc cancels; the
texture changes only when it finishes)."""
from __future__ import annotations

import bpy

from .common import diffusion_folder, poll_mesh_with_uvs, poll_texture_destination, poll_textured_result, refuse
from .guard import GuardedOperator
from .worker import WorkerOperator


def _cameras(context) -> list:
    """The selected cameras, else every camera of the scene (cheap: no image is read)."""
    picked = [o for o in context.selected_objects if o.type == "CAMERA"]
    return picked or [o for o in context.scene.objects if o.type == "CAMERA"]


class SHERT_OT_texture_from_cameras(WorkerOperator, bpy.types.Operator):
    """Texture the active result from the photographs of the selected cameras (else every camera with a background image), hidden surfaces excluded; unseen texels are filled"""

    bl_idname = "shert.texture_from_cameras"
    bl_label = "Texture from Cameras"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT texture from cameras"

    @classmethod
    def poll(cls, context):
        if not (poll_mesh_with_uvs(cls, context) and poll_texture_destination(cls, context)):
            return False
        return bool(_cameras(context)) or refuse(cls, "Add a camera whose background image is the photograph "
                                                      "(or select the cameras to use)")

    def prepare(self, context):
        from ..services import photo_texturing

        self._obj = context.active_object
        views = photo_texturing.views_from_cameras(photo_texturing.camera_objects(_cameras(context)))
        surface = photo_texturing.read_result_surface(self._obj, "classical")
        resolution, self._views = int(context.scene.shert.texture), len(views)
        return lambda progress: photo_texturing.photo_texture_arrays(surface, views, resolution, progress)

    def finish(self, context, out) -> str:
        from ..services.files import guarding_open_files
        from ..services.texturing import apply_texture

        with guarding_open_files():  # a texture PNG saved beside the .blend never replaces a file it uses
            apply_texture(self._obj, out["texture"], "photos", pack=context.scene.shert.pack_texture)
        return (f"{self._obj.name}: textured from {self._views} camera(s), {100 * out['seen_share']:.0f}% "
                "of the atlas seen")


class SHERT_OT_repaint_mask(GuardedOperator, bpy.types.Operator):
    """Add a black repaint mask to the active result and switch to Texture Paint: paint white where the texture is to be repainted"""

    bl_idname = "shert.repaint_mask"
    bl_label = "Paint Repaint Mask"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT repaint mask"

    @classmethod
    def poll(cls, context):
        return poll_textured_result(cls, context)

    def run(self, context):
        from ..services import repaint

        img = repaint.add_mask_image(context.active_object)
        if not bpy.app.background and context.mode != "PAINT_TEXTURE":
            bpy.ops.object.mode_set(mode="TEXTURE_PAINT")
            settings = context.scene.tool_settings.image_paint
            settings.mode = "MATERIAL"
            brush = settings.brush
            if brush is not None:
                brush.color = (1.0, 1.0, 1.0)
        return f"paint white on {img.name} where the texture is to be repainted"


class SHERT_OT_repaint_texture(WorkerOperator, bpy.types.Operator):
    """Repaint the active result's texture with the diffusion model of the add-on preferences: the painted mask (or the whole texture) from the prompt"""

    bl_idname = "shert.repaint_texture"
    bl_label = "Repaint Texture"
    bl_options = {"REGISTER", "UNDO"}
    work_title = "SHERT repaint"

    @classmethod
    def poll(cls, context):
        from ..services.repaint import MASK_SUFFIX

        if not poll_textured_result(cls, context):
            return False
        if not diffusion_folder():
            return refuse(cls, "Set the diffusion weights folder in Edit > Preferences > Add-ons > SHERT first")
        obj, region = context.active_object, context.scene.shert.repaint_region
        if region == "painted" and bpy.data.images.get(obj.name + MASK_SUFFIX) is None:
            return refuse(cls, "Paint a repaint mask first (Paint Repaint Mask), or choose Whole Texture")
        return True

    def prepare(self, context):
        from ..services import repaint

        self._obj = context.active_object
        p = context.scene.shert
        return repaint.prepare_repaint(self._obj, diffusion_folder(), repaint.options(
            p.repaint_prompt, p.repaint_negative, p.repaint_seed, p.repaint_steps, p.repaint_strength),
            p.repaint_region)

    def finish(self, context, texture) -> str:
        from ..services import repaint

        repaint.apply_repaint(self._obj, texture)
        return f"{self._obj.name}: texture repainted"


CLASSES = (SHERT_OT_texture_from_cameras, SHERT_OT_repaint_mask, SHERT_OT_repaint_texture)
