"""Generative inpainting and text-driven repaint of a UV texture with Stable-Diffusion-style
models (SHERT section 5), from a local folder of weights: nothing is ever downloaded.

The folder is in diffusers' layout (what ``save_pretrained`` writes)::

    WEIGHTS/unet/          UNet2DConditionModel: 4 input channels (ControlNet mode), or 9
                           (SD-inpainting: latents + mask + masked-texture latents, concatenated)
    WEIGHTS/controlnet/    ControlNetModel, conditioned on the partial texture (RGB, unseen = black)
    WEIGHTS/vae/           AutoencoderKL
    WEIGHTS/text_encoder/  CLIPTextModel;  WEIGHTS/tokenizer/  CLIPTokenizer
    WEIGHTS/scheduler/     (optional) scheduler config; sampling always uses DDIM

The two modes of the paper: the partial texture is ControlNet's control image; with a
9-channel UNet the mask and the encoded masked texture are also concatenated to the
latents.  With a 4-channel UNet the known region is re-imposed on the latents at every step
(noised to that step).  ``strength`` < 1 starts from the noised current texture instead
of pure noise (SDEdit); the repainted region is ``mask``; text-only mode passes an
all-True mask.  Texels outside the mask are returned exactly as given.

Images: (R, R, 3) float sRGB in [0, 1], row 0 = top; mask (R, R) bool, True = repaint.
diffusers / transformers / torch are imported lazily; without them
:class:`DiffusionUnavailable` says what to install.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

REQUIRED = ("unet", "vae", "text_encoder", "tokenizer", "controlnet")
_CACHE: dict = {}


class DiffusionUnavailable(ValueError):
    """The optional packages are missing (one line: what to install)."""


class WeightsError(ValueError):
    """The weights folder is not set, missing or incomplete (one line: what to put there)."""


@dataclass
class DiffusionOptions:
    """prompt / negative_prompt text; seed; steps (DDIM); strength in (0, 1] (1: from pure
    noise); guidance: classifier-free guidance scale (<= 1: off); control_scale: ControlNet
    residual scale; size: square working resolution in pixels (a multiple of 8)."""

    prompt: str = ""
    negative_prompt: str = ""
    seed: int = 0
    steps: int = 30
    strength: float = 1.0
    guidance: float = 7.5
    control_scale: float = 1.0
    size: int = 512

    def check(self) -> None:
        if not 1 <= int(self.steps) <= 1000:
            raise ValueError("steps: expected an integer in [1, 1000] (DDIM steps; 30 by default)")
        if not 0.0 < float(self.strength) <= 1.0:
            raise ValueError("strength: expected a number in (0, 1]")
        if int(self.size) < 8 or int(self.size) % 8:
            raise ValueError("size: expected a multiple of 8 pixels")


def weights_message(folder) -> str:
    return (f"diffusion weights: {folder or '(not set)'} must be a local folder in diffusers' layout with "
            f"{', '.join(f'{s}/' for s in REQUIRED)} (a Stable Diffusion 1.5-style model, its inpainting UNet "
            "optional, and a ControlNet); set it in the add-on preferences (or --weights); nothing is downloaded")


def check_weights(folder) -> Path:
    """The weights folder as a Path, or WeightsError naming what is missing."""
    if not folder:
        raise WeightsError(weights_message(folder))
    p = Path(folder).expanduser()
    if not p.is_dir():
        raise WeightsError(f"{p}: not a folder; " + weights_message(p))
    missing = [s for s in REQUIRED if not (p / s / ("config.json" if s != "tokenizer" else "")).exists()]
    if missing:
        raise WeightsError(f"{p}: missing {', '.join(f'{m}/' for m in missing)}; " + weights_message(p))
    return p


def _import():
    try:
        import torch
        import diffusers
        import transformers
    except ImportError as e:
        raise DiffusionUnavailable(f"diffusion inpainting needs the optional packages ({e.name} is missing): "
                                   "pip install -r requirements-diffusion.txt (and torch)") from None
    return torch, diffusers, transformers


def load_components(folder) -> dict:
    """The models of a weights folder (eval mode, CPU, float32), memoised per folder and mtime."""
    p = check_weights(folder)
    torch, diffusers, transformers = _import()
    key = (str(p.resolve()), max((q.stat().st_mtime for q in p.glob("*/*")), default=0.0))
    if key in _CACHE:
        return _CACHE[key]
    kw = dict(local_files_only=True)
    try:
        comp = dict(unet=diffusers.UNet2DConditionModel.from_pretrained(p / "unet", **kw),
                    vae=diffusers.AutoencoderKL.from_pretrained(p / "vae", **kw),
                    controlnet=diffusers.ControlNetModel.from_pretrained(p / "controlnet", **kw),
                    text_encoder=transformers.CLIPTextModel.from_pretrained(p / "text_encoder", **kw),
                    tokenizer=transformers.CLIPTokenizer.from_pretrained(p / "tokenizer", **kw))
        sched_dir = p / "scheduler"
        comp["scheduler"] = (diffusers.DDIMScheduler.from_pretrained(sched_dir, **kw) if sched_dir.is_dir()
                             else diffusers.DDIMScheduler(beta_schedule="scaled_linear", beta_start=0.00085,
                                                          beta_end=0.012, clip_sample=False, set_alpha_to_one=False))
    except (OSError, ValueError, KeyError, RuntimeError) as e:
        raise WeightsError(f"{p}: could not load the models ({' '.join(str(e).split())[:160]}); "
                           + weights_message(p)) from None
    for name in ("unet", "vae", "controlnet", "text_encoder"):
        comp[name].eval().requires_grad_(False)
    _CACHE.clear()
    _CACHE[key] = comp
    return comp


def _encode_text(comp, torch, texts):
    tok = comp["tokenizer"]
    ids = tok(texts, padding="max_length", max_length=tok.model_max_length, truncation=True,
              return_tensors="pt").input_ids
    return comp["text_encoder"](ids)[0]


def _resize(x, size: int, torch, mode="bilinear"):
    import torch.nn.functional as F

    if x.shape[-1] == size and x.shape[-2] == size:
        return x
    return F.interpolate(x, size=(size, size), mode=mode, **({} if mode == "nearest" else {"align_corners": False}))


def repaint(texture: np.ndarray, mask: np.ndarray, weights, options: DiffusionOptions | None = None,
            progress: Optional[Callable[[float, str], None]] = None) -> np.ndarray:
    """Repaint the ``mask`` (R, R) bool texels of ``texture`` (R, R, 3) sRGB (see the module doc).

    ``weights``: the folder, or the dict :func:`load_components` returns.  ``progress``
    (fraction, message) is called after every step; an exception it raises (a cancel)
    stops the run and propagates, and nothing is returned.  Returns float32 (R, R, 3).
    """
    opts = options or DiffusionOptions()
    opts.check()
    tex = np.clip(np.asarray(texture, np.float32)[..., :3], 0.0, 1.0)
    mask = np.asarray(mask, bool)
    if tex.ndim != 3 or mask.shape != tex.shape[:2]:
        raise ValueError(f"texture (R, R, 3) and mask (R, R) expected, got {tex.shape} and {mask.shape}")
    if not mask.any():
        return tex.copy()
    comp = weights if isinstance(weights, dict) else load_components(weights)
    torch, _, _ = _import()
    unet, vae, control, sched = comp["unet"], comp["vae"], comp["controlnet"], comp["scheduler"]
    size = int(opts.size)
    scale = float(getattr(vae.config, "scaling_factor", 0.18215))
    with torch.no_grad():
        img = _resize(torch.from_numpy(tex).permute(2, 0, 1)[None], size, torch)
        m = (_resize(torch.from_numpy(mask.astype(np.float32))[None, None], size, torch) > 0.0).float()
        x = img * 2.0 - 1.0
        control_img = img * (1.0 - m)                              # the partial texture, unseen = black
        init = vae.encode(x).latent_dist.mean * scale
        lat_size = init.shape[-1]
        m_lat = _resize(m, lat_size, torch, mode="nearest")
        m_lat = torch.maximum(m_lat, (torch.nn.functional.max_pool2d(m, size // lat_size) > 0).float())
        inpaint_unet = unet.config.in_channels == 9
        masked_lat = vae.encode(x * (1.0 - m)).latent_dist.mean * scale if inpaint_unet else None
        cfg = opts.guidance > 1.0
        cond = _encode_text(comp, torch, [opts.prompt])
        text = torch.cat([_encode_text(comp, torch, [opts.negative_prompt]), cond]) if cfg else cond
        sched.set_timesteps(int(opts.steps))
        timesteps = sched.timesteps
        start = min(len(timesteps) - 1, int(round(len(timesteps) * (1.0 - float(opts.strength)))))
        timesteps = timesteps[start:]
        gen = torch.Generator().manual_seed(int(opts.seed))
        noise = torch.randn(init.shape, generator=gen, dtype=init.dtype)
        if opts.strength >= 1.0:
            latents = noise * float(getattr(sched, "init_noise_sigma", 1.0))
        else:
            latents = sched.add_noise(init, noise, timesteps[:1])
        ctrl = torch.cat([control_img] * 2) if cfg else control_img
        n = len(timesteps)
        for i, t in enumerate(timesteps):
            lat_in = torch.cat([latents] * 2) if cfg else latents
            lat_in = sched.scale_model_input(lat_in, t)
            down, mid = control(lat_in, t, encoder_hidden_states=text, controlnet_cond=ctrl,
                                conditioning_scale=float(opts.control_scale), return_dict=False)
            unet_in = lat_in
            if inpaint_unet:
                k = 2 if cfg else 1
                unet_in = torch.cat([lat_in, torch.cat([m_lat] * k), torch.cat([masked_lat] * k)], dim=1)
            eps = unet(unet_in, t, encoder_hidden_states=text, down_block_additional_residuals=down,
                       mid_block_additional_residual=mid).sample
            if cfg:
                e_neg, e_pos = eps.chunk(2)
                eps = e_neg + opts.guidance * (e_pos - e_neg)
            latents = sched.step(eps, t, latents).prev_sample
            if not inpaint_unet:  # keep the known region: the texture's latents, noised to the next step
                known = init if i + 1 == n else sched.add_noise(init, noise, timesteps[i + 1:i + 2])
                latents = m_lat * latents + (1.0 - m_lat) * known
            if progress is not None:
                progress((i + 1) / n, f"denoising step {i + 1}/{n}")
        out = (vae.decode(latents / scale).sample.clamp(-1, 1) + 1.0) / 2.0
        out = _resize(out, tex.shape[0], torch)[0].permute(1, 2, 0).numpy()
    return np.where(mask[..., None], np.clip(out, 0.0, 1.0), tex).astype(np.float32)
