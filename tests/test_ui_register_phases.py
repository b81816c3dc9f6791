"""The two-phase Register click (issue 26), driven headless through the same ``WorkerRun`` the
modal operator feeds: the registration in the worker thread, the result object built while
the texture is still being made, then the texture put on it; Esc during the texture phase
leaves the scene as before the click. Its result equals today's synchronous Register
(``scene.register_objects``, the command line's and the demo's), texture bit for bit."""
import threading
import time
from contextlib import contextmanager
from types import SimpleNamespace

import bpy
import numpy as np
import pytest

from shert_addon.blender.material import scan_texture
from shert_addon.blender.mesh import mesh_arrays, new_mesh_object, set_vertex_colors
from shert_addon.blender.result import remove_objects
from shert_addon.devkit.subjects import make_subject
from shert_addon.services import registration, scene
from shert_addon.ui import op_register
from shert_addon.ui.worker import WorkerOperator, WorkerRun
from test_ui_operators import data_names, run_until_done, select


@pytest.fixture(scope="module")
def capture(addon, anny_body):
    subject = make_subject(anny_body, seed=7, scan_triangles=80_000)
    rig = scene.add_body("anny")
    scene.apply_params(rig, subject.params)
    scan = new_mesh_object("capture", subject.scan.vertices, subject.scan.faces)
    set_vertex_colors(scan, subject.scan.colors)
    bpy.context.scene.shert.texture = 512
    return rig, scan


@pytest.fixture
def textures(monkeypatch):
    """Every float texture put on a result (``scene.apply_texture``), in order."""
    made = []
    real = scene.apply_texture

    def recording(obj, texture, *args, **kwargs):
        made.append(np.array(texture, copy=True))
        return real(obj, texture, *args, **kwargs)

    monkeypatch.setattr(scene, "apply_texture", recording)
    return made


@contextmanager
def texture_thread_held():
    """A job queued on the texture thread ahead of the click's: until released, the texture is
    certainly still to be made (so the test sees the objects built before it)."""
    gate = threading.Event()
    registration.TEXTURE_THREAD.submit(gate.wait, 60)
    try:
        yield gate
    finally:
        gate.set()


def click_until_built(rig, scan):
    """Click Register as the modal operator does, up to the end of phase 1 (objects built)."""
    select(scan, rig, active=rig)
    click, job = op_register.read_click(bpy.context)
    run = WorkerRun(job, "SHERT register")

    def finish(registered):
        return click.build(bpy.context, registered)

    t = time.perf_counter()
    while run.follow_up is None:
        outcome = run.tick(finish)
        assert outcome is None, outcome
        assert time.perf_counter() - t < 300
        time.sleep(0.02)
    return run, finish


def snapshot(obj) -> dict:
    return {"vertices": mesh_arrays(obj, world=False)["vertices"], "image": scan_texture(obj)["image"],
            "settings": obj["shert_settings"].to_dict(), "groups": [g.name for g in obj.vertex_groups],
            "shape": list(obj["shert_shape"])}


def same(a: dict, b: dict) -> None:
    assert np.array_equal(a["vertices"], b["vertices"])
    assert np.array_equal(a["image"], b["image"])  # the Blender image, bit for bit
    assert a["settings"] == b["settings"] and a["groups"] == b["groups"] and a["shape"] == b["shape"]


def unchanged(rig, start) -> None:
    """The rig still holds ``start`` exactly (no rounds here; re-applying parameters would
    move the bones by float32 rounding, and with them the result's last bits)."""
    now = scene.rig_params(rig)
    assert np.array_equal(now.shape, start.shape) and np.array_equal(now.pose.rotations, start.pose.rotations)


def test_two_phases_give_the_synchronous_result(capture, textures):
    # no fit <-> SNS rounds: on this capture (the true parameters) they run (their refit moves the body
    # 0.3 cm, rounds.MIN_MOVE_CM) and would re-pose the rig between the runs compared here
    props = bpy.context.scene.shert
    rounds, props.refit = props.refit, 0
    try:
        two_phases_give_the_synchronous_result(*capture, textures)
    finally:
        props.refit = rounds


def two_phases_give_the_synchronous_result(rig, scan, textures):
    start = scene.rig_params(rig)
    settings = bpy.context.scene.shert.registration_settings()
    want_obj, _ = scene.register_objects(scan, rig, settings, texture=scene.TextureOptions(512, True, None))
    want = snapshot(want_obj)
    remove_objects([want_obj])
    unchanged(rig, start)

    with texture_thread_held() as gate:
        run, finish = click_until_built(rig, scan)
        obj = bpy.context.view_layer.objects.active
        assert obj.name.startswith("capture_shert") and obj.parent is rig  # built ...
        assert scan_texture(obj) is None and not run.follow_up.ready()  # ... while the texture is being made
        assert run.tick(finish) is None and "making the texture" in run.message
        gate.set()
        outcome = run_until_done(run, finish)
    assert outcome.status == "FINISHED" and outcome.message.startswith("Registered capture -> capture_shert")
    same(snapshot(obj), want)
    assert len(textures) == 2 and np.array_equal(textures[0], textures[1])  # the float texture, bit for bit
    remove_objects([obj])
    unchanged(rig, start)

    select(scan, rig, active=rig)  # the operator run synchronously (background mode): the same phases in sequence
    assert bpy.ops.shert.register_scan() == {"FINISHED"}
    same(snapshot(bpy.context.view_layer.objects.active), want)
    assert np.array_equal(textures[2], textures[0])
    remove_objects([bpy.context.view_layer.objects.active])


def test_esc_while_the_texture_is_made_leaves_the_scene_as_before(capture, textures):
    """Esc in phase 2: the built result is removed, the rig takes back the pose and shape the
    refit rounds had given it, and the texture is never put on anything."""
    rig, scan = capture
    props = bpy.context.scene.shert
    props.refit_always = True  # the fit <-> SNS rounds run and change the rig in phase 1
    start = scene.rig_params(rig)
    rotations = start.pose.rotations.copy()
    rotations[rig.pose.bones.find("upperarm01.L")] += [0.0, 0.0, 0.15]  # a fit that is a little off
    scene.apply_params(rig, type(start)(start.body_model, start.shape, type(start.pose)(rotations,
                                                                                       start.pose.translation)))
    before, params = data_names(), scene.rig_params(rig)
    try:
        with texture_thread_held():
            run, finish = click_until_built(rig, scan)
            assert "capture_shert" in bpy.data.objects
            moved = scene.rig_params(rig)
            assert not np.allclose(moved.pose.rotations, params.pose.rotations)  # the refit moved the rig
            run.cancel()  # Esc
            outcome = run_until_done(run, finish)
        assert (outcome.status, outcome.message) == ("CANCELLED", "SHERT register cancelled")
        assert data_names() == before
        back = scene.rig_params(rig)
        np.testing.assert_allclose(back.pose.rotations, params.pose.rotations, atol=1e-6)
        np.testing.assert_allclose(back.shape, params.shape, atol=1e-9)
        time.sleep(0.5)
        assert textures == []  # the texture given up, applied nowhere
    finally:
        props.refit_always = False
        scene.apply_params(rig, start)


# ---------------------------------------------------------------------------- the modal glue, with fake events
class FakeWindowManager:
    def __init__(self):
        self.progress, self.timers, self.handlers = [], [], []

    def progress_begin(self, low, high):
        self.progress.append("begin")

    def progress_update(self, value):
        self.progress.append(value)

    def progress_end(self):
        self.progress.append("end")

    def event_timer_add(self, step, window=None):
        self.timers.append("timer")
        return "timer"

    def event_timer_remove(self, timer):
        self.timers.remove(timer)

    def modal_handler_add(self, operator):
        self.handlers.append(operator)


class FakeWorkspace:
    def __init__(self):
        self.status = []

    def status_text_set(self, text):
        self.status.append(text)


class WindowContext:
    """``bpy.context`` as a click in a window sees it: a window, its manager and workspace."""

    def __init__(self):
        self.window, self.window_manager, self.workspace = object(), FakeWindowManager(), FakeWorkspace()

    def __getattr__(self, name):
        return getattr(bpy.context, name)


class RegisterOutsideBlender(WorkerOperator):
    """ui/worker.py's modal glue with the Register operator's own prepare and finish, fed timer
    ticks and Esc by hand (the bpy module runs no modal operator)."""

    work_title = "SHERT register"
    prepare = op_register.SHERT_OT_register_scan.prepare
    finish = op_register.SHERT_OT_register_scan.finish

    def __init__(self):
        self.reports = []

    def report(self, level, message):
        self.reports.append((set(level), message))


def feed(operator, context, timeout=300.0):
    """Timer ticks until the operator ends; returns its status."""
    t = time.perf_counter()
    while (status := operator.modal(context, SimpleNamespace(type="TIMER"))) == {"RUNNING_MODAL"}:
        assert time.perf_counter() - t < timeout
        time.sleep(0.02)
    return status


def test_the_modal_glue_builds_then_textures_and_cancels_on_esc(capture):
    rig, scan = capture
    select(scan, rig, active=rig)
    context, op = WindowContext(), RegisterOutsideBlender()
    with texture_thread_held() as gate:
        assert op.start_worker(context) == {"RUNNING_MODAL"}
        assert context.window_manager.handlers == [op] and context.window_manager.timers == ["timer"]
        while op._run.follow_up is None:
            assert op.modal(context, SimpleNamespace(type="TIMER")) == {"RUNNING_MODAL"}
            time.sleep(0.02)
        obj = bpy.context.view_layer.objects.active
        assert obj.name.startswith("capture_shert") and scan_texture(obj) is None
        assert op.modal(context, SimpleNamespace(type="MOUSEMOVE")) == {"RUNNING_MODAL"}
        assert op.modal(context, SimpleNamespace(type="TIMER")) == {"RUNNING_MODAL"}
        assert "making the texture" in context.workspace.status[-1] and "Esc" in context.workspace.status[-1]
        gate.set()
        assert feed(op, context) == {"FINISHED"}
    assert scan_texture(obj) is not None and op.reports[-1][0] == {"INFO"}
    assert op.reports[-1][1].startswith("Registered capture -> capture_shert")
    wm = context.window_manager
    assert wm.timers == [] and wm.progress[0] == "begin" and wm.progress[-1] == "end"
    assert context.workspace.status[-1] is None
    remove_objects([obj])

    before = data_names()
    select(scan, rig, active=rig)
    context, op = WindowContext(), RegisterOutsideBlender()
    assert op.start_worker(context) == {"RUNNING_MODAL"}
    assert op.modal(context, SimpleNamespace(type="ESC")) == {"RUNNING_MODAL"}  # Esc during the registration
    assert feed(op, context) == {"CANCELLED"}  # seen at the next timer tick
    assert op.reports == [({"INFO"}, "SHERT register cancelled")] and data_names() == before
    assert context.window_manager.timers == []
