"""The learned refinement through the front ends: `register --refine N` (report.json names
the refiner and its passes, a missing weights file is one error line and writes nothing),
the Register panel's setting, and the shipped weights."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from shert_addon.core.learned import refinement_net  # noqa: E402
from shert_addon.core.learned.weights import read_weights, save_weights  # noqa: E402
from shert_addon.core.inputs.params import save_body_params  # noqa: E402
from shert_addon.devkit.subjects import make_subject  # noqa: E402
from shert_addon.services import learned  # noqa: E402

from test_cli import assert_one_line_error, shert, write_obj  # noqa: E402

TINY = {**refinement_net.DEFAULT_CONFIG, "width": 4, "levels": 2, "resolution": 32, "smooth_iterations": 5}


@pytest.fixture(scope="module")
def subject(anny_body):
    return make_subject(anny_body, seed=7, scan_triangles=30_000)


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "tiny_refine.pt"
    save_weights(path, "refinement", refinement_net.build_net(TINY), TINY)
    return path


@pytest.mark.slow
def test_cli_register_refine_reports_the_refiner(subject, anny_body, tiny_weights, tmp_path):
    write_obj(tmp_path / "scan.obj", subject.scan.vertices, subject.scan.faces)
    save_body_params(tmp_path / "params.json", subject.params, anny_body)
    base = ["register", tmp_path / "scan.obj", "--body-params", tmp_path / "params.json", "--refine", "1"]
    missing = shert(*base, "--out", tmp_path / "bad.obj", "--refine-weights", tmp_path / "missing.pt")
    assert_one_line_error(missing, "refinement weights not found")
    assert not (tmp_path / "bad.obj").exists()
    proc = shert(*base, "--out", tmp_path / "r.obj", "--refine-weights", tiny_weights, "--report",
                 tmp_path / "report.json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["completion"] == {"completer": "biharmonic", "refiner": "learned", "refine_iterations": 1}
    assert report["timings"]["refine_s"] > 0 and "completion_s" in report["timings"]
    # the refined result is still on the scan (random tiny weights move it by at most a few cm)
    assert report["metrics"]["p2s_cm"] < 3.0


def test_panel_setting_reaches_the_registration_settings(addon):
    import bpy

    props = bpy.context.scene.shert
    assert props.refine == 0 and props.registration_settings().refine_iterations == 0
    props.refine = 2
    try:
        assert props.registration_settings().refine_iterations == 2
    finally:
        props.refine = 0


def test_shipped_weights_load_and_say_how_they_were_trained():
    path = learned.default_weights(learned.REFINE_WEIGHTS_NAME)
    if not path.is_file():
        pytest.skip("no shipped refinement weights")
    assert learned.learned_unavailable(network="refinement") is None
    blob = read_weights(path, "refinement")
    assert blob["meta"]["steps"] > 0 and blob["meta"]["final"]["val_loss"] is not None
    refiner = learned.make_refiner()
    assert refiner.config["resolution"] == 128 and path.stat().st_size < 10_000_000
    assert refiner.net.backend == "torch"  # torch runs the network wherever it is installed
    assert np.isfinite(sum(float(p.detach().sum()) for p in refiner.net.module.parameters()))


def test_refinement_leaves_the_legs_under_a_skirt_to_the_body_model(subject, anny_subtemplate):
    """Vertices the registration left to the body model (``keep``: the legs under a detected
    skirt) keep their place through refinement; the rest takes the refiner's output, with a
    blend between."""
    from shert_addon.core.mesh_ops import dilate_vertex_mask
    from shert_addon.core.registration.pipeline import Registrar, refine_result
    from shert_addon.core.registration.targets import MeshTarget

    class Outward:  # a stand-in refiner: everything 1 cm out along the template normals
        name = "outward"

        def refine(self, positions, context, target, colors, iterations):
            return positions + 0.01 * context.template_normals

    st = anny_subtemplate
    target = MeshTarget(subject.scan.vertices, subject.scan.faces)
    result = Registrar(st).register(target, subject.params)
    before = result.posed_vertices.copy()
    keep = result.template_posed[:, 2] < np.quantile(result.template_posed[:, 2], 0.25)  # the lower legs
    # no shard repair here (a uniform 1 cm push folds the hands' and ears' faces: tests/test_refine_shards.py)
    refine_result(result, Outward(), target, None, 1, keep=keep, max_stretch=None)
    moved = np.linalg.norm(result.posed_vertices - before, axis=1)
    assert moved[keep].max() < 1e-9
    far = ~dilate_vertex_mask(keep, st.adjacency, 3)
    np.testing.assert_allclose(moved[far], 0.01, atol=1e-6)
    ring = ~keep & ~far
    assert 0.0 < moved[ring].mean() < 0.01 and result.refiner == "outward"
