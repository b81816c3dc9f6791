"""Add-on preferences: where the user's own SMPL-X model files are."""
from __future__ import annotations

import importlib.util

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
        layout = self.layout
        layout.prop(self, "smplx_folder")
        layout.prop(self, "diffusion_folder")
        if importlib.util.find_spec("torch") is not None:  # no import: torch takes seconds to load
            layout.label(text="PyTorch found: Fit Body to Scan is available", icon="CHECKMARK")
        else:
            layout.label(text="PyTorch not installed: registration works; see the README for the one-step "
                         "install that enables Fit Body to Scan", icon="INFO")


CLASSES = (SHERT_AP_preferences,)
