"""The residual fill's third pass (devkit/residual_cuts.py, residual_train.train_residual_cuts,
core/learned/residual_fill.py): the training command runs on tiny cut data and lowers its
loss, a weights file of the wrong shapes is refused in one clear line, the guard bounds the
correction and switches it off out of the training range, benchmark subjects are refused."""
import numpy as np
import pytest

from shert_addon.core.learned import residual_fill as rf
from shert_addon.core.mesh_ops import vertex_normals
from shert_addon.core.registration.completion import ClassicalCompleter, CompletionInput, CompletionSettings


def _star(st, body):
    shape = body.default_shape()
    v = st.pose(shape, body.star_pose(shape)).vertices
    return v, vertex_normals(v, st.faces)


def _discs(v, rng, count, radius):
    centres = v[rng.choice(np.flatnonzero(np.abs(v[:, 2] - np.median(v[:, 2])) < 0.3), count, replace=False)]
    return (np.linalg.norm(v[:, None] - centres[None], axis=2) < radius).any(axis=1)


def _fake_subject(v, n, seed):
    """A cut-data file's arrays: a wavy displacement, whole-scan holes, one cut set of discs."""
    rng = np.random.default_rng(seed)
    d = 0.01 * np.sin(rng.uniform(3, 6) * v[:, 2] + seed) + 0.006 * np.cos(rng.uniform(4, 8) * v[:, 0])
    whole = ~_discs(v, rng, 4, 0.03)
    cut = whole & ~_discs(v, rng, 3, 0.05)
    disp = np.where(cut, d + 0.004 * (~_discs(v, rng, 2, 0.08)), 0.0)  # the cut's SNS moved some data
    return {"whole_disp": np.where(whole, d, 0.0).astype(np.float32), "whole_known": whole,
            "star_vertices": v.astype(np.float32), "star_normals": n.astype(np.float32),
            "whole_replace": "[]", "cut_disp": disp[None].astype(np.float32), "cut_known": cut[None],
            "test": (whole & ~cut)[None], "cut_replace": "[[]]"}


def test_training_command_runs_on_tiny_data_and_lowers_its_loss(anny_subtemplate, anny_body, tmp_path):
    pytest.importorskip("torch")
    from shert_addon.devkit import residual_cuts
    from shert_addon.devkit.residual_train import train_residual_cuts

    v, n = _star(anny_subtemplate, anny_body)
    for seed in range(3):
        np.savez_compressed(residual_cuts._file(tmp_path, "dressed", seed, 60_000, 1), **_fake_subject(v, n, seed))
    out = tmp_path / "w.npz"
    meta = train_residual_cuts(out, n_dressed=3, n_realistic=0, n_val=1, sets=1, steps=150, hidden=(16,),
                               cache=tmp_path, subtemplate=anny_subtemplate)
    assert meta["train_huber"]["final"] < 0.7 * meta["train_huber"]["initial"]
    assert meta["train_rows"] > 100 and meta["scale"] in (0.5, 0.75, 1.0, 1.25)
    fill = rf.ResidualCompleter(out)
    assert fill.meta["feature_set"] == "v2" and "lo" in fill.params and fill.params["clip"][0] > 0


def test_extra_sets_add_training_holes_only(anny_subtemplate, anny_body, tmp_path):
    """``extra_sets``: the training subjects' stream-1 cut sets join the training rows; the
    validation subject's are never asked for (no file here: asking would register a scan)."""
    pytest.importorskip("torch")
    from shert_addon.devkit import residual_cuts
    from shert_addon.devkit.residual_train import train_residual_cuts

    v, n = _star(anny_subtemplate, anny_body)
    for seed in range(3):
        np.savez_compressed(residual_cuts._file(tmp_path, "dressed", seed, 60_000, 1), **_fake_subject(v, n, seed))
    kw = dict(n_dressed=3, n_realistic=0, n_val=1, sets=1, steps=20, hidden=(8,), cache=tmp_path,
              subtemplate=anny_subtemplate)
    plain = train_residual_cuts(tmp_path / "a.npz", **kw)
    for seed in range(2):
        np.savez_compressed(residual_cuts._file(tmp_path, "dressed", seed, 60_000, 1, stream=1),
                            **_fake_subject(v, n, 10 + seed))
    more = train_residual_cuts(tmp_path / "b.npz", extra_sets=1, **kw)
    assert more["train_rows"] > plain["train_rows"]
    assert more["validation"]["biharmonic"] == plain["validation"]["biharmonic"]


def test_wrong_shapes_are_refused_in_one_clear_line(tmp_path):
    params = {"mean": np.zeros(rf.N_FEATURES), "std": np.ones(rf.N_FEATURES),
              "W0": np.zeros((rf.N_FEATURES + 3, 8)), "b0": np.zeros(8), "W1": np.zeros((8, 1)), "b1": np.zeros(1)}
    rf.write_residual_weights(tmp_path / "bad.npz", params, {})
    with pytest.raises(ValueError, match=r"bad.npz: layer 0 has W0 \(15, 8\)"):
        rf.ResidualCompleter(tmp_path / "bad.npz")
    k = len(rf.FEATURES_V2)
    params.update(W0=np.zeros((k, 8)), mean=np.zeros(k), std=np.ones(k))  # v2-sized weights read as v1
    rf.write_residual_weights(tmp_path / "v2.npz", params, {})
    with pytest.raises(ValueError, match=r"mean has shape \(16,\), the features need \(12,\)"):
        rf.ResidualCompleter(tmp_path / "v2.npz")
    rf.write_residual_weights(tmp_path / "ok.npz", params, {"feature_set": "v2"})
    assert rf.ResidualCompleter(tmp_path / "ok.npz").params["W0"].shape == (len(rf.FEATURES_V2), 8)
    rf.write_residual_weights(tmp_path / "two.npz", {**params, "W1": np.zeros((8, 2)), "b1": np.zeros(2)},
                              {"feature_set": "v2"})
    with pytest.raises(ValueError, match="2 outputs"):
        rf.ResidualCompleter(tmp_path / "two.npz")
    with pytest.raises(ValueError, match="unknown feature set"):
        rf.write_residual_weights(tmp_path / "fs.npz", params, {"feature_set": "v9"})
        rf.ResidualCompleter(tmp_path / "fs.npz")


def test_guard_bounds_the_correction(anny_subtemplate, anny_body, tmp_path):
    st = anny_subtemplate
    v, n = _star(st, anny_body)
    hole = _discs(v, np.random.default_rng(0), 5, 0.05)
    d = 0.01 * np.sin(4 * v[:, 2])
    data = CompletionInput(st.faces, st.corner_uvs, v, n, np.where(hole, 0.0, d), ~hole, st.vertex_part,
                           anny_body.part_labels, st.laplacian, st.adjacency, replace=())
    feats, b, free = rf.fill_features_v2(data, CompletionSettings())
    assert np.isfinite(feats).all() and free[hole].mean() > 0.9
    np.testing.assert_allclose(b, ClassicalCompleter(CompletionSettings()).complete(data))
    k = len(rf.FEATURES_V2)
    lo, hi = np.percentile(feats[free], 1, axis=0), np.percentile(feats[free], 99, axis=0)
    wild = {"mean": np.zeros(k), "std": np.ones(k), "W0": np.zeros((k, 1)), "b0": np.full(1, 40.0),  # +80 cm
            "lo": lo, "hi": hi, "clip": np.array([0.25])}
    rf.write_residual_weights(tmp_path / "g.npz", wild, {"feature_set": "v2"})
    out = rf.ResidualCompleter(tmp_path / "g.npz").complete(data)
    r = out - b
    assert np.abs(r).max() <= 0.25 * rf.DISP_SCALE + 1e-12 and r[free].max() > 0.2 * rf.DISP_SCALE
    np.testing.assert_array_equal(r[~free], 0.0)
    # out of the training range: the factor falls to 0
    g = rf.guard(wild, np.vstack([lo, hi, lo - 0.25 * (hi - lo), hi + (hi - lo)]))
    np.testing.assert_allclose(g, [1.0, 1.0, 0.5, 0.0])


def test_benchmark_subjects_are_refused():
    from shert_addon.devkit.residual_cuts import _subject

    with pytest.raises(ValueError, match="benchmark"):
        _subject(None, "realistic", 3002, 10_000)
    with pytest.raises(ValueError, match="held-out"):
        _subject(None, "dressed", 100_001, 10_000)
