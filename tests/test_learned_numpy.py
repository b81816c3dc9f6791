"""The learned stages without torch: the numpy U-Net layers and network against torch's (random
configurations and the shipped weights), the weights reader's one-line errors with torch
hidden, and a registration with the learned completion and refinement in a process where
``import torch`` fails, against the same registration with torch. Tests that compare with
torch (or write weights with it) skip where it is not installed; the others run anyway."""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from shert_addon.core.learned import completion_net, refinement_net
from shert_addon.core.learned.backends import load_network, torch_importable
from shert_addon.core.learned.numpy_layers import UnknownLayer, avg_pool2, conv2d, group_norm, resize_bilinear, silu
from shert_addon.core.learned.numpy_unet import NumpyUNet
from shert_addon.core.learned.unet_layout import Layer, UNetLayout, parameter_shapes, unet_layout
from shert_addon.core.learned.weights import WeightsError, read_weights, save_weights
from shert_addon.services import learned

if torch_importable():
    import torch
    from torch.nn import functional as F

    from shert_addon.core.learned.unet import UNet
needs_torch = pytest.mark.skipif(not torch_importable(), reason="compares with torch")

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = {"completion": (learned.WEIGHTS_NAME, completion_net.DEFAULT_CONFIG),
           "refinement": (learned.REFINE_WEIGHTS_NAME, refinement_net.DEFAULT_CONFIG)}


@pytest.fixture(autouse=True)
def one_thread():
    if not torch_importable():
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def no_torch(monkeypatch):
    """``import torch`` fails inside the test (modules that hold torch already keep it)."""
    for name in [m for m in sys.modules if m == "torch" or m.startswith("torch.")]:
        monkeypatch.setitem(sys.modules, name, None)


def rel_err(ours: np.ndarray, theirs: np.ndarray) -> float:
    return float(np.abs(ours - theirs).max() / np.abs(theirs).max())


def rand(rng, *shape, scale=1.0):
    return (scale * rng.normal(size=shape)).astype(np.float32)


@needs_torch
@pytest.mark.parametrize("k", [1, 3, 5])
def test_conv2d_matches_torch(k):
    rng = np.random.default_rng(k)
    x, w, b = rand(rng, 2, 5, 9, 7), rand(rng, 4, 5, k, k), rand(rng, 4)
    want = F.conv2d(*map(torch.from_numpy, (x, w, b)), padding=k // 2).numpy()
    assert rel_err(conv2d(x, w, b), want) < 1e-6
    with pytest.raises(ValueError, match="odd square"):
        conv2d(x, rand(rng, 4, 5, 2, 2), b)


@needs_torch
@pytest.mark.parametrize("groups", [1, 2, 8])
def test_group_norm_silu_and_pooling_match_torch(groups):
    rng = np.random.default_rng(groups)
    x = rand(rng, 2, 16, 7, 9, scale=3.0) + 1.5
    w, b = rand(rng, 16), rand(rng, 16)
    want = F.group_norm(torch.from_numpy(x), groups, torch.from_numpy(w), torch.from_numpy(b)).numpy()
    assert rel_err(group_norm(x, groups, w, b), want) < 1e-6
    extremes = np.array([-1e4, -200, -89, -88, -20, -1, 0, 1e-8, 1, 20, 89, 1e4], np.float32)
    for v in (x, extremes):
        np.testing.assert_allclose(silu(v), F.silu(torch.from_numpy(v)).numpy(), rtol=1e-6, atol=1e-30)
    assert avg_pool2(x).shape == (2, 16, 3, 4)  # odd sizes: the last row / column is dropped, as torch
    assert rel_err(avg_pool2(x), F.avg_pool2d(torch.from_numpy(x), 2).numpy()) < 1e-6


@needs_torch
@pytest.mark.parametrize("src, dst", [((8, 8), (16, 16)), ((5, 7), (11, 13)), ((16, 12), (8, 5)), ((1, 1), (3, 4)),
                                      ((3, 3), (3, 3)), ((2, 9), (7, 2))])
def test_resize_bilinear_matches_interpolate(src, dst):
    x = rand(np.random.default_rng(0), 2, 3, *src)
    want = F.interpolate(torch.from_numpy(x), size=dst, mode="bilinear", align_corners=False).numpy()
    assert rel_err(resize_bilinear(x, dst), want) < 1e-6


# (in, out, width, levels, batch, H, W): odd sizes exercise pooling floors and upsampling to the skip's size
CONFIGS = [(12, 1, 16, 4, 1, 32, 32), (5, 2, 4, 2, 2, 16, 16), (3, 1, 8, 3, 2, 20, 12), (4, 3, 6, 3, 1, 13, 11),
           (2, 1, 8, 1, 1, 9, 9), (7, 2, 12, 5, 1, 48, 40)]


def random_unet(config, seed=0):
    """A torch UNet whose every tensor (GroupNorm's too) is perturbed off its initial value."""
    torch.manual_seed(seed)
    net = UNet(*config).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return net


@needs_torch
@pytest.mark.parametrize("cfg", CONFIGS, ids=[str(c) for c in CONFIGS])
def test_numpy_unet_matches_torch_on_random_configs(cfg):
    net = random_unet(cfg[:4])
    state = {k: v.numpy() for k, v in net.state_dict().items()}
    assert {k: v.shape for k, v in state.items()} == parameter_shapes(unet_layout(*cfg[:4]))
    x = rand(np.random.default_rng(1), cfg[4], cfg[0], *cfg[5:])
    with torch.no_grad():
        want = net(torch.from_numpy(x)).numpy()
    got = NumpyUNet(unet_layout(*cfg[:4]), state)(x)
    assert got.shape == want.shape == (cfg[4], cfg[1], *cfg[5:]) and got.dtype == np.float32
    assert rel_err(got, want) < 1e-5


def _time(fn, x, repeats=5):
    """Best and median seconds of ``repeats`` calls (after one warm-up)."""
    fn(x)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t)
    return min(times), float(np.median(times))


@needs_torch
@pytest.mark.parametrize("kind", ["completion", "refinement"])
def test_shipped_networks_agree_between_torch_and_numpy(kind):
    name, default = SHIPPED[kind]
    path = learned.default_weights(name)
    config, meta, numpy_net = load_network(path, kind, default, backend="numpy")
    _, _, torch_net = load_network(path, kind, default, backend="torch")
    assert (numpy_net.backend, torch_net.backend) == ("numpy", "torch")
    assert load_network(path, kind, default)[2].backend == "torch"  # "auto" keeps torch where it is installed
    r = int(config["resolution"])
    x = rand(np.random.default_rng(2), 1, int(config["in_channels"]), r, r)
    want = torch_net(x)
    assert want.shape == (1, 1, r, r)
    assert rel_err(numpy_net(x), want) < 1e-5
    t_torch, t_numpy = _time(torch_net, x), _time(numpy_net, x)
    print(f"{kind} {r}^2 one thread: torch best {1e3 * t_torch[0]:.1f} ms (median {1e3 * t_torch[1]:.1f}), "
          f"numpy best {1e3 * t_numpy[0]:.1f} ms (median {1e3 * t_numpy[1]:.1f})")


def test_a_layer_numpy_lacks_is_refused_in_one_line():
    conv = Layer("conv", (3, 8, 3))
    layout = UNetLayout(((conv, Layer("attention", (8,))),), (), Layer("conv", (8, 1, 1)))
    with pytest.raises(UnknownLayer, match="no attention layer") as err:
        NumpyUNet(layout, {})
    assert "\n" not in str(err.value)


def test_without_torch_the_shipped_networks_run_in_numpy(no_torch):
    with pytest.raises(ImportError):
        import torch  # noqa: F401
    for kind, (name, default) in SHIPPED.items():
        config, _, net = load_network(learned.default_weights(name), kind, default)
        assert net.backend == "numpy" and config["resolution"] == 128
        y = net(np.zeros((1, config["in_channels"], 128, 128), np.float32))
        assert y.shape == (1, 1, 128, 128) and y.dtype == np.float32 and np.isfinite(y).all() and y.std() > 0
    assert learned.learned_unavailable() is None and learned.learned_unavailable(network="refinement") is None
    with pytest.raises(ImportError, match="PyTorch"):  # a GPU still needs torch
        load_network(learned.default_weights(), "completion", completion_net.DEFAULT_CONFIG, device="cuda")


@pytest.fixture(scope="module")
def weight_files(tmp_path_factory):
    """Weights files written with torch: a good tiny one and damaged / foreign variants."""
    d = tmp_path_factory.mktemp("weights")
    tiny = {**completion_net.DEFAULT_CONFIG, "width": 4, "levels": 2, "resolution": 32}
    torch.manual_seed(0)
    save_weights(d / "good.pt", "completion", completion_net.build_net(tiny), tiny)
    blob = torch.load(d / "good.pt", weights_only=True)
    (d / "garbage.pt").write_bytes(b"\x00garbage" * 100)
    (d / "truncated.pt").write_bytes((d / "good.pt").read_bytes()[:2000])
    torch.save({"hello": 1}, d / "foreign.pt")
    torch.save({**blob, "meta": {"note": torch.nn.Linear(1, 1)}}, d / "module.pt")
    torch.save({**blob, "version": 2}, d / "future.pt")
    torch.save({**blob, "version": 0}, d / "old.pt")
    torch.save({**blob, "config": {**blob["config"], "width": 8}}, d / "mismatch.pt")
    torch.save({**blob, "config": {"resolution": 32, "width": "wide"}}, d / "badconfig.pt")
    torch.save({**blob, "state_dict": {**blob["state_dict"], "down.0.0.weight": [1.0]}}, d / "notensor.pt")
    return d


ERRORS = [("missing.pt", "completion weights not found"), ("garbage.pt", "corrupt or truncated"),
          ("truncated.pt", "corrupt or truncated"), ("foreign.pt", "not a SHERT weights file"),
          ("module.pt", "holds torch.nn.modules.linear.Linear, not only tensors"),
          ("future.pt", "version 2 is newer than this add-on reads"), ("old.pt", "version 0, this add-on reads 1"),
          ("good.pt", "holds completion weights, refinement weights are needed"),
          ("mismatch.pt", "do not match the network"), ("badconfig.pt", "needs positive integers"),
          ("notensor.pt", "no network configuration or tensors")]


@needs_torch
@pytest.mark.parametrize("name, message", ERRORS, ids=[e[0] for e in ERRORS])
def test_weights_errors_without_torch_are_one_line(weight_files, no_torch, name, message):
    cls = refinement_net.LearnedRefiner if "refinement" in message else completion_net.LearnedCompleter
    with pytest.raises(WeightsError, match=message) as err:
        cls(weight_files / name)
    assert "\n" not in str(err.value)


@needs_torch
def test_good_weights_read_without_torch(weight_files, no_torch):
    blob = read_weights(weight_files / "good.pt", "completion")
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in blob["state_dict"].values())
    c = completion_net.LearnedCompleter(weight_files / "good.pt")
    assert c.net.backend == "numpy" and c.config["width"] == 4


# Registers the scan in <folder> with the learned completion and one refinement pass; run with
# "hide" as second argument, `import torch` fails (a meta-path finder refuses it).
REGISTER = r'''
import json, sys, time
from pathlib import Path

if sys.argv[2:] == ["hide"]:
    class HideTorch:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] == "torch":
                raise ModuleNotFoundError(f"No module named {name!r} (hidden by the test)", name=name)

    sys.meta_path.insert(0, HideTorch())
import numpy as np

from shert_addon.core.body import load_body_model
from shert_addon.core.registration.completion import CompletionSettings
from shert_addon.core.registration.follow import FollowSettings
from shert_addon.core.inputs.params import load_body_params
from shert_addon.core.registration.pipeline import RegistrationSettings
from shert_addon.core.inputs.scan import ScanData
from shert_addon.core.registration.subtemplate import build_subtemplate
from shert_addon.services import learned
from shert_addon.services.registration import register_scan

folder = Path(sys.argv[1])
tag = "hidden" if sys.argv[2:] == ["hide"] else "torch"
body = load_body_model("anny")
st = build_subtemplate(body)
arrays = dict(np.load(folder / "scan.npz"))
# the follow step off: its discrete choices (a hit taken or not, a closest point claimed or not)
# turn the backends' 1e-6 m differences into mm at a few vertices; what is compared is the learned stages
settings = RegistrationSettings(completion=CompletionSettings("learned"), refine_iterations=1,
                                follow=FollowSettings(enabled=False))
t = time.perf_counter()
result = register_scan(ScanData.from_arrays(arrays), st, load_body_params(folder / "params.json", body), settings,
                       texture_resolution=None).result
seconds = time.perf_counter() - t
np.save(folder / f"{tag}.npy", result.posed_vertices)
info = {"completer": result.completer, "refiner": result.refiner, "seconds": seconds,
        "backends": [learned.make_completer(settings.completion).net.backend, learned.make_refiner().net.backend],
        "torch_modules": sorted(m for m in sys.modules if m.split(".")[0] == "torch")[:5],
        "timings": {k: v for k, v in result.timings.items() if k in ("completion_s", "refine_s")}}
(folder / f"{tag}.json").write_text(json.dumps(info))
'''


@needs_torch
@pytest.mark.slow
def test_registration_without_torch_gives_the_torch_vertices(anny_body, anny_subtemplate, tmp_path):
    from shert_addon.core.inputs.params import save_body_params
    from shert_addon.devkit.subjects import make_subject

    subject = make_subject(anny_body, seed=7, scan_triangles=30_000)
    np.savez(tmp_path / "scan.npz", vertices=subject.scan.vertices, faces=subject.scan.faces,
             vertex_colors=subject.scan.colors)
    save_body_params(tmp_path / "params.json", subject.params, anny_body)
    script = tmp_path / "register.py"
    script.write_text(REGISTER)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for mode in ("hide", "torch"):
        proc = subprocess.run([sys.executable, str(script), str(tmp_path), mode], env=env, cwd=ROOT,
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
    hidden, with_torch = (json.loads((tmp_path / f"{t}.json").read_text()) for t in ("hidden", "torch"))
    print("without torch", hidden, "\nwith torch", with_torch)
    assert hidden["torch_modules"] == [] and hidden["backends"] == ["numpy", "numpy"]
    assert with_torch["backends"] == ["torch", "torch"] and with_torch["torch_modules"]
    assert hidden["completer"] == with_torch["completer"] == "learned"
    assert hidden["refiner"] == with_torch["refiner"] == "learned"
    a, b = np.load(tmp_path / "hidden.npy"), np.load(tmp_path / "torch.npy")
    assert a.shape == b.shape == (anny_subtemplate.n_vertices, 3)
    print(f"max vertex difference {np.abs(a - b).max():.3g} m")
    assert np.abs(a - b).max() < 1e-4  # metres
