"""Settings stored with the .blend: per scene (registration settings) and per body
armature (shape parameters, edited with sliders that update the body)."""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty,
                       PointerProperty, StringProperty)

from ..services.settings import CompletionSettings, RegistrationSettings, SNSSettings

_DEFAULT_SNS = SNSSettings()
_DEFAULT_COMPLETION = CompletionSettings()


def _shape_changed(item, context):
    from ..services import scene

    rig = item.id_data
    if getattr(rig, "type", None) != "ARMATURE" or rig.shert_body.updating:
        return
    values = [s.value for s in rig.shert_body.shape]
    try:
        scene.set_rig_shape(rig, values)
    except Exception as exc:  # noqa: BLE001 - an update callback must not raise
        print(f"SHERT: could not update the body shape: {exc}")


class SHERT_PG_shape_item(bpy.types.PropertyGroup):
    value: FloatProperty(name="Value", update=_shape_changed, soft_min=-3.0, soft_max=3.0)


class SHERT_PG_body(bpy.types.PropertyGroup):
    """Shape parameters of a body armature, one slider each (names from the body model)."""

    shape: CollectionProperty(type=SHERT_PG_shape_item)
    updating: BoolProperty(default=False, options={"HIDDEN", "SKIP_SAVE"})


class SHERT_PG_settings(bpy.types.PropertyGroup):
    body_model: EnumProperty(name="Body model", items=[
        ("ANNY", "Default body (anny)", "The embedded free body model (Apache-2.0 / CC0)"),
        ("SMPLX", "SMPL-X", "Your own SMPL-X model files (folder set in the add-on preferences)")], default="ANNY")
    gender: EnumProperty(name="Gender", items=[("neutral", "Neutral", ""), ("female", "Female", ""),
                                               ("male", "Male", "")], default="neutral")
    query_range: FloatProperty(name="Query range", description="SNS ray length as a fraction of body height",
                               default=_DEFAULT_SNS.query_range_rel, min=0.005, max=0.5, precision=3)
    t_angle: FloatProperty(name="Max normal angle", description="Cull sampled triangles turned more than this "
                           "(radians) from the template's", default=_DEFAULT_SNS.t_angle, min=0.05, max=3.1416)
    t_area: FloatProperty(name="Max area ratio", default=_DEFAULT_SNS.t_area, min=1.0, max=100.0)
    t_edge: FloatProperty(name="Max edge ratio", default=_DEFAULT_SNS.t_edge, min=1.0, max=100.0)
    t_connect: IntProperty(name="Min component faces", default=_DEFAULT_SNS.t_connect, min=0)
    completion: EnumProperty(name="Completion", items=[("biharmonic", "Biharmonic", "Smoothest fill"),
                                                       ("harmonic", "Harmonic", "Faster, flatter fill")],
                             default=_DEFAULT_COMPLETION.method)
    learned_completion: BoolProperty(name="Learned completion", description="Fill holes with the trained UV "
                                     "U-Net (needs the shipped weights; PyTorch runs it when installed, numpy "
                                     "otherwise); off: the fill chosen above", default=False)
    dilate: IntProperty(name="Dilate holes", description="Grow holes by this many vertex rings before filling",
                        default=_DEFAULT_COMPLETION.dilate_rings, min=0, max=20)
    replace_face: BoolProperty(name="Face", default="face" in _DEFAULT_COMPLETION.replace)
    replace_hands: BoolProperty(name="Hands", default="hands" in _DEFAULT_COMPLETION.replace)
    replace_feet: BoolProperty(name="Feet", default="feet" in _DEFAULT_COMPLETION.replace)
    garment: EnumProperty(name="Skirt / dress", items=[
        ("template", "Legs from the body", "A detected skirt or dress is left out: the legs under it come from the "
         "body model (animatable legs; the garment is not in the result)"),
        ("follow", "Follow the garment", "Sample the skirt or dress like any surface (the legs take its shape)")],
        default="template")
    refit_rounds: IntProperty(name="Fit-SNS rounds", description="Fit <-> SNS alternation: after sampling, refit the "
                              "body's pose and shape to the sampled surface and sample again (needs PyTorch). The "
                              "body armature takes the refined pose and shape (Ctrl+Z undoes); 0 keeps it exactly "
                              "as posed", default=2, min=0, max=5)
    refit_always: BoolProperty(name="Rounds on covered scans", description="Run the fit-SNS rounds even when the "
                               "first sampling covers 90% of the body or more (by default they are skipped there: "
                               "the fit already matches the scan)", default=False)
    refine_iterations: IntProperty(name="Refinement passes", description="Learned refinement after completion "
                                   "(paper stage 4: a UV U-Net reads front / back renders of the scan and adds "
                                   "detail to the smoothed result; needs the shipped weights, runs with or "
                                   "without PyTorch); 0: off",
                                   default=0, min=0, max=5)
    texture_resolution: EnumProperty(name="Texture", items=[("512", "512", ""), ("1024", "1024", ""),
                                                            ("2048", "2048", "")], default="1024")
    pack_texture: BoolProperty(name="Pack texture", description="Pack the texture into the .blend (else save "
                               "it next to the .blend)", default=True)
    params_path: StringProperty(name="Parameters", subtype="FILE_PATH")
    # texture from photographs and diffusion repaint (op_texture)
    repaint_prompt: StringProperty(name="Prompt", description="What the repainted texture shows")
    repaint_negative: StringProperty(name="Negative", description="What it must not show")
    repaint_seed: IntProperty(name="Seed", default=0, min=0)
    repaint_steps: IntProperty(name="Steps", description="DDIM steps", default=30, min=1, max=200)
    repaint_strength: FloatProperty(name="Strength", description="1: from noise; lower keeps more of the texture",
                                    default=1.0, min=0.01, max=1.0)
    repaint_region: EnumProperty(name="Region", items=[
        ("painted", "Painted Mask", "only where the repaint mask is painted white (Paint Repaint Mask)"),
        ("all", "Whole Texture", "text-only: repaint everything")], default="painted")

    def registration_settings(self) -> RegistrationSettings:
        s = RegistrationSettings()
        s.sns.query_range_rel = self.query_range
        s.sns.t_angle, s.sns.t_area, s.sns.t_edge, s.sns.t_connect = self.t_angle, self.t_area, self.t_edge, self.t_connect
        s.garment, s.refit_rounds = self.garment, int(self.refit_rounds)
        if self.refit_always:
            s.refit_skip_coverage = None
        s.refine_iterations = int(self.refine_iterations)
        s.completion.method = "learned" if self.learned_completion else self.completion
        s.completion.dilate_rings = self.dilate
        s.completion.replace = tuple(p for p, on in (("face", self.replace_face), ("hands", self.replace_hands),
                                                     ("feet", self.replace_feet)) if on)
        return s


CLASSES = (SHERT_PG_shape_item, SHERT_PG_body, SHERT_PG_settings)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.shert = PointerProperty(type=SHERT_PG_settings)
    bpy.types.Object.shert_body = PointerProperty(type=SHERT_PG_body)


def unregister():
    del bpy.types.Object.shert_body
    del bpy.types.Scene.shert
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
