"""The "SHERT" tab of the 3D viewport's N-panel."""
from __future__ import annotations

import bpy

from .common import active_body


class SHERT_PT_main(bpy.types.Panel):
    bl_label = "SHERT"
    bl_idname = "SHERT_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SHERT"

    def draw(self, context):
        settings = context.scene.shert
        rig = active_body(context)
        self.draw_body(self.layout.box(), settings, rig)
        self.draw_fit(self.layout.box(), context, rig)
        self.draw_register(self.layout.box(), settings, rig)
        self.draw_result(self.layout.box(), settings)

    @staticmethod
    def draw_body(box, settings, rig) -> None:
        box.label(text="Body", icon="ARMATURE_DATA")
        box.prop(settings, "body_model", text="")
        if settings.body_model == "SMPLX":
            box.prop(settings, "gender")
        box.operator("shert.add_body", icon="ADD")
        if rig is not None:
            col = box.column(align=True)
            col.label(text=f"{rig.name}: shape")
            for item in rig.shert_body.shape:
                col.prop(item, "value", text=item.name, slider=True)
            row = box.row(align=True)
            row.operator("shert.load_body_params", text="Load Params", icon="IMPORT")
            row.operator("shert.save_body_params", text="Save Params", icon="EXPORT")

    @staticmethod
    def draw_fit(box, context, rig) -> None:
        from ..services.texturing import EXCLUDE_NAME

        box.label(text="Fit", icon="CON_ARMATURE")
        box.operator("shert.fit_body", icon="ORIENTATION_GIMBAL")
        row = box.row(align=True)
        row.operator("shert.show_landmarks", icon="EMPTY_AXIS")
        row.operator("shert.refit_body", icon="FILE_REFRESH")
        masked = [o.name for o in context.selected_objects if o.type == "MESH" and EXCLUDE_NAME in (
            *o.vertex_groups.keys(), *o.data.attributes.keys())]
        box.label(text=f"{masked[0]}: '{EXCLUDE_NAME}' left out" if masked else
                  f"Hair, props: paint a vertex group '{EXCLUDE_NAME}'", icon="MOD_MASK")
        if rig is not None and "shert_fit_score" in rig:
            box.label(text=f"fit score {rig['shert_fit_score']:.2f} (lower is better)")
            if rig.get("shert_fit_warnings"):
                box.label(text=str(rig["shert_fit_warnings"])[:80], icon="ERROR")

    @staticmethod
    def draw_register(box, settings, rig) -> None:
        """The Register button and the schema's panel settings, one column per group."""
        from ..services import learned
        from ..services import settings as schema

        box.label(text="Register", icon="MOD_SHRINKWRAP")
        label = "Register to SMPL-X" if rig is not None and rig.get("shert_body_model") == "smplx" else "Register to Body"
        box.operator("shert.register_scan", text=label, icon="PLAY")
        notes = {"completion": None if settings.completion != "learned" else learned.learned_unavailable(),
                 "refine": None if settings.refine == 0 else learned.learned_unavailable(network="refinement")}
        group, col = None, None
        for s in schema.on(schema.PANEL):
            if s.group != group:
                group, col = s.group, box.column(align=True)
            if s.kind == "parts":
                row = col.row(align=True)
                row.label(text=f"{s.label}:")
                row.prop(settings, s.name, toggle=True)
            else:
                col.prop(settings, s.name)
            if notes.get(s.name):
                col.label(text=f"{s.label}: {notes[s.name]}", icon="INFO")
        box.prop(settings, "pack_texture")

    @staticmethod
    def draw_result(box, settings) -> None:
        box.label(text="Result", icon="OUTLINER_OB_MESH")
        box.operator("shert.make_lods", icon="MOD_DECIM")
        box.operator("shert.export_result", icon="EXPORT")
        box.operator("shert.bake_pose_correctives", icon="SHAPEKEY_DATA")
        box.operator("shert.swap_parts", icon="MOD_MESHDEFORM")
        box.operator("shert.animate", icon="ARMATURE_DATA")
        col = box.column(align=True)
        col.operator("shert.texture_from_cameras", icon="OUTLINER_OB_CAMERA")
        col.operator("shert.repaint_mask", icon="BRUSH_DATA")
        col.prop(settings, "repaint_prompt")
        col.prop(settings, "repaint_negative")
        row = col.row(align=True)
        row.prop(settings, "repaint_seed")
        row.prop(settings, "repaint_steps")
        col.prop(settings, "repaint_strength", slider=True)
        col.prop(settings, "repaint_region", text="")
        col.operator("shert.repaint_texture", icon="SHADERFX")


CLASSES = (SHERT_PT_main,)
