"""Add-on preferences: where the user's own SMPL-X model files and diffusion weights are, and
what this installation bundles and can do (nothing here downloads anything)."""
from __future__ import annotations

import bpy
from bpy.props import StringProperty

from .common import ADDON_ID


class SHERT_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    smplx_folder: StringProperty(name="SMPL-X folder", subtype="DIR_PATH",
                                 description="Folder with your SMPLX_NEUTRAL.npz / SMPLX_FEMALE.npz / SMPLX_MALE.npz "
                                 "(download them from the SMPL-X website under its licence; never bundled)")
    diffusion_folder: StringProperty(name="Diffusion weights", subtype="DIR_PATH",
                                     description="Local folder in diffusers' layout: unet/, vae/, text_encoder/, "
                                     "tokenizer/, controlnet/ (nothing is downloaded)")

    def draw(self, context):
        from ..services import capabilities

        layout = self.layout
        layout.prop(self, "smplx_folder")
        layout.prop(self, "diffusion_folder")
        box = layout.box()
        box.label(text="Features")
        for f in capabilities.features(self.smplx_folder, self.diffusion_folder):
            row = box.row()
            row.label(text=f.name, icon="CHECKMARK" if f.available else "X")
            row.label(text=f.note)
        box = layout.box()
        box.label(text="Bundled and found packages (nothing is downloaded)")
        for c in capabilities.components():
            row = box.row()
            row.label(text=c.name, icon="PACKAGE" if c.present else "BLANK1")
            row.label(text=c.version if c.present else "not installed")
            row.label(text=c.licence)


CLASSES = (SHERT_AP_preferences,)
