"""Photographs in Blender: camera objects as calibrated cameras (checked against Blender's own
projection) and the ``texture`` command end to end on a small stand-in result."""
import json

import numpy as np
import pytest

from test_photo_texture import BLUE, GREEN, behind_hand, front_camera, render, thigh_texels

bpy = pytest.importorskip("bpy")


@pytest.fixture
def blender():
    from shert_addon.blender import io as bio

    bio.reset_scene()
    yield bpy
    bio.reset_scene()


@pytest.mark.parametrize("fit,size", [("AUTO", (320, 240)), ("VERTICAL", (200, 300)), ("AUTO", (180, 300))])
def test_blender_camera_projects_as_blender_does(blender, fit, size):
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    from shert_addon.blender.camera import opencv_camera

    data = bpy.data.cameras.new("cam")
    data.lens, data.sensor_width, data.sensor_height, data.sensor_fit = 42.0, 36.0, 24.0, fit
    data.shift_x, data.shift_y = 0.08, -0.05
    cam = bpy.data.objects.new("cam", data)
    bpy.context.scene.collection.objects.link(cam)
    cam.location = (0.4, -3.0, 1.2)
    cam.rotation_euler = (1.45, 0.1, 0.2)
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    bpy.context.view_layer.update()
    ours = opencv_camera(cam, *size)
    points = np.random.default_rng(0).uniform([-0.5, -0.5, 0.2], [0.5, 0.5, 2.0], (20, 3))
    pix, z = ours.project(points)
    for p, (x, y), d in zip(points, pix, z):
        ndc = world_to_camera_view(scene, cam, Vector(p))
        assert abs(d - ndc.z) < 1e-5
        assert abs(x - (ndc.x * size[0] - 0.5)) < 1e-3
        assert abs(y - ((1 - ndc.y) * size[1] - 0.5)) < 1e-3


def save_png(path, image):
    img = bpy.data.images.new("photo", image.shape[1], image.shape[0], alpha=True)
    img.pixels.foreach_set(np.ascontiguousarray(image[::-1], np.float32).ravel())
    img.filepath_raw = str(path)
    img.file_format = "PNG"
    img.save()
    bpy.data.images.remove(img)


@pytest.fixture
def result_blend(blender, tmp_path):
    return write_result_blend(tmp_path)


def write_result_blend(tmp_path):
    """A stand-in result (the thigh and hand of test_photo_texture, flagged as a SHERT result on a
    rig) saved as ``result.blend``, its photograph as ``front.png`` and the camera JSON ``cams.json``."""
    from test_photo_texture import scene as scene_fixture

    from shert_addon.blender.mesh import new_mesh_object

    s = scene_fixture.__wrapped__()
    obj = new_mesh_object("person_shert", s["vertices"], s["faces"], s["uvs"])
    rig = bpy.data.objects.new("rig", None)
    bpy.context.scene.collection.objects.link(rig)
    obj.parent = rig
    obj["shert_result"] = True
    blend = tmp_path / "result.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    cam = front_camera()
    save_png(tmp_path / "front.png", render(cam, s["vertices"], s["faces"], s["colors"]))
    cams = {"cameras": [{"image": "front.png", "width": cam.width, "height": cam.height, "K": cam.K.tolist(),
                         "world_to_camera": cam.world_to_camera.tolist()}]}
    (tmp_path / "cams.json").write_text(json.dumps(cams))
    return tmp_path


def test_texture_command_occlusion_and_fill(result_blend):
    from shert_addon import cli
    from shert_addon.blender.material import scan_texture

    d = result_blend
    out = d / "textured.blend"
    assert cli.run(["texture", str(d / "result.blend"), "--cameras", str(d / "cams.json"), "--out", str(out),
                    "--resolution", "128"]) == 0
    bpy.ops.wm.open_mainfile(filepath=str(out))
    tex = scan_texture(bpy.data.objects["person_shert"])["image"][..., :3]
    shadow = behind_hand(128)
    thigh = thigh_texels(128) & ~shadow
    # seen thigh is blue; behind the hand it was unseen and is filled from the thigh, never green
    assert np.abs(np.median(tex[thigh], axis=0) - BLUE).max() < 0.03
    assert tex[shadow][:, 1].max() < 0.5 and np.abs(np.median(tex[shadow], axis=0) - BLUE).max() < 0.05
    assert bpy.data.objects["person_shert"].get("shert_texture_source") == "photos"


def test_texture_command_errors_write_nothing(result_blend, capsys):
    from shert_addon import cli

    d = result_blend
    out = d / "textured.blend"
    bad = json.loads((d / "cams.json").read_text())
    del bad["cameras"][0]["world_to_camera"]
    (d / "bad.json").write_text(json.dumps(bad))
    cases = [(["--cameras", str(d / "bad.json")], "world_to_camera"),
             (["--images", str(d / "front.png")], "--images needs --cameras"),
             (["--cameras", str(d / "cams.json"), "--images", str(d / "a.png")], "not found"),
             (["--cameras", str(d / "cams.json"), "--images", str(d / "a.png"), str(d / "b.png")],
              "2 image(s) for 1 camera(s)"),
             ([], "no camera with a photograph")]
    for extra, message in cases:
        capsys.readouterr()
        assert cli.run(["texture", str(d / "result.blend"), "--out", str(out), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len([e for e in err if e.startswith("shert: error:")]) == 1 and message in err[-1], err
        assert not out.exists()


def test_operators_texture_from_a_blender_camera_and_refuse_repaint_without_weights(addon, tmp_path, monkeypatch):
    """The panel's buttons: Texture from Cameras with a Blender camera whose background image is
    the photograph (same calibration as the JSON test), Paint Repaint Mask, and Repaint Texture
    greyed out without a weights folder and refused with a folder that holds no weights, leaving
    the texture as it was."""
    from shert_addon.ui import op_texture

    from shert_addon.blender.material import scan_texture

    d = write_result_blend(tmp_path)
    obj = bpy.data.objects["person_shert"]
    data = bpy.data.cameras.new("front")
    data.sensor_fit, data.sensor_width = "AUTO", 36.0
    data.lens = 600.0 / 256 * 36.0                                  # f = 600 px at 256 px
    cam = bpy.data.objects.new("front", data)
    bpy.context.scene.collection.objects.link(cam)
    cam.location, cam.rotation_euler = (0.0, -2.0, 0.0), (np.pi / 2, 0.0, 0.0)
    bg = data.background_images.new()
    bg.image = bpy.data.images.load(str(d / "front.png"))
    bpy.context.view_layer.update()
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.shert.texture_from_cameras() == {"FINISHED"}
    tex = scan_texture(obj)["image"][..., :3]
    R = int(bpy.context.scene.shert.texture)
    assert tex.shape[0] == R
    thigh, shadow = thigh_texels(R) & ~behind_hand(R), behind_hand(R)
    assert np.abs(np.median(tex[thigh], axis=0) - BLUE).max() < 0.03
    assert tex[shadow][:, 1].max() < 0.5
    assert bpy.ops.shert.repaint_mask() == {"FINISHED"}
    assert bpy.data.images.get("person_shert_repaint_mask") is not None
    bpy.context.scene.shert.repaint_region = "all"
    with pytest.raises(RuntimeError, match="poll.*diffusion weights folder in Edit > Preferences"):
        bpy.ops.shert.repaint_texture()                        # no weights folder in the preferences
    monkeypatch.setattr(op_texture, "diffusion_folder", lambda: str(tmp_path))  # a folder without the weights
    with pytest.raises(RuntimeError, match="missing unet/"):
        bpy.ops.shert.repaint_texture()
    assert np.array_equal(scan_texture(obj)["image"][..., :3], tex)
