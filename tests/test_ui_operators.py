"""The operators' polls (each says why its button is grey), the one error and rollback
wrapper (ui/guard.py: a failed run leaves bpy.data as it was; re-raised under the test flag)
and the worker's run state (ui/worker.py), driven headless."""
import time

import bpy
import numpy as np
import pytest

from shert_addon.blender.mesh import new_mesh_object
from shert_addon.blender.result import remove_objects
from shert_addon.services import scene
from shert_addon.ui import common, guard
from shert_addon.ui.worker import FollowUp, WorkerRun

KINDS = ("objects", "meshes", "armatures", "materials", "images", "actions", "collections", "cameras")


def data_names() -> dict:
    return {k: sorted(i.name for i in getattr(bpy.data, k)) for k in KINDS}


def operator_classes() -> list:
    from shert_addon import ui

    return [cls for m in ui._MODULES for cls in m.CLASSES if issubclass(cls, bpy.types.Operator)]


def select(*objects, active=None):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    bpy.context.view_layer.objects.active = active


def op(idname):
    return getattr(bpy.ops.shert, idname.split(".")[1])


def greyed(idname, words):
    """The operator's poll fails, and a call says why (the poll's message)."""
    assert not op(idname).poll(), f"{idname} should be greyed out"
    with pytest.raises(RuntimeError, match=r"poll\(\) .*" + words):
        op(idname)()


@pytest.fixture(scope="module")
def stage(addon):
    """A body armature, a plain scan mesh, a fake result on the body (custom properties only,
    which is all the polls read) and a mesh without UVs."""
    rig = scene.add_body("anny")
    square = (np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]))
    uvs = np.tile(np.array([[0, 0], [1, 0], [1, 1]], float), (2, 1, 1))
    scan = new_mesh_object("poll_scan", *square)
    other = new_mesh_object("poll_scan2", *square)
    result = new_mesh_object("poll_result", *square, uvs)
    result.parent, result["shert_result"] = rig, True
    bare = new_mesh_object("poll_bare", *square)
    return dict(rig=rig, scan=scan, other=other, result=result, bare=bare)


def test_every_operator_has_its_own_poll():
    classes = operator_classes()
    assert len(classes) == 15
    assert [c.__name__ for c in classes if "poll" not in c.__dict__] == []


def test_each_poll_says_what_to_do(stage, monkeypatch):
    rig, scan, other, result, bare = (stage[k] for k in ("rig", "scan", "other", "result", "bare"))
    props = bpy.context.scene.shert
    checked = set()

    def case(idname, words):
        greyed(idname, words)
        checked.add(idname)

    select()  # nothing selected, nothing active
    for idname in ("shert.refit_body", "shert.load_body_params", "shert.save_body_params", "shert.animate",
                   "shert.register_scan"):
        case(idname, r"Make a SHERT body armature active \(Add Body")
    for idname in ("shert.make_lods", "shert.export_result", "shert.bake_pose_correctives", "shert.swap_parts"):
        case(idname, "Make a registered SHERT result active first")
    case("shert.fit_body", "Select the scan: exactly one mesh or volume object")
    case("shert.texture_from_cameras", "a mesh with a UV map")
    case("shert.repaint_mask", "Make a textured SHERT result active")
    case("shert.repaint_texture", "Make a textured SHERT result active")

    select(scan, other, rig, active=rig)  # two scans besides the body
    case("shert.register_scan", r"Select exactly one scan mesh besides the body")
    case("shert.fit_body", r"Select exactly one scan mesh besides the body")
    case("shert.show_landmarks", "Fit a body first")
    select(scan, rig, active=rig)
    assert op("shert.register_scan").poll() and op("shert.refit_body").poll() and op("shert.fit_body").poll()
    props.pack_texture = False  # neither packed nor a saved .blend to save it beside
    try:
        case("shert.register_scan", r"Save the .blend first .* or enable Pack texture")
    finally:
        props.pack_texture = True

    props.body_model = "SMPLX"  # no SMPL-X folder in the preferences
    try:
        case("shert.add_body", "Set the SMPL-X folder")
        select(scan, active=scan)
        case("shert.fit_body", "Set the SMPL-X folder")
    finally:
        props.body_model = "ANNY"
    assert op("shert.add_body").poll() and op("shert.fit_body").poll()

    select(result, active=result)  # an anny result alone
    case("shert.bake_pose_correctives", r"Only SMPL-X results have pose correctives \(this result's body is anny")
    case("shert.swap_parts", "Select the donor result, then Ctrl\\+click the result that receives the parts")
    select(scan, result, active=result)  # the donor is no result
    case("shert.swap_parts", "two registered SHERT results")
    assert op("shert.make_lods").poll() and op("shert.export_result").poll() and op("shert.animate").poll()
    case("shert.texture_from_cameras", "Add a camera whose background image is the photograph")

    from shert_addon.blender.material import make_texture_material

    make_texture_material(result, np.full((8, 8, 3), 0.5, np.float32), "poll_texture")
    assert op("shert.repaint_mask").poll()
    case("shert.repaint_texture", "Set the diffusion weights folder")
    from shert_addon.ui import op_texture

    monkeypatch.setattr(op_texture, "diffusion_folder", lambda: "/a/weights/folder")
    case("shert.repaint_texture", r"Paint a repaint mask first \(Paint Repaint Mask\), or choose Whole Texture")
    select(bare, active=bare)
    case("shert.repaint_mask", "Make a textured SHERT result active")
    assert checked == {c.bl_idname for c in operator_classes()}  # every operator's "no" was seen


# ---------------------------------------------------------------------------- the wrapper
def test_guarded_removes_what_a_failed_step_made_and_reraises_under_the_test_flag(addon, monkeypatch, capsys):
    before = data_names()

    def make_then(exc):
        def work():
            obj = new_mesh_object("doomed", np.eye(3), np.array([[0, 1, 2]]))
            obj.data.materials.append(bpy.data.materials.new("doomed_mat"))
            bpy.data.images.new("doomed_img", 4, 4)
            bpy.data.actions.new("doomed_action")
            bpy.data.collections.new("doomed_coll")
            raise exc
        return work

    out = guard.guarded(make_then(ValueError("the scan is too small: scan it again")), "SHERT test")
    assert (out.status, out.level, out.message) == ("CANCELLED", "ERROR", "the scan is too small: scan it again")
    assert data_names() == before
    out = guard.guarded(make_then(ZeroDivisionError("boom")), "SHERT test")
    assert out.message == "SHERT test failed: ZeroDivisionError: boom"
    assert "Traceback" in capsys.readouterr().err  # an unexpected error's traceback on the console
    assert data_names() == before
    monkeypatch.setattr(guard, "RAISE_ERRORS", True)
    with pytest.raises(ZeroDivisionError, match="boom"):
        guard.guarded(make_then(ZeroDivisionError("boom")))
    assert data_names() == before
    ok = guard.guarded(lambda: ("WARNING", "done, with a warning"))
    assert (ok.status, ok.level, ok.message) == ("FINISHED", "WARNING", "done, with a warning")


def test_add_body_goes_through_the_wrapper(addon, monkeypatch):
    from shert_addon.ui import op_add_body

    def boom(context, obj):
        raise RuntimeError("forced failure after the body was built")

    monkeypatch.setattr(op_add_body, "select_only", boom)
    before = data_names()
    with pytest.raises(RuntimeError, match="SHERT add body failed: RuntimeError: forced failure"):
        bpy.ops.shert.add_body()
    assert data_names() == before
    monkeypatch.setattr(guard, "RAISE_ERRORS", True)
    with pytest.raises(RuntimeError, match="(?s)Traceback.*RuntimeError: forced failure"):
        bpy.ops.shert.add_body()
    assert data_names() == before


# ---------------------------------------------------------------------------- the worker's run
def run_until_done(run, finish, timeout=60.0):
    t = time.perf_counter()
    while (outcome := run.tick(finish)) is None:
        assert time.perf_counter() - t < timeout
        time.sleep(0.01)
    return outcome


def test_worker_run_finishes_cancels_and_rolls_back(addon):
    import threading

    run = WorkerRun(lambda progress: (progress(0.5, "half"), 42)[1], "SHERT test")
    assert run_until_done(run, lambda payload: f"got {payload}").message == "got 42"

    started = threading.Event()

    def forever(progress):
        started.set()
        while True:
            progress(0.3, "working")
            time.sleep(0.01)

    run = WorkerRun(forever, "SHERT test")
    started.wait(5)
    run.cancel()  # Esc while the job runs: the progress callback stops it
    out = run_until_done(run, lambda payload: pytest.fail("finish must not run after Esc"))
    assert (out.status, out.message) == ("CANCELLED", "SHERT test cancelled")

    out = run_until_done(WorkerRun(lambda progress: 1 / 0, "SHERT test"), str)
    assert out.message == "SHERT test failed: ZeroDivisionError: division by zero"

    before = data_names()

    def finish_fails(payload):
        new_mesh_object("half_built", np.eye(3), np.array([[0, 1, 2]]))
        raise ValueError("could not finish: say what to fix")

    out = run_until_done(WorkerRun(lambda progress: None, "SHERT test"), finish_fails)
    assert out.message == "could not finish: say what to fix" and data_names() == before


def test_a_follow_up_completes_or_is_abandoned(addon):
    from concurrent.futures import Future

    calls = []

    def two_phase(fail=False):
        pending = Future()

        def finish(payload):
            obj = new_mesh_object("phase_one", np.eye(3), np.array([[0, 1, 2]]))
            calls.append("built")

            def complete():
                if fail:
                    raise OSError("the texture could not be written")
                calls.append(f"completed with {pending.result()}")
                return "two phases done"

            def abandon():
                calls.append("abandoned")
                remove_objects([obj])

            return FollowUp(pending, complete, abandon, "waiting")
        return pending, finish

    before = data_names()
    pending, finish = two_phase()
    run = WorkerRun(lambda progress: None, "SHERT test")
    while run.follow_up is None:
        assert run.tick(finish) is None  # built, the rest still pending
        time.sleep(0.01)
    assert run.tick(finish) is None and run.message == "waiting" and "phase_one" in bpy.data.objects
    pending.set_result("the texture")
    assert run_until_done(run, finish).message == "two phases done"
    assert calls == ["built", "completed with the texture"]
    remove_objects([bpy.data.objects["phase_one"]])

    for fail in (False, True):  # Esc while waiting, or a failing second phase: the first is undone
        calls.clear()
        pending, finish = two_phase(fail)
        run = WorkerRun(lambda progress: None, "SHERT test")
        while run.follow_up is None:
            run.tick(finish)
            time.sleep(0.01)
        if fail:
            pending.set_result("the texture")
        else:
            run.cancel()
        out = run_until_done(run, finish)
        assert out.status == "CANCELLED" and calls == ["built", "abandoned"]
        assert out.message == ("the texture could not be written" if fail else "SHERT test cancelled")
        assert data_names() == before


# ---------------------------------------------------------------------------- forced failures of the long operators
def image_then_fail(obj, texture, name, pack=True, directory=None):
    """A stand-in for ``make_texture_material`` that fails half way (the image and material made)."""
    bpy.data.images.new(name, 8, 8)
    bpy.data.materials.new(name)
    raise OSError("No space left on device (forced)")


def test_swap_parts_failure_leaves_nothing(addon, anny_body, anny_subtemplate, monkeypatch):
    from test_part_swap import RINGS, fake_result, offsets

    from shert_addon.services import part_swap

    st = anny_subtemplate
    target = fake_result("failing_target", st, anny_body.default_shape(), offsets(st, 1), (1.0, 0.0, 0.0))
    donor = fake_result("failing_donor", st, anny_body.default_shape(), offsets(st, 2), (0.0, 0.0, 1.0))
    select(donor, target, active=target)
    monkeypatch.setattr(part_swap, "make_texture_material", image_then_fail)
    before = data_names()
    with pytest.raises(RuntimeError, match=r"No space left on device \(forced\)"):
        bpy.ops.shert.swap_parts(parts={"face"}, rings=RINGS)
    assert data_names() == before  # the copy, its mesh, the image and the material are gone
    monkeypatch.setattr(guard, "RAISE_ERRORS", True)
    with pytest.raises(RuntimeError, match="(?s)Traceback.*OSError: No space left"):
        bpy.ops.shert.swap_parts(parts={"face"}, rings=RINGS)
    assert data_names() == before


def test_apply_motion_failure_leaves_no_action(addon, tmp_path, monkeypatch):
    from test_motion import random_motion, write_motion

    from shert_addon.services import animation

    rig = scene.add_body("anny", with_mesh=False)
    select(rig, active=rig)
    path = write_motion(tmp_path / "walk.npz", *random_motion(1))
    real = animation.pose_action

    def keyed_then_fail(*args, **kwargs):
        real(*args, **kwargs)
        raise RuntimeError("forced failure after keying")

    monkeypatch.setattr(animation, "pose_action", keyed_then_fail)
    before = data_names()
    with pytest.raises(RuntimeError, match="SHERT motion failed: RuntimeError: forced failure after keying"):
        bpy.ops.shert.animate(filepath=str(path))
    assert data_names() == before and rig.animation_data.action is None
    monkeypatch.setattr(guard, "RAISE_ERRORS", True)
    with pytest.raises(RuntimeError, match="(?s)Traceback.*forced failure after keying"):
        bpy.ops.shert.animate(filepath=str(path))
    assert data_names() == before
    monkeypatch.undo()
    assert bpy.ops.shert.animate(filepath=str(path)) == {"FINISHED"}  # the worker operator, run synchronously
    assert rig.animation_data.action.name == "walk"


def test_texture_from_cameras_failure_leaves_the_texture_as_it_was(addon, tmp_path, monkeypatch):
    from test_photo_texture_blender import write_result_blend

    from shert_addon.blender.material import make_texture_material, scan_texture
    from shert_addon.services import texturing

    d = write_result_blend(tmp_path)
    obj = bpy.data.objects["person_shert"]
    make_texture_material(obj, np.full((64, 64, 3), 0.25, np.float32), "old_texture")
    data = bpy.data.cameras.new("front")
    data.sensor_fit, data.sensor_width, data.lens = "AUTO", 36.0, 600.0 / 256 * 36.0
    cam = bpy.data.objects.new("front", data)
    bpy.context.scene.collection.objects.link(cam)
    cam.location, cam.rotation_euler = (0.0, -2.0, 0.0), (np.pi / 2, 0.0, 0.0)
    data.background_images.new().image = bpy.data.images.load(str(d / "front.png"))
    bpy.context.view_layer.update()
    select(obj, active=obj)
    old = scan_texture(obj)["image"]
    monkeypatch.setattr(texturing, "make_texture_material", image_then_fail)
    before = data_names()
    with pytest.raises(RuntimeError, match=r"No space left on device \(forced\)"):
        bpy.ops.shert.texture_from_cameras()
    assert data_names() == before and np.array_equal(scan_texture(obj)["image"], old)
    monkeypatch.setattr(guard, "RAISE_ERRORS", True)
    with pytest.raises(RuntimeError, match="(?s)Traceback.*OSError: No space left"):
        bpy.ops.shert.texture_from_cameras()
    assert data_names() == before and np.array_equal(scan_texture(obj)["image"], old)
    bpy.ops.wm.read_homefile(use_empty=True)  # the test's saved file is not the session's any more
