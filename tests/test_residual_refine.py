"""The learned correction on top of smoothing (issue 24, fifth pass: core/learned/residual_refine.py):
untrained it IS the smoothing, the guard silences it outside the training range, its weights
are checked, held-out subjects are refused for training, and through ``refine_result`` its
moves pass the shard repair (a hand-made model on the posed sub-template, no network)."""
import numpy as np
import pytest

from shert_addon.core.learned import residual_fill as rf
from shert_addon.core.learned import residual_refine as rr
from shert_addon.core.learned.refine_maps import REFINE_SCALE, make_context, smoothed_surface
from shert_addon.core.metrics.measures import distortion_fraction
from shert_addon.core.registration.pipeline import RegistrationResult, refine_result
from shert_addon.core.registration.targets import MeshTarget
from shert_addon.devkit.subjects import random_params


@pytest.fixture(scope="module")
def noisy_case(anny_body, anny_subtemplate):
    """A registration 3 mm of normal noise off the posed template, and a clean "scan" 6 mm
    outside the template (the surface the refinement should find)."""
    st = anny_subtemplate
    params = random_params(anny_body, seed=5)
    t = st.pose(params.shape, params.pose).vertices.astype(np.float64)
    context = make_context(st, t)
    noise = np.random.default_rng(1).normal(0.0, 0.003, len(t))
    positions = t + noise[:, None] * context.template_normals
    scan = MeshTarget(t + 0.006 * context.template_normals, st.faces)
    return st, params, t, context, positions, scan


def _weights(path, feature: str, clip=3.0, lo=-10.0, hi=10.0, sweeps=2):
    """An MLP that returns one feature as it is (units REFINE_SCALE)."""
    k = rr.FEATURES.index(feature)
    w = np.zeros((rr.N_FEATURES, 1))
    w[k, 0] = 1.0
    params = {"mean": np.zeros(rr.N_FEATURES), "std": np.ones(rr.N_FEATURES), "W0": w, "b0": np.zeros(1),
              "lo": np.full(rr.N_FEATURES, lo), "hi": np.full(rr.N_FEATURES, hi), "clip": np.array([clip])}
    rf.write_residual_weights(path, params, {"kind": rr.KIND, "scale": 1.0, "smooth_sweeps": sweeps,
                                             "base_smooth": 40})
    return path


def _scan_distance(p, context):
    """Median |distance| (m) of p to the clean scan along the template normals."""
    return float(np.median(np.abs(np.einsum("ij,ij->i", p - context.template, context.template_normals) - 0.006)))


def test_features_see_the_scan(noisy_case):
    st, _, _, context, positions, scan = noisy_case
    f, s, n = rr.refine_features(context, positions, scan)
    assert f.shape == (st.n_vertices, rr.N_FEATURES) and np.isfinite(f).all()
    hit = f[:, rr.FEATURES.index("scan_hit")] > 0
    assert hit.mean() > 0.9
    near = f[hit, rr.FEATURES.index("scan_near")] * REFINE_SCALE
    assert abs(np.median(near) - 0.006) < 0.0015  # the scan lies 6 mm out along N
    np.testing.assert_allclose(s, smoothed_surface(context, positions, 40)[0], atol=1e-9)


def test_untrained_is_the_smoothing(noisy_case):
    _, _, _, context, positions, scan = noisy_case
    out = rr.ResidualRefiner(None).refine(positions, context, scan)
    np.testing.assert_allclose(out, smoothed_surface(context, positions, 40)[0], atol=1e-9)


def test_correction_finds_the_scan_and_passes_the_repair(noisy_case, tmp_path):
    st, params, t, context, positions, scan = noisy_case
    refiner = rr.ResidualRefiner(_weights(tmp_path / "w.npz", "scan_near"))
    smooth = smoothed_surface(context, positions, 40)[0]
    none = np.zeros(st.n_vertices, bool)
    res = RegistrationResult(st, params, positions.copy(), positions.copy(), t, np.zeros(st.n_vertices), none, none,
                             0.0, {})
    res = refine_result(res, refiner, scan, None, 1)
    assert res.refiner == "residual"
    assert _scan_distance(res.posed_vertices, context) < 0.85 * _scan_distance(smooth, context)
    # no more shards than the noisy registration it refines (the repair's fallback) has itself
    own = distortion_fraction(t, positions, st.faces, st.face_edges)
    assert distortion_fraction(t, res.posed_vertices, st.faces, st.face_edges) <= own


def test_guard_and_clip_bound_the_correction(noisy_case, tmp_path):
    _, _, _, context, positions, scan = noisy_case
    smooth = smoothed_surface(context, positions, 40)[0]
    # every row far outside the training range of each feature: no correction at all
    out = rr.ResidualRefiner(_weights(tmp_path / "g.npz", "scan_near", lo=100.0, hi=101.0)).refine(
        positions, context, scan)
    np.testing.assert_allclose(out, smooth, atol=1e-9)
    # clip 0.1 (1 mm): no vertex moves more than that off the smoothing
    out = rr.ResidualRefiner(_weights(tmp_path / "c.npz", "scan_near", clip=0.1)).refine(positions, context, scan)
    move = np.linalg.norm(out - smooth, axis=1)
    assert move.max() <= 0.1 * REFINE_SCALE + 1e-9 and move.mean() > 0.5 * 0.1 * REFINE_SCALE


def test_weights_are_checked(tmp_path):
    path = tmp_path / "other.npz"
    rf.write_residual_weights(path, {"mean": np.zeros(3), "std": np.ones(3), "W0": np.zeros((3, 1)),
                                     "b0": np.zeros(1)}, {"kind": "completion-residual"})
    from shert_addon.core.learned.weights import WeightsError

    with pytest.raises(WeightsError, match="not refinement-residual"):
        rr.ResidualRefiner(path)
    with pytest.raises(WeightsError, match="no such weights file"):
        rr.ResidualRefiner(tmp_path / "missing.npz")
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    with pytest.raises(WeightsError, match="not a readable weights .npz"):
        rr.ResidualRefiner(tmp_path / "broken.npz")
    rf.write_residual_weights(path, {"mean": np.zeros(3), "std": np.ones(3), "W0": np.zeros((3, 1)),
                                     "b0": np.zeros(1)}, {"kind": rr.KIND})
    with pytest.raises(ValueError, match="shape"):
        rr.ResidualRefiner(path)


def test_make_refiner_picks_the_residual(tmp_path):
    from shert_addon.services.learned import make_refiner

    assert make_refiner(_weights(tmp_path / "m.npz", "scan_near")).name == "residual"


@pytest.mark.parametrize("dressed, mixed", [((100_000,), ()), ((), (10_000,))])
def test_training_refuses_held_out_subjects(dressed, mixed, tmp_path):
    import io

    from shert_addon.devkit.refine_residual_train import training_cases

    with pytest.raises(ValueError, match="never train on it"):
        training_cases(None, None, dressed, mixed, tmp_path, 30_000, io.StringIO())


def test_training_wants_an_npz_name(tmp_path):
    from shert_addon.devkit.refine_residual_train import train_refine_residual

    with pytest.raises(ValueError, match=r"\.npz file"):
        train_refine_residual(tmp_path / "weights.pt")
