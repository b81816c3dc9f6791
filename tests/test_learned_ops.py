"""The learned completer through the front ends: the Register operator, the command line
(--completion learned, report.json), and the shipped weights."""
import json

import bpy
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from shert_addon.blender.mesh import new_mesh_object  # noqa: E402
from shert_addon.core.learned import completion_net  # noqa: E402
from shert_addon.core.learned.weights import read_weights, save_weights  # noqa: E402
from shert_addon.core.inputs.params import save_body_params  # noqa: E402
from shert_addon.devkit.subjects import make_subject  # noqa: E402
from shert_addon.services import learned  # noqa: E402

from test_cli import assert_one_line_error, shert, write_obj  # noqa: E402

TINY = {**completion_net.DEFAULT_CONFIG, "width": 4, "levels": 2, "resolution": 32}


@pytest.fixture(scope="module")
def subject(anny_body):
    return make_subject(anny_body, seed=7, scan_triangles=60_000)


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "tiny.pt"
    save_weights(path, "completion", completion_net.build_net(TINY), TINY)
    return path


def test_shipped_weights_load_and_say_how_they_were_trained():
    path = learned.default_weights()
    assert path.is_file() and path.stat().st_size < 50e6
    blob = read_weights(path, "completion")
    assert blob["meta"]["steps"] > 0 and blob["meta"]["final"]["val_loss"] > 0
    c = completion_net.LearnedCompleter(path)
    assert c.config["resolution"] >= 64 and learned.learned_unavailable() is None


def test_register_operator_with_the_learned_completer(addon, subject, tiny_weights, monkeypatch, anny_subtemplate,
                                                     tmp_path):
    from shert_addon.services import scene as scene_ops

    monkeypatch.setattr(learned, "default_weights", lambda name=learned.WEIGHTS_NAME: tiny_weights)
    assert bpy.ops.shert.add_body() == {"FINISHED"}
    rig = bpy.context.view_layer.objects.active
    scene_ops.apply_params(rig, subject.params)
    scan = new_mesh_object("scan_l", subject.scan.vertices, subject.scan.faces)

    def select():
        for o in bpy.context.view_layer.objects:
            o.select_set(False)
        scan.select_set(True)
        rig.select_set(True)
        bpy.context.view_layer.objects.active = rig

    select()
    bpy.context.scene.shert.completion = "learned"
    try:
        assert bpy.context.scene.shert.registration_settings().completion.method == "learned"
        assert bpy.ops.shert.register_scan() == {"FINISHED"}
        res = bpy.context.view_layer.objects.active
        assert res.name == "scan_l_shert" and len(res.data.vertices) == 194_075
        assert res["shert_settings"]["completion"] == "learned"
        v = np.zeros(len(res.data.vertices) * 3)
        res.data.vertices.foreach_get("co", v)
        assert np.isfinite(v).all()
        # without weights the operator refuses and adds nothing
        monkeypatch.setattr(learned, "default_weights", lambda name=learned.WEIGHTS_NAME: tiny_weights.with_name("x.pt"))
        select()
        names = {o.name for o in bpy.data.objects}
        with pytest.raises(RuntimeError, match="weights not found"):
            bpy.ops.shert.register_scan()
        assert {o.name for o in bpy.data.objects} == names
        # the saved result is a training sample for `train completion --results FOLDER`
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "result.blend"), copy=True)
        (sample,) = learned.result_samples(tmp_path, anny_subtemplate, 32)
        assert sample["disp"].shape == sample["known"].shape == (32, 32) and sample["pos"].shape == (32, 32, 3)
        covered = sample["coverage"] > 0
        assert 0.5 < (sample["known"][covered] >= 0.5).mean() < 1.0  # the result's SNS holes stay holes
        assert 0.002 < np.abs(sample["disp"][covered]).mean() * completion_net.DISP_SCALE < 0.03
    finally:
        bpy.context.scene.shert.completion = "biharmonic"


def test_cli_register_learned_reports_the_completer(subject, anny_body, tiny_weights, tmp_path):
    write_obj(tmp_path / "scan.obj", subject.scan.vertices, subject.scan.faces)
    save_body_params(tmp_path / "params.json", subject.params, anny_body)
    base = ["register", tmp_path / "scan.obj", "--body-params", tmp_path / "params.json", "--completion", "learned"]
    missing = shert(*base, "--out", tmp_path / "bad.glb", "--completion-weights", tmp_path / "missing.pt")
    assert_one_line_error(missing, "weights not found")
    assert not (tmp_path / "bad.glb").exists()
    proc = shert(*base, "--out", tmp_path / "r.obj", "--completion-weights", tiny_weights, "--report",
                 tmp_path / "report.json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["completion"] == {"completer": "learned", "refiner": None, "refine_iterations": 0}
