"""The cut-hole benchmark (``learned-bench --scans DIR``, devkit/cut_holes.py) on a tiny folder
of two synthetic scans with their body parameters, and the evidence rule that picks defaults
(devkit/evidence.py)."""
import json

import numpy as np
import pytest

from shert_addon.core.inputs.params import save_body_params
from shert_addon.core.inputs.scan import ScanData
from shert_addon.devkit import cut_holes
from shert_addon.devkit.evidence import choose_completion, choose_refinement
from shert_addon.devkit.subjects import make_subject
from shert_addon.devkit.synthetic import write_ply


@pytest.fixture(scope="module")
def scan_folder(anny_body, tmp_path_factory):
    folder = tmp_path_factory.mktemp("cut_scans")
    for seed in (1, 2):
        s = make_subject(anny_body, seed=seed, scan_triangles=15_000)
        write_ply(folder / f"s{seed}.ply", s.scan.vertices, s.scan.faces, s.scan.colors)
        save_body_params(folder / f"s{seed}.json", s.params, anny_body)
    (folder / "no_params.ply").write_bytes((folder / "s1.ply").read_bytes())  # no .json: not a bench scan
    return folder


def test_folder_layout(scan_folder, tmp_path):
    assert [n for n, _, _ in cut_holes.find_scans(scan_folder)] == ["s1", "s2"]
    with pytest.raises(ValueError, match="no <name>"):
        cut_holes.find_scans(tmp_path)


def test_a_cut_patch_is_missing_from_the_target(anny_body, scan_folder):
    from shert_addon.core.metrics.measures import ClosestPointIndex
    from shert_addon.services.files import load_scan

    scan = load_scan(scan_folder / "s1.ply")
    index = ClosestPointIndex(scan.vertices, scan.faces)
    centre = scan.vertices[scan.faces].mean(axis=1)[len(scan.faces) // 3]
    _, q, face = index.query(centre[None])
    radius = 0.045
    piece = cut_holes.patch_faces(scan.vertices, scan.faces, q[0], int(face[0]), radius)
    assert piece[face[0]] and 50 < piece.sum() < len(scan.faces) // 10
    cut = cut_holes.without_faces(scan, piece)
    assert isinstance(cut, ScanData) and len(cut.faces) == len(scan.faces) - piece.sum()
    # nothing of the scan is left within most of the radius of the centre
    gap = ClosestPointIndex(cut.vertices, cut.faces).query(q)[0][0]
    assert gap > 0.7 * radius


def test_bench_measures_every_fill_against_the_removed_surface(scan_folder, tmp_path):
    out = cut_holes.cut_hole_bench(scan_folder, sizes_cm=(9.0,), patches=2, json_path=tmp_path / "f.json",
                                   progress=None)
    assert out["scans"] == 2 and json.loads((tmp_path / "f.json").read_text())["scans"] == 2
    fills = ("zero", "harmonic", "biharmonic", "learned", "learned detail", "learned residual")
    for row in out["per_scan"]:
        size = row["sizes"]["9.0"]
        assert size["patches"] >= 1 and size["vertices"] > 20
        for name in fills:
            assert np.isfinite([size[name]["mean_mm"], size[name]["p95_mm"]]).all()
            assert size[name]["p95_mm"] >= size[name]["mean_mm"] > 0
        assert size["biharmonic"]["mean_mm"] < size["zero"]["mean_mm"]
        # per patch (which holes make the tail): their vertices add up to the size's, each names a body part
        assert 1 <= len(size["per_patch"]) <= size["patches"]
        assert sum(p["vertices"] for p in size["per_patch"]) == size["vertices"]
        assert all(p["part"] and p["region"] in ("arm", "leg", "torso") and p["biharmonic"]["p95_mm"] >= p["biharmonic"]["mean_mm"] > 0 for p in size["per_patch"])
    assert out["summary"]["biharmonic"]["p95_mm"] < out["summary"]["zero"]["p95_mm"]
    assert out["choice"]["learned"]["default"] in ("biharmonic", "learned")


def test_defaults_follow_the_evidence():
    table = {"harmonic": {"mean_mm": 2.0, "p95_mm": 6.0}, "biharmonic": {"mean_mm": 2.2, "p95_mm": 5.0}}
    # 15 % better than the best classical figure on both: the learned fill ships
    assert choose_completion({**table, "learned": {"mean_mm": 1.7, "p95_mm": 4.25}})["default"] == "learned"
    # better on the mean only, or by less than 15 % on the p95 (against biharmonic's, the lower): it does not
    assert choose_completion({**table, "learned": {"mean_mm": 1.0, "p95_mm": 4.4}})["default"] == "biharmonic"
    c = choose_completion({**table, "learned": {"mean_mm": 3.0, "p95_mm": 7.5}})
    assert c["default"] == "biharmonic" and c["ratio_mean"] == 1.5 and c["ratio_p95"] == 1.5
    ref = {"none": {"mean_mm": 3.0, "normal_deg": 20.0}, "smoothed": {"mean_mm": 2.8, "normal_deg": 16.0}}
    assert choose_refinement({**ref, "r": {"mean_mm": 2.0, "normal_deg": 13.0}}, "r", ("none", "smoothed"))[
        "on_by_default"]
    worse_normals = choose_refinement({**ref, "r": {"mean_mm": 2.0, "normal_deg": 17.0}}, "r", ("none", "smoothed"))
    assert not worse_normals["on_by_default"] and worse_normals["ratio_normals"] == pytest.approx(17 / 16, 1e-3)


def test_a_family_writes_a_bench_folder(anny_body, tmp_path):
    from shert_addon.core.inputs.params import load_body_params
    from shert_addon.devkit.dressed import make_dressed_subject

    names = cut_holes.write_family_folder(tmp_path, "dressed", "heldout", 1, scan_triangles=5_000)
    assert names == ["dressed_100000"] and [n for n, _, _ in cut_holes.find_scans(tmp_path)] == names
    truth = make_dressed_subject(anny_body, 100000, 5_000).params
    np.testing.assert_allclose(load_body_params(tmp_path / "dressed_100000.json", anny_body).shape, truth.shape)
    with pytest.raises(ValueError, match="unknown family"):
        cut_holes.write_family_folder(tmp_path, "tight")
