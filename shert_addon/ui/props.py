"""Settings stored with the .blend: per scene (the registration settings, derived from
``services.settings``, and the panel's own: body model, texture packing, repaint) and per
body armature (shape parameters, edited with sliders that update the body)."""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty,
                       PointerProperty, StringProperty)

from ..services import settings as schema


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


def blender_property(s: schema.Setting):
    """The Blender property of one panel setting: its label, help (with the unit), default
    and range as the schema gives them."""
    default = schema.default(s) if s.panel_default is None else s.panel_default
    label = s.label or s.name.replace("_", " ").capitalize()
    description = s.help[0].upper() + s.help[1:] + (f" ({s.unit})" if s.unit else "")
    if s.kind == "float":
        low = s.panel_low if s.panel_low is not None else s.low
        high = s.panel_high if s.panel_high is not None else s.high
        return FloatProperty(name=label, description=description, default=float(default), precision=3,
                             **({"min": low} if low is not None else {}), **({"max": high} if high is not None else {}))
    if s.kind == "int":
        high = s.panel_high if s.panel_high is not None else s.high
        return IntProperty(name=label, description=description, default=int(default),
                           **({"min": int(s.low)} if s.low is not None else {}), **({"max": int(high)} if high else {}))
    if s.kind == "bool":
        return BoolProperty(name=label, description=description, default=bool(default))
    if s.kind == "choice":
        return EnumProperty(name=label, description=description, default=default,
                            items=[(c, c.capitalize(), "") for c in s.choices])
    if s.kind == "parts":
        return EnumProperty(name=label, description=description, options={"ENUM_FLAG"}, default=set(default),
                            items=[(c, c.capitalize(), "") for c in s.choices])
    return StringProperty(name=label, description=description, subtype="FILE_PATH")


def panel_values(props) -> dict:
    """{name: value} of the panel's schema settings (an empty path: the default file)."""
    values = {}
    for s in schema.on(schema.PANEL):
        value = getattr(props, s.name)
        if s.kind == "parts":
            value = tuple(p for p in s.choices if p in value)
        elif s.kind == "path":
            value = bpy.path.abspath(value) if value else None
        values[s.name] = value
    return values


class SHERT_PG_settings(bpy.types.PropertyGroup):
    __annotations__ = {s.name: blender_property(s) for s in schema.on(schema.PANEL)}
    body_model: EnumProperty(name="Body model", items=[
        ("ANNY", "Default body (anny)", "The embedded free body model (Apache-2.0 / CC0)"),
        ("SMPLX", "SMPL-X", "Your own SMPL-X model files (folder set in the add-on preferences)")], default="ANNY")
    gender: EnumProperty(name="Gender", items=[("neutral", "Neutral", ""), ("female", "Female", ""),
                                               ("male", "Male", "")], default="neutral")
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

    def registration_settings(self):
        """The method's settings the panel shows (``services.settings.to_registration``)."""
        return schema.to_registration(panel_values(self))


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
