"""The learned correction to the biharmonic fill (core/learned/residual_fill.py,
devkit/residual_train.py): untrained it is the biharmonic fill, known vertices stay, the
numpy forward pass is the trained torch MLP's, and a tiny fit learns a correction."""
import numpy as np
import pytest

from shert_addon.core.learned import residual_fill as rf
from shert_addon.core.mesh_ops import dilate_vertex_mask, vertex_normals
from shert_addon.core.registration.completion import ClassicalCompleter, CompletionInput, CompletionSettings, part_mask


@pytest.fixture(scope="module")
def sample(anny_subtemplate, anny_body):
    st = anny_subtemplate
    shape = anny_body.default_shape()
    v = st.pose(shape, anny_body.star_pose(shape)).vertices
    d = 0.01 * np.sin(4 * v[:, 2]) + 0.004 * np.cos(6 * v[:, 0])
    rng = np.random.default_rng(0)
    centres = v[rng.choice(len(v), 6, replace=False)]
    hole = (np.linalg.norm(v[:, None] - centres[None], axis=2) < 0.05).any(axis=1)
    data = CompletionInput(st.faces, st.corner_uvs, v, vertex_normals(v, st.faces), np.where(hole, 0.0, d), ~hole,
                           st.vertex_part, anny_body.part_labels, st.laplacian, st.adjacency, replace=("hands",))
    return data, d, hole


def _zero_weights(path, n_features=rf.N_FEATURES, hidden=8):
    rng = np.random.default_rng(1)
    params = {"mean": np.zeros(n_features), "std": np.ones(n_features), "W0": rng.normal(size=(n_features, hidden)),
              "b0": np.zeros(hidden), "W1": np.zeros((hidden, 1)), "b1": np.zeros(1)}
    rf.write_residual_weights(path, params, {"kind": "completion-residual"})
    return path


def test_untrained_correction_is_the_biharmonic_fill(sample, tmp_path):
    data, _, _ = sample
    b = ClassicalCompleter(CompletionSettings()).complete(data)
    for weights in (None, _zero_weights(tmp_path / "z.npz")):
        np.testing.assert_allclose(rf.ResidualCompleter(weights).complete(data), b, atol=1e-12)


def test_features_and_correction_stay_inside_the_hole(sample, tmp_path):
    data, _, hole = sample
    feats, b, free = rf.fill_features(data, CompletionSettings())
    assert feats.shape == (len(b), rf.N_FEATURES) and np.isfinite(feats).all()
    adj = data.adjacency
    hands = part_mask(data.vertex_part, data.part_labels, ("hands",))
    far = ~dilate_vertex_mask(hole, adj, 3) & ~dilate_vertex_mask(hands, adj, 4)
    assert free[hole & ~hands].all() and not free[far].any() and not free[hands].any()
    assert (feats[free, 3] > 0).all() and (feats[far, 3] == 0).all()  # ring depth
    params = {"mean": np.zeros(rf.N_FEATURES), "std": np.ones(rf.N_FEATURES), "W0": np.zeros((rf.N_FEATURES, 1)),
              "b0": np.full(1, 0.5)}  # a constant +1 cm correction
    rf.write_residual_weights(tmp_path / "c.npz", params, {})
    out = rf.ResidualCompleter(tmp_path / "c.npz", smooth_sweeps=0).complete(data)
    np.testing.assert_allclose(out[~free], b[~free])  # known data and replaced parts untouched
    np.testing.assert_allclose(out[free], b[free] + 0.01)


def test_numpy_forward_is_the_torch_mlp_and_a_tiny_fit_learns(tmp_path):
    torch = pytest.importorskip("torch")
    from shert_addon.devkit.residual_train import fit_mlp

    rng = np.random.default_rng(0)
    x = rng.normal(size=(4000, 5)).astype(np.float32)
    y = (0.5 * x[:, 0] - 0.3 * np.tanh(x[:, 1] * x[:, 2])).astype(np.float32)
    def validate(p):
        return {"mean_mm": float(np.abs(rf.mlp_forward(p, x[3000:]) - y[3000:]).mean()), "p95_mm": 0.0}

    params, log = fit_mlp(x[:3000], y[:3000], hidden=(16,), steps=500, batch=256, lr=1e-2, validate=validate,
                          every=100)
    assert log[0]["val_mean_mm"] > log[-2]["val_mean_mm"] and 100 <= log[-1]["kept_step"] <= 500
    rf.write_residual_weights(tmp_path / "w.npz", params, {"steps": 500})
    loaded, meta = rf.read_residual_weights(tmp_path / "w.npz")
    assert meta == {"steps": 500}
    pred = rf.mlp_forward(loaded, x[3000:].astype(np.float64))
    assert np.abs(pred - y[3000:]).mean() < 0.3 * np.abs(y[3000:]).mean()
    # the same numbers as torch's own forward pass of those weights
    net = torch.nn.Sequential(torch.nn.Linear(5, 16), torch.nn.SiLU(), torch.nn.Linear(16, 1)).double()
    with torch.no_grad():
        net[0].weight.copy_(torch.from_numpy(loaded["W0"].T))
        net[0].bias.copy_(torch.from_numpy(loaded["b0"]))
        net[2].weight.copy_(torch.from_numpy(loaded["W1"].T))
        net[2].bias.copy_(torch.from_numpy(loaded["b1"]))
        ref = net(torch.from_numpy((x[3000:] - loaded["mean"]) / loaded["std"]))[:, 0].numpy()
    np.testing.assert_allclose(pred, ref, atol=1e-5)


def test_training_refuses_held_out_dressed_subjects(anny_body, anny_subtemplate, tmp_path):
    from shert_addon.devkit.residual_data import build_vertex_dataset

    with pytest.raises(ValueError, match="held-out"):
        build_vertex_dataset(anny_body, anny_subtemplate, [100_000], tmp_path, progress=None)


def test_an_ensemble_merges_into_one_mlp_of_the_mean():
    from shert_addon.devkit.residual_train import merge_ensemble

    rng = np.random.default_rng(2)
    members = [{"mean": np.ones(4), "std": np.full(4, 2.0), "W0": rng.normal(size=(4, 6)), "b0": rng.normal(size=6),
                "W1": rng.normal(size=(6, 5)), "b1": rng.normal(size=5), "W2": rng.normal(size=(5, 1)),
                "b2": rng.normal(size=1)} for _ in range(3)]
    x = rng.normal(size=(50, 4))
    want = np.mean([rf.mlp_forward(m, x) for m in members], axis=0)
    np.testing.assert_allclose(rf.mlp_forward(merge_ensemble(members), x), want, atol=1e-12)
