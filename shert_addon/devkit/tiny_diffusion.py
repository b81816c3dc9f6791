"""Tiny random-weight diffusion models in diffusers' folder layout, made here (nothing
downloaded): a few-thousand-parameter UNet / VAE / ControlNet / CLIP text encoder and a
byte-level CLIP tokenizer whose vocabulary is written here. For the tests, and for
``python -m shert_addon.devkit.tiny_diffusion`` (the CPU time of one denoising step at
512 x 512 with these models: a speed figure of the code path, not of a real model, and
no quality figure)."""
from __future__ import annotations

import json
from pathlib import Path

CROSS = 16


def _byte_vocab():
    """GPT-2 style byte -> unicode table (each byte one printable character), for the vocab."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return [chr(c) for c in cs]


def write_tokenizer(folder: Path):
    import transformers

    folder.mkdir(parents=True, exist_ok=True)
    chars = _byte_vocab()
    vocab = {}
    for c in chars:
        vocab[c] = len(vocab)
    for c in chars:
        vocab[c + "</w>"] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    tok = transformers.CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), model_max_length=16)
    tok.save_pretrained(folder)
    return len(vocab)


def make_tiny_weights(folder, inpaint_unet: bool = False, skip: tuple = ()) -> Path:
    """Write unet/ vae/ controlnet/ text_encoder/ tokenizer/ scheduler/ under ``folder``."""
    import diffusers
    import torch
    import transformers

    folder = Path(folder)
    torch.manual_seed(0)
    n_vocab = write_tokenizer(folder / "tokenizer")
    blocks = dict(block_out_channels=(8, 16), layers_per_block=1, norm_num_groups=4, cross_attention_dim=CROSS,
                  attention_head_dim=2, down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"))
    parts = {
        "unet": diffusers.UNet2DConditionModel(in_channels=9 if inpaint_unet else 4, out_channels=4, sample_size=8,
                                               up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), **blocks),
        "controlnet": diffusers.ControlNetModel(in_channels=4, conditioning_embedding_out_channels=(4, 4, 4, 4),
                                                **blocks),
        "vae": diffusers.AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(4, 4, 4, 4),
                                       down_block_types=("DownEncoderBlock2D",) * 4,
                                       up_block_types=("UpDecoderBlock2D",) * 4, layers_per_block=1,
                                       norm_num_groups=2, sample_size=64),
        "text_encoder": transformers.CLIPTextModel(transformers.CLIPTextConfig(
            vocab_size=n_vocab, hidden_size=CROSS, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
            max_position_embeddings=16, bos_token_id=n_vocab - 2, eos_token_id=n_vocab - 1, pad_token_id=n_vocab - 1)),
        "scheduler": diffusers.DDIMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012,
                                             clip_sample=False, set_alpha_to_one=False),
    }
    for name, model in parts.items():
        if name not in skip:
            model.save_pretrained(folder / name)
    return folder


def step_time(size: int = 512, steps: int = 4, inpaint_unet: bool = False) -> dict:
    """Seconds per DDIM step (mean over ``steps``, after a warm-up run) at ``size`` pixels."""
    import tempfile
    import time

    import numpy as np

    from ..core.texture.diffusion import DiffusionOptions, load_components, repaint

    with tempfile.TemporaryDirectory() as d:
        comp = load_components(make_tiny_weights(Path(d) / "w", inpaint_unet=inpaint_unet))
        tex = np.random.default_rng(0).uniform(size=(size, size, 3)).astype(np.float32)
        mask = np.zeros((size, size), bool)
        mask[size // 4: 3 * size // 4] = True
        stamps = []
        opts = DiffusionOptions(prompt="skin", steps=steps, size=size)
        repaint(tex, mask, comp, DiffusionOptions(prompt="skin", steps=1, size=size))  # warm-up
        t0 = time.perf_counter()
        repaint(tex, mask, comp, opts, progress=lambda f, m: stamps.append(time.perf_counter()))
        total = time.perf_counter() - t0
    per_step = float(np.mean(np.diff([t0] + stamps)[1:])) if len(stamps) > 1 else total
    return dict(size=size, steps=steps, unet_channels=9 if inpaint_unet else 4, per_step_s=round(per_step, 4),
                total_s=round(total, 3))


if __name__ == "__main__":
    import json

    for mode in (False, True):
        print(json.dumps(step_time(inpaint_unet=mode)))
