"""The residual fill's sixth pass (issue 24): the tail loss (residual_train.tail_loss,
fit_mlp(tail=...)) is the mean of a batch's worst errors and lowers the p95 of a fit where
Huber alone settles on the median; the "v3" features see the hole's inradius and each
vertex's place in it, and weights of that set load and run."""
import numpy as np
import pytest

from shert_addon.core.learned import residual_fill as rf
from shert_addon.core.mesh_ops import vertex_normals
from shert_addon.core.registration.completion import CompletionInput, CompletionSettings


def test_tail_loss_is_the_mean_of_the_worst_share_and_only_they_get_a_gradient():
    torch = pytest.importorskip("torch")
    from shert_addon.devkit.residual_train import tail_loss

    e = torch.tensor([0.1, -0.2, 3.0, 0.0, -5.0, 0.3, 0.05, -0.1, 0.2, 0.1], requires_grad=True)
    loss = tail_loss(torch, e, 0.8)  # the worst 2 of 10: |-5| and |3|
    assert float(loss.detach()) == pytest.approx(4.0)
    loss.backward()
    assert np.flatnonzero(e.grad.numpy()).tolist() == [2, 4]


def test_the_tail_loss_lowers_the_p95_where_huber_keeps_the_median():
    """Rows with one feature and a skewed target (most at 0, 15 % at 1): Huber fits ~0 and
    leaves the 15 % at an error of ~1 (p95 ~1); with the tail term the fit moves up and the
    p95 error drops well below it."""
    pytest.importorskip("torch")
    from shert_addon.devkit.residual_train import fit_mlp

    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (4000, 1)).astype(np.float32)
    y = (rng.uniform(size=4000) < 0.15).astype(np.float32)
    p95 = {}
    for tail in (0.0, 2.0):
        params, _ = fit_mlp(x, y, hidden=(8,), steps=300, batch=1024, lr=1e-2, tail=tail)
        p95[tail] = float(np.percentile(np.abs(rf.mlp_forward(params, x.astype(np.float64)) - y), 95))
    assert p95[0.0] > 0.8 and p95[2.0] < 0.75 * p95[0.0]


@pytest.fixture(scope="module")
def holes(anny_subtemplate, anny_body):
    st = anny_subtemplate
    shape = anny_body.default_shape()
    v = st.pose(shape, anny_body.star_pose(shape)).vertices
    d = 0.01 * np.sin(4 * v[:, 2])
    torso = np.flatnonzero(np.abs(v[:, 0]) < 0.1)
    centres = v[[torso[np.argmin(np.abs(v[torso, 2] - z))] for z in (np.median(v[:, 2]) - 0.25, np.median(v[:, 2]) + 0.2)]]
    dist = np.linalg.norm(v[:, None] - centres[None], axis=2)
    hole = (dist[:, 0] < 0.03) | (dist[:, 1] < 0.07)  # a small and a large hole
    data = CompletionInput(st.faces, st.corner_uvs, v, vertex_normals(v, st.faces), np.where(hole, 0.0, d), ~hole,
                           st.vertex_part, anny_body.part_labels, st.laplacian, st.adjacency)
    return data, dist


def test_v3_features_see_the_hole_radius_and_the_place_in_it(holes, tmp_path):
    data, dist = holes
    f2, b2, free2 = rf.fill_features_v2(data, CompletionSettings())
    f3, b3, free3 = rf.fill_features_v3(data, CompletionSettings())
    assert f3.shape == (len(b3), len(rf.FEATURES_V3)) and np.isfinite(f3).all()
    np.testing.assert_array_equal(f3[:, :16], f2)
    np.testing.assert_array_equal(free3, free2)
    rel, rad = f3[:, 16], f3[:, 17]
    assert (rel[free3] >= 0).all() and (rel[free3] <= 1 + 1e-6).all() and (rel[~free3] == 0).all()
    small, large = free3 & (dist[:, 0] < 0.05), free3 & (dist[:, 1] < 0.09)
    assert np.ptp(rad[small]) == 0 and np.ptp(rad[large]) == 0  # one inradius per hole
    assert rad[large][0] > 1.5 * rad[small][0]  # rim distance /5 cm: the large hole's is larger
    assert rel[small].max() == pytest.approx(1.0) and rel[large].max() == pytest.approx(1.0)
    centre = np.argmin(np.where(large, dist[:, 1], np.inf))
    assert rel[centre] > 0.8  # the centre is deep in its hole

    n = len(rf.FEATURES_V3)
    params = {"mean": np.zeros(n), "std": np.ones(n), "W0": np.zeros((n, 1)), "b0": np.zeros(1)}
    params["W0"][17, 0] = 1.0  # correction grows with the hole's inradius
    rf.write_residual_weights(tmp_path / "v3.npz", params, {"feature_set": "v3"})
    fill = rf.ResidualCompleter(tmp_path / "v3.npz", smooth_sweeps=0)
    out = fill.complete(data)
    moved = (out - b3) / rf.DISP_SCALE
    np.testing.assert_allclose(moved[free3], rad[free3], rtol=1e-5)
    with pytest.raises(ValueError, match="the features need \\(16,\\)"):
        rf.check_weights(params, 16, "v3.npz")  # read as v2: refused
