"""Learned refinement (core/learned/refine_maps.py, refinement_net.py): input shapes and
determinism, the visibility test of the projected image features, a tiny training run, a
tiny refiner trained here that moves a smoothed bumpy sphere back toward its bumps, and
weight-file errors. Small meshes (a UV sphere), 32^2 maps, tiny nets."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from shert_addon.core.learned import refinement_net  # noqa: E402
from shert_addon.core.learned.refine_maps import (REFINE_SCALE, RefineContext, displacement_to,  # noqa: E402
                                                  make_views, project_view, refinement_input, render_target,
                                                  render_view, smoothed_surface, N_REFINEMENT_INPUTS)
from shert_addon.core.learned.uvmaps import UVSampler  # noqa: E402
from shert_addon.core.learned.weights import WeightsError, save_weights  # noqa: E402
from shert_addon.core.mesh_ops import vertex_adjacency, vertex_normals  # noqa: E402
from shert_addon.core.registration.targets import MeshTarget  # noqa: E402

R = 32
TINY = {**refinement_net.DEFAULT_CONFIG, "width": 8, "levels": 3, "resolution": R, "smooth_iterations": 60}


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def uv_sphere(radius=0.3, n_lat=40, n_lon=64, centre=(0.0, 0.0, 1.0)):
    """Lat-long sphere: vertices (N, 3), faces (M, 3) outward, corner UVs (M, 3, 2) (u = longitude,
    v = latitude; the seam column repeats u = 1)."""
    lat = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    th, ph = np.meshgrid(lat, lon, indexing="ij")
    v = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    v = np.concatenate([v, [[0, 0, 1.0], [0, 0, -1.0]]])
    uv_v = np.stack([np.tile(np.arange(n_lon), n_lat - 1) / n_lon, 1 - np.repeat(np.arange(1, n_lat), n_lon) / n_lat], 1)
    idx = np.arange((n_lat - 1) * n_lon).reshape(n_lat - 1, n_lon)
    faces, uvs = [], []
    for i in range(n_lat - 2):
        for j in range(n_lon):
            jn = (j + 1) % n_lon
            a, b, c, d = idx[i, j], idx[i, jn], idx[i + 1, j], idx[i + 1, jn]
            ua, ub = j / n_lon, (j + 1) / n_lon
            va, vc = uv_v[a, 1], uv_v[c, 1]
            faces += [[a, c, d], [a, d, b]]
            uvs += [[[ua, va], [ua, vc], [ub, vc]], [[ua, va], [ub, vc], [ub, va]]]
    top, bottom = len(v) - 2, len(v) - 1
    for j in range(n_lon):
        jn = (j + 1) % n_lon
        ua, ub = j / n_lon, (j + 1) / n_lon
        faces.append([top, idx[0, j], idx[0, jn]])
        uvs.append([[(ua + ub) / 2, 1.0], [ua, uv_v[idx[0, j], 1]], [ub, uv_v[idx[0, j], 1]]])
        faces.append([bottom, idx[-1, jn], idx[-1, j]])
        uvs.append([[(ua + ub) / 2, 0.0], [ub, uv_v[idx[-1, j], 1]], [ua, uv_v[idx[-1, j], 1]]])
    uvs = 0.02 + 0.96 * np.asarray(uvs)
    return radius * v + np.asarray(centre), np.asarray(faces), uvs


SPHERE = uv_sphere()


def bumps(unit, rng, n=20, amplitude=0.015):
    """(N,) smooth random bumps (m) on the unit sphere directions ``unit`` (N, 3)."""
    c = rng.normal(size=(n, 3))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    h = rng.uniform(0.4, 1.0, n) * amplitude
    return (h * np.exp(-(1 - unit @ c.T) / 0.03)).sum(1)


def context_of(template, faces, uvs):
    return RefineContext(faces, uvs, vertex_adjacency(faces, len(template)), template,
                         vertex_normals(template, faces), np.array([0.0, -1.0, 0.0]))


def bumpy_sample(seed, sampler, smooth=60):
    """One bumpy sphere: (context, bumpy positions, the bumpy mesh's BVH, input x, z map, valid map)."""
    v, f, uvs = SPHERE
    ctx = context_of(v, f, uvs)
    unit = ctx.template_normals
    bumpy = v + bumps(unit, np.random.default_rng(seed))[:, None] * unit
    target = MeshTarget(bumpy, f)
    s, n = smoothed_surface(ctx, bumpy, smooth)
    x = refinement_input(sampler, ctx, s, n, render_target(target, ctx))
    z, ok = displacement_to(target, s, n)
    zm, share = sampler.to_uv(z / REFINE_SCALE, ok.astype(float))
    return ctx, bumpy, target, x, zm[..., 0], (share > 0.5).astype(np.float32)


def test_shapes_and_determinism():
    v, f, uvs = SPHERE
    sampler = UVSampler(f, uvs, len(v), R)
    _, _, _, x, zm, valid = bumpy_sample(0, sampler)
    assert x.shape == (N_REFINEMENT_INPUTS, R, R) and x.dtype == np.float32 and np.isfinite(x).all()
    _, _, _, x2, _, _ = bumpy_sample(0, sampler)
    np.testing.assert_array_equal(x, x2)
    # both views see about half of the sphere each (visible share channels 12 and 20)
    cov = sampler.coverage > 0
    for c in (12, 20):
        assert 0.3 < (x[c][cov] > 0.5).mean() < 0.7
    assert 0.0 < np.abs(zm[valid > 0]).mean() < 2.0  # the smoothing took off some of the bumps (units of 1 cm)
    torch.manual_seed(0)
    net = refinement_net.build_net(TINY)
    net.eval()
    with torch.no_grad():
        y1 = net(torch.from_numpy(x[None]))
        y2 = net(torch.from_numpy(x[None]))
    assert y1.shape == (1, 1, R, R)
    assert torch.equal(y1, y2)


def test_a_vertex_hidden_behind_another_surface_gets_no_front_feature():
    """Two spheres one behind the other along the front camera's axis: the rear one's front-facing
    vertices are occluded in the front view (no feature), yet visible in the back view."""
    v, f, _ = uv_sphere(0.2, 16, 24, (0, 0, 1.0))
    rear = v + [0.0, 0.6, 0.0]  # the front camera stands at -Y (front = -Y) and looks along +Y
    both = np.concatenate([v, rear])
    faces = np.concatenate([f, f + len(v)])
    normals = vertex_normals(both, faces)
    scan = MeshTarget(both, faces)
    front, back = make_views(both, np.array([0.0, -1.0, 0.0]))
    images = [render_view(scan, view) for view in (front, back)]
    feat_f, ok_f = project_view(images[0], both, normals, scan)
    feat_b, ok_b = project_view(images[1], both, normals, scan)
    near, far = np.arange(len(v)), np.arange(len(v), 2 * len(v))
    facing_front = normals[:, 1] < -0.3
    # the near sphere's front half is seen; the rear sphere's front half is hidden behind it
    assert ok_f[near[facing_front[near]]].mean() > 0.95
    hidden = far[facing_front[far] & (np.hypot(rear[:, 0], rear[:, 2] - 1.0) < 0.15)]
    assert len(hidden) > 10 and not ok_f[hidden].any()
    assert (feat_f[hidden] == 0).all()
    # from the back, the rear sphere's back half is seen and the near sphere's back half hidden
    facing_back = normals[:, 1] > 0.3
    assert ok_b[far[facing_back[far]]].mean() > 0.95
    assert not ok_b[near[facing_back[near] & (np.hypot(v[:, 0], v[:, 2] - 1.0) < 0.15)]].any()
    # where seen, the depth offset is ~0 (the point lies on the rendered surface) and the normal agrees
    seen = near[facing_front[near] & ok_f[near]]
    assert np.abs(feat_f[seen, 0]).max() * REFINE_SCALE < 0.012
    assert (np.einsum("ij,ij->i", feat_f[seen, 1:4], normals[seen]) > 0.9).mean() > 0.95


def _train_tiny(samples, steps, tmp_path, name="tiny.pt"):
    from shert_addon.devkit import training
    from shert_addon.devkit.learned_train import refinement_batch
    from shert_addon.core.learned.refine_maps import difference_mask

    v, f, uvs = SPHERE
    fd = difference_mask(UVSampler(f, uvs, len(v), R))
    data = {"x": np.stack([s[3] for s in samples]), "z": np.stack([s[4] for s in samples]),
            "valid": np.stack([s[5] for s in samples])}

    def batch_fn(rng, step):
        return refinement_batch(data, rng.integers(0, len(samples), 4), rng, fd, colour_drop=0.0)

    val = refinement_batch(data, np.arange(len(samples)), None, fd)
    model = refinement_net.build_net(TINY)
    log = training.fit(model, batch_fn, refinement_net.refine_loss, steps, tmp_path / name, refinement_net.KIND,
                       TINY, seed=0, lr=5e-3, val_batch=val, eval_every=steps, checkpoint_every=steps,
                       device="cpu", stream=open(tmp_path / "log.txt", "w"))
    return log


@pytest.fixture(scope="module")
def bumpy_set():
    v, f, uvs = SPHERE
    sampler = UVSampler(f, uvs, len(v), R)
    return [bumpy_sample(seed, sampler) for seed in range(6)]


def test_tiny_training_run_lowers_the_loss(bumpy_set, tmp_path):
    log = _train_tiny(bumpy_set, 30, tmp_path)
    first = np.mean([l for _, l in log["train"][:5]])
    last = np.mean([l for _, l in log["train"][-5:]])
    assert last < 0.7 * first
    assert (tmp_path / "tiny.pt").is_file() and (tmp_path / "tiny.log.json").is_file()


def test_refinement_moves_a_smoothed_bumpy_sphere_back_toward_the_bumps(bumpy_set, tmp_path):
    """A tiny refiner trained here on 6 bumpy spheres, applied to a held-out one: the refined
    mesh is closer to the bumpy ground truth than its smoothed input, and a second pass keeps it."""
    _train_tiny(bumpy_set, 160, tmp_path, "bumpy.pt")
    refiner = refinement_net.LearnedRefiner(tmp_path / "bumpy.pt")
    v, f, uvs = SPHERE
    sampler = UVSampler(f, uvs, len(v), R)
    ctx, bumpy, target, *_ = bumpy_sample(99, sampler)
    smoothed, _ = smoothed_surface(ctx, bumpy, TINY["smooth_iterations"])
    before = np.linalg.norm(smoothed - bumpy, axis=1).mean()
    once = refiner.refine(bumpy, ctx, target, None, 1)
    twice = refiner.refine(bumpy, ctx, target, None, 2)
    after = np.linalg.norm(once - bumpy, axis=1).mean()
    assert once.shape == bumpy.shape and np.isfinite(once).all()
    print("bumpy", before, after, np.linalg.norm(twice - bumpy, axis=1).mean())
    assert after < 0.7 * before, (before, after)
    assert np.linalg.norm(twice - bumpy, axis=1).mean() < 0.8 * before
    assert refiner.timings["total_s"] > 0


def test_weight_loading_errors(tmp_path, bumpy_set):
    from shert_addon.core.learned import completion_net
    from shert_addon.services import learned

    with pytest.raises(WeightsError, match="refinement weights not found"):
        refinement_net.LearnedRefiner(tmp_path / "missing.pt")
    (tmp_path / "corrupt.pt").write_bytes(b"not a zip file at all")
    with pytest.raises(WeightsError, match="corrupt or truncated"):
        learned.make_refiner(tmp_path / "corrupt.pt")
    save_weights(tmp_path / "completion.pt", "completion", completion_net.build_net(
        {**completion_net.DEFAULT_CONFIG, "width": 4, "levels": 2}), {"width": 4, "levels": 2})
    with pytest.raises(WeightsError, match="refinement weights are needed"):
        refinement_net.LearnedRefiner(tmp_path / "completion.pt")
    net = refinement_net.build_net(TINY)
    save_weights(tmp_path / "mismatch.pt", "refinement", net, {**TINY, "width": 4})
    with pytest.raises(WeightsError, match="do not match"):
        refinement_net.LearnedRefiner(tmp_path / "mismatch.pt")
    save_weights(tmp_path / "good.pt", "refinement", net, TINY)
    assert learned.learned_unavailable(tmp_path / "good.pt", "refinement") is None
    assert "not found" in learned.learned_unavailable(tmp_path / "nothing.pt", "refinement")
    assert learned.make_refiner(tmp_path / "good.pt") is learned.make_refiner(tmp_path / "good.pt")  # cached
