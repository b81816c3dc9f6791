"""Diffusion inpainting / repaint (core.diffusion, services.repaint) with tiny random-weight models
built here (devkit.tiny_diffusion): both modes, seeds, strength, the weights-folder errors, and
that a cancel or failure leaves the result's texture untouched."""
import numpy as np
import pytest

pytest.importorskip("diffusers")
pytest.importorskip("transformers")

from shert_addon.core.texture.diffusion import (  # noqa: E402
    DiffusionOptions, WeightsError, check_weights, load_components, repaint)
from shert_addon.devkit.tiny_diffusion import make_tiny_weights  # noqa: E402

R = 64


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Tiny models: torch's thread pool only adds overhead (and stalls badly on a loaded machine)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    d = tmp_path_factory.mktemp("diffusion")
    return dict(control=make_tiny_weights(d / "control"), inpaint=make_tiny_weights(d / "inpaint", inpaint_unet=True))


@pytest.fixture(scope="module")
def texture():
    rng = np.random.default_rng(0)
    tex = rng.uniform(size=(R, R, 3)).astype(np.float32)
    mask = np.zeros((R, R), bool)
    mask[20:44, 8:56] = True
    return tex, mask


@pytest.mark.parametrize("mode", ["control", "inpaint"])
def test_repaint_changes_only_the_mask_and_follows_the_seed(weights, texture, mode):
    tex, mask = texture
    before = tex.copy()
    steps = []
    opts = DiffusionOptions(prompt="skin", negative_prompt="text", seed=1, steps=3, size=R)
    out = repaint(tex, mask, weights[mode], opts, progress=lambda f, m: steps.append(f))
    assert np.array_equal(tex, before)                        # the input is not modified
    assert out.shape == tex.shape and out.dtype == np.float32 and np.isfinite(out).all()
    assert np.array_equal(out[~mask], tex[~mask])             # outside the mask: exactly as given
    assert np.abs(out[mask] - tex[mask]).mean() > 0.01
    assert steps == pytest.approx([1 / 3, 2 / 3, 1.0])
    again = repaint(tex, mask, weights[mode], opts)
    assert np.array_equal(out, again)                         # same seed, same texture
    other = repaint(tex, mask, weights[mode], DiffusionOptions(prompt="skin", seed=2, steps=3, size=R))
    assert not np.array_equal(out[mask], other[mask])


def test_text_only_and_strength(weights, texture):
    tex, _ = texture
    everything = np.ones((R, R), bool)
    calls = []
    out = repaint(tex, everything, weights["control"], DiffusionOptions(prompt="a tattoo", steps=10, strength=0.3,
                                                                           size=R, guidance=1.0),
                  progress=lambda f, m: calls.append(m))
    assert len(calls) == 3                                    # strength 0.3 of 10 DDIM steps
    assert np.abs(out - tex).mean() > 0.01                    # the whole texture is repainted
    # an empty mask is a no-op, without loading anything
    assert np.array_equal(repaint(tex, np.zeros((R, R), bool), "/nonexistent", DiffusionOptions()), tex)


def test_bad_options():
    for bad, message in ((dict(steps=0), "steps"), (dict(strength=0.0), "strength"), (dict(size=50), "size")):
        with pytest.raises(ValueError, match=message):
            DiffusionOptions(**bad).check()


def test_missing_weights_give_a_clear_error(tmp_path):
    with pytest.raises(WeightsError, match="not set.*unet/.*controlnet/.*preferences.*nothing is downloaded"):
        check_weights("")
    with pytest.raises(WeightsError, match="not a folder"):
        check_weights(tmp_path / "nope")
    partial = make_tiny_weights(tmp_path / "partial", skip=("controlnet",))
    with pytest.raises(WeightsError, match="missing controlnet/"):
        check_weights(partial)
    (tmp_path / "broken" / "unet").mkdir(parents=True)
    for sub in ("vae", "text_encoder", "controlnet"):
        (tmp_path / "broken" / sub).mkdir()
        (tmp_path / "broken" / sub / "config.json").write_text("{}")
    (tmp_path / "broken" / "unet" / "config.json").write_text("not json")
    (tmp_path / "broken" / "tokenizer").mkdir()
    with pytest.raises(WeightsError, match="could not load"):
        load_components(tmp_path / "broken")


# ------------------------------------------------------------------ in Blender
@pytest.fixture
def textured(texture):
    bpy = pytest.importorskip("bpy")
    from shert_addon.blender import io as bio
    from shert_addon.blender.material import make_texture_material
    from shert_addon.blender.mesh import new_mesh_object

    bio.reset_scene()
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = v[:, :2][f]
    obj = new_mesh_object("result", v, f, uv)
    make_texture_material(obj, texture[0], "result_texture", pack=True)
    yield bpy, obj
    bio.reset_scene()


class Cancelled(Exception):
    pass


def test_cancel_or_failure_leaves_the_texture_untouched(weights, textured):
    from shert_addon.services import repaint as srv
    from shert_addon.services.errors import UsageError

    bpy, obj = textured
    before = srv.current_texture(obj).copy()
    with pytest.raises(UsageError, match="paint a repaint mask first"):
        srv.prepare_repaint(obj, weights["control"], srv.options(steps=2))
    img = srv.add_mask_image(obj)
    px = np.zeros((R, R, 4), np.float32)
    px[..., 3] = 1
    px[10:30, 10:30, :3] = 1.0                                 # rows counted from the bottom in Blender
    img.pixels.foreach_set(px.ravel())
    job = srv.prepare_repaint(obj, weights["control"], srv.options(prompt="skin", steps=3))

    def cancel_at_two(fraction, message):
        if fraction > 0.5:
            raise Cancelled()

    with pytest.raises(Cancelled):
        job(cancel_at_two)
    assert np.array_equal(srv.current_texture(obj), before)
    with pytest.raises(WeightsError):
        srv.prepare_repaint(obj, "", srv.options())
    assert np.array_equal(srv.current_texture(obj), before)
    # a full run changes the painted square only (8-bit image: compare with tolerance)
    out = job(lambda f, m: None)
    srv.apply_repaint(obj, out)
    after = srv.current_texture(obj)
    painted = np.zeros((R, R), bool)
    painted[R - 30:R - 10, 10:30] = True
    assert np.abs(after[~painted] - before[~painted]).max() < 1.5 / 255
    assert np.abs(after[painted] - before[painted]).mean() > 0.01
    # text-only: the whole texture
    job_all = srv.prepare_repaint(obj, weights["control"], srv.options(prompt="x", steps=2), region="all")
    assert np.abs(job_all(lambda f, m: None) - after).mean() > 0.01


def test_texture_command_with_diffusion(weights, textured, tmp_path, capsys):
    from test_photo_texture_blender import write_result_blend

    from shert_addon import cli
    from shert_addon.blender.io import reset_scene
    from shert_addon.blender.material import scan_texture

    bpy = textured[0]
    reset_scene()
    d = write_result_blend(tmp_path)
    base = ["texture", str(d / "result.blend"), "--cameras", str(d / "cams.json"), "--resolution", "64"]
    out_missing = d / "missing.blend"
    capsys.readouterr()
    assert cli.run(base + ["--inpaint", "diffusion", "--weights", str(d / "nope"), "--out", str(out_missing)]) == 2
    assert "not a folder" in capsys.readouterr().err and not out_missing.exists()
    textures = {}
    for mode in ("classical", "diffusion"):
        out = d / f"{mode}.blend"
        diffusion = ["--weights", str(weights["control"]), "--steps", "2", "--prompt", "skin"]
        # the diffusion options only with --inpaint diffusion (refused otherwise: services/options.py)
        assert cli.run(base + ["--inpaint", mode, *(diffusion if mode == "diffusion" else []),
                               "--out", str(out)]) == 0
        bpy.ops.wm.open_mainfile(filepath=str(out))
        textures[mode] = scan_texture(bpy.data.objects["person_shert"])["image"][..., :3]
    diff = np.abs(textures["classical"] - textures["diffusion"]).max(axis=2)
    assert (diff < 1.5 / 255).mean() > 0.3          # the photographed texels are kept
    assert (diff > 0.02).mean() > 0.05              # the unseen ones are repainted
