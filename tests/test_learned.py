"""Learned completion (core/learned): tensor shapes, determinism, the hidden-region loss,
a tiny training run, the completer's guarantees and weight-file errors. Tiny nets, 32^2 maps."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from shert_addon.core.registration.completion import ClassicalCompleter, CompletionInput, CompletionSettings  # noqa: E402
from shert_addon.core.learned import completion_net, uvmaps  # noqa: E402
from shert_addon.core.learned.weights import WeightsError, read_weights, save_weights  # noqa: E402
from shert_addon.core.mesh_ops import uniform_laplacian, vertex_adjacency  # noqa: E402

@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: on a shared, busy CPU two spinning threads are many times slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


TINY = {**completion_net.DEFAULT_CONFIG, "width": 4, "levels": 2, "resolution": 32}


def grid_mesh(n=41):
    """A flat (n, n) vertex grid on [0, 1]^2 (z = 0, normals +Z) whose UVs are its x, y."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    uvs = 0.02 + 0.96 * v[faces][..., :2]
    return v, faces, uvs


def grid_input(d, known):
    v, faces, uvs = grid_mesh()
    n = len(v)
    adj = vertex_adjacency(faces, n)
    return CompletionInput(faces, uvs, v, np.tile([0.0, 0.0, 1.0], (n, 1)), np.where(known, d, 0.0), known,
                           np.zeros(n, np.int8), ["body"], uniform_laplacian(faces, n, adj), adj)


def toy_dataset(n=6, r=32, seed=0):
    """Smooth random displacement maps with disc-shaped holes (the shape of a real dataset)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:r, 0:r] / r
    disp = np.stack([np.sin(6 * xx) * np.cos(5 * yy) + rng.uniform(-0.2, 0.2) for _ in range(n)]).astype(np.float32)
    known = np.ones((n, r, r), np.float32)
    for k in range(n):
        cx, cy = rng.uniform(0.2, 0.8, 2)
        known[k][(xx - cx) ** 2 + (yy - cy) ** 2 < 0.04] = 0.0
    pos = np.repeat(np.stack([xx, yy, np.zeros_like(xx)], -1)[None], n, 0).astype(np.float32)
    nrm = np.zeros_like(pos)
    nrm[..., 2] = 1
    return {"disp": disp, "known": known, "pos": pos, "nrm": nrm, "coverage": np.ones((r, r), np.float32)}


def test_shapes_and_determinism():
    x, y, region = completion_net.artificial_batch(toy_dataset(), np.array([0, 1]), np.random.default_rng(3))
    assert x.shape == (2, uvmaps.N_COMPLETION_INPUTS, 32, 32) and y.shape == region.shape == (2, 1, 32, 32)
    x2, _, region2 = completion_net.artificial_batch(toy_dataset(), np.array([0, 1]), np.random.default_rng(3))
    np.testing.assert_array_equal(x, x2)
    np.testing.assert_array_equal(region, region2)
    outs = []
    for _ in range(2):
        torch.manual_seed(0)
        net = completion_net.build_net(TINY).eval()
        with torch.no_grad():
            outs.append(net(torch.from_numpy(x)).numpy())
    assert outs[0].shape == (2, 1, 32, 32)
    np.testing.assert_array_equal(outs[0], outs[1])


def test_artificial_holes_and_loss_mask_only_the_hidden_region():
    data = toy_dataset()
    x, y, region = completion_net.artificial_batch(data, np.array([0, 1, 2]), np.random.default_rng(1), union_p=0.0)
    own = completion_net.hole_masks(data)[[0, 1, 2]]
    assert region.sum() > 0
    assert not (region[:, 0].astype(bool) & own).any()  # never the sample's own holes (no truth there)
    hole_channel = x[:, 0].astype(bool)
    assert (hole_channel >= region[:, 0].astype(bool)).all() and (hole_channel >= own).all()
    assert (x[:, 1][hole_channel] == 0).all()  # the hidden displacement is not shown to the network
    t_y, t_r = torch.from_numpy(y), torch.from_numpy(region)
    pred = t_y.clone()
    base = float(completion_net.hidden_loss(pred, t_y, t_r))
    outside = pred + 5.0 * (1 - t_r)  # errors outside the region cost nothing
    assert base == 0.0 and float(completion_net.hidden_loss(outside, t_y, t_r)) == 0.0
    inside = pred + 0.5 * t_r  # a uniform error e inside costs e^2 whatever the region's area
    assert float(completion_net.hidden_loss(inside, t_y, t_r)) == pytest.approx(0.25, rel=1e-5)


def test_tiny_training_run_lowers_the_loss_and_resumes(tmp_path):
    from shert_addon.devkit import training

    data = toy_dataset(8)
    val = completion_net.artificial_batch(data, np.arange(8), np.random.default_rng(99))

    def batch_fn(rng, step):
        return completion_net.artificial_batch(data, rng.integers(0, 8, 4), rng)

    out = tmp_path / "w.pt"
    config = dict(TINY)
    torch.manual_seed(0)
    net = completion_net.build_net(config)
    with torch.no_grad():
        before = float(completion_net.hidden_loss(net(torch.from_numpy(val[0])), *map(torch.from_numpy, val[1:])))
    log = training.fit(net, batch_fn, completion_net.hidden_loss, 40, out, "completion",
                       config, lr=1e-2, val_batch=val, eval_every=10, checkpoint_every=20, device="cpu")
    vals = [v for _, v in log["val"]]
    assert vals[-1] < 0.5 * before
    assert out.is_file() and (tmp_path / "w.log.json").is_file() and (tmp_path / "w.loss.png").is_file()
    assert json.loads((tmp_path / "w.log.json").read_text())["final"]["val_loss"] == pytest.approx(vals[-1])
    # resuming from the checkpoint at step 40 continues to 50 and keeps the earlier log
    log2 = training.fit(completion_net.build_net(config), batch_fn, completion_net.hidden_loss, 50, out, "completion",
                        config, lr=1e-2, val_batch=val, eval_every=10, checkpoint_every=20, device="cpu")
    assert len(log2["train"]) == 50 and log2["train"][:40] == log["train"]


@pytest.fixture
def tiny_weights(tmp_path):
    torch.manual_seed(0)
    net = completion_net.build_net(TINY)
    path = tmp_path / "completion.pt"
    save_weights(path, "completion", net, TINY, {"steps": 0})
    return path


def test_learned_completer_keeps_known_vertices(tiny_weights):
    v = grid_mesh()[0]
    d = 0.01 * np.sin(5 * v[:, 0]) * np.cos(3 * v[:, 1])
    hole = np.linalg.norm(v[:, :2] - 0.5, axis=1) < 0.2
    c = completion_net.LearnedCompleter(tiny_weights, CompletionSettings(dilate_rings=0, replace=()))
    data = grid_input(d, ~hole)
    out = c.complete(data)
    np.testing.assert_array_equal(out[~hole], d[~hole])
    assert np.isfinite(out).all() and np.abs(out[hole]).max() < 0.2
    # the rim correction meets the known data: hole vertices next to known ones are close to them
    rim = hole & (np.asarray(data.adjacency @ (~hole).astype(float)).ravel() > 0)
    assert np.abs(out[rim] - d[rim]).mean() < 0.5 * np.abs(c.predict(data)[rim] - d[rim]).mean() + 1e-4
    np.testing.assert_array_equal(out, c.complete(data))  # deterministic


def test_learned_detail_is_the_biharmonic_fill_plus_the_networks_detail(tiny_weights):
    """base="biharmonic": the data's biharmonic fill + (prediction - the biharmonic fill of the
    prediction's own values on the known vertices); known vertices keep their displacement."""
    from shert_addon.core.registration.completion import smooth_fill

    v = grid_mesh()[0]
    d = 0.01 * np.sin(5 * v[:, 0]) * np.cos(3 * v[:, 1])
    hole = np.linalg.norm(v[:, :2] - 0.5, axis=1) < 0.2
    settings = CompletionSettings(dilate_rings=0, replace=())
    c = completion_net.LearnedCompleter(tiny_weights, settings, base="biharmonic")
    data = grid_input(d, ~hole)
    out = c.complete(data)
    np.testing.assert_array_equal(out[~hole], d[~hole])
    lap, _ = data.operators()
    pred = c.predict(data)
    expected = smooth_fill(lap, np.where(hole, 0.0, d), ~hole) + pred - smooth_fill(lap, pred, ~hole)
    np.testing.assert_allclose(out[hole], expected[hole], atol=1e-12)
    with pytest.raises(ValueError, match="unknown base"):
        completion_net.LearnedCompleter(tiny_weights, settings, base="harmonic")


def test_weight_loading_errors(tmp_path, tiny_weights):
    with pytest.raises(WeightsError, match="not found"):
        completion_net.LearnedCompleter(tmp_path / "none.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(WeightsError, match="corrupt"):
        completion_net.LearnedCompleter(bad)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(tiny_weights.read_bytes()[:2000])
    with pytest.raises(WeightsError, match="corrupt"):
        completion_net.LearnedCompleter(truncated)
    with pytest.raises(WeightsError, match="refinement weights are needed"):
        read_weights(tiny_weights, "refinement")
    other = tmp_path / "other.pt"  # a width-4 state dict under a width-8 configuration
    blob = torch.load(tiny_weights, weights_only=True)
    blob["config"]["width"] = 8
    torch.save(blob, other)
    with pytest.raises(WeightsError, match="do not match"):
        completion_net.LearnedCompleter(other)
    foreign = tmp_path / "foreign.pt"
    torch.save({"hello": 1}, foreign)
    with pytest.raises(WeightsError, match="not a SHERT weights file"):
        completion_net.LearnedCompleter(foreign)
    # the classical path is unaffected
    v = grid_mesh()[0]
    hole = np.linalg.norm(v[:, :2] - 0.5, axis=1) < 0.25
    d = ClassicalCompleter(CompletionSettings(dilate_rings=0, replace=())).complete(grid_input(0.01 * v[:, 1], ~hole))
    assert np.abs(d[hole] - 0.01 * v[hole, 1]).max() < 1e-3


def test_services_choose_and_explain_the_completer(tmp_path, tiny_weights):
    from shert_addon.services import learned

    assert learned.completer_name(learned.make_completer(CompletionSettings("harmonic"))) == "harmonic"
    c = learned.make_completer(CompletionSettings("learned"), tiny_weights)
    assert learned.completer_name(c) == "learned"
    assert learned.learned_unavailable(tiny_weights) is None
    assert "weights" in learned.learned_unavailable(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="not found"):
        learned.make_completer(CompletionSettings("learned"), tmp_path / "missing.pt")
