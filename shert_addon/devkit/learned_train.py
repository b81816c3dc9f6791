"""``python -m shert_addon train completion --out weights.pt``: dataset (cached once), then
the self-supervised training of the completion U-Net (``core.learned.completion_net``).

Data: virtual-scanner subjects of both families (``completion_data``), seeds
``0 .. n_subjects - 1``; the last ``n_val`` of them (default min(16, N/10)) are the validation set (their own holes
+ the holes of other validation samples, a fixed draw). ``results``: a folder of the user's
registered results (.blend / .glb, ``services.learned.result_samples``), added to training.
Held-out benchmark seeds start at ``BENCH_SEED0`` and are never used here.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from ..core.learned import completion_net, require_torch
from . import training

BENCH_SEED0 = 10_000


def _progress(stream):
    def report(fraction, message):
        stream.write(f"[data {100 * fraction:5.1f}%] {message}\n")
        stream.flush()
    return report


def _split(n_subjects: int, n_val: int, threads: int | None) -> int:
    """Check a training / validation split of virtual-scanner subjects (the benchmark's seeds
    are held out) and set torch's thread count; returns ``n_val``."""
    if n_subjects >= BENCH_SEED0:
        raise ValueError(f"at most {BENCH_SEED0 - 1} training subjects (seeds from {BENCH_SEED0} are held out)")
    if not 2 <= n_val < n_subjects - 1:
        raise ValueError("need at least 2 validation subjects and 2 training subjects")
    if threads:
        require_torch().set_num_threads(int(threads))
    return n_val


def train_completion(out: str | Path, steps: int = 900, batch: int = 8, n_subjects: int = 176, n_val: int | None = None,
                     resolution: int = 128, width: int = 16, levels: int = 4, lr: float = 2e-3, seed: int = 0,
                     results: str | Path | None = None, cache: str | Path | None = None, resume: bool = True,
                     device: str = "auto", threads: int | None = None, scan_triangles: int = 60_000,
                     stream=None, max_minutes: float | None = None, family: str = "mixed") -> dict:
    """Train and write ``out`` (+ ``.ckpt``, ``.log.json``, ``.loss.png``); returns a summary dict.
    ``family``: "mixed" (tight and realistic subjects) or "dressed" (the dressed family's
    development split: its held-out subjects and garments are never drawn)."""
    torch = require_torch()
    from ..core.body import load_body_model
    from ..core.registration.subtemplate import build_subtemplate
    from .completion_data import build_dataset

    stream = stream or sys.stderr
    n_val = _split(n_subjects, min(16, max(2, n_subjects // 10)) if n_val is None else n_val, threads)
    t0 = time.perf_counter()
    body = load_body_model("anny")
    st = build_subtemplate(body)
    cache = Path(cache) if cache else Path("build/learned/completion_subjects")
    extra = None
    if results:
        from ..services.learned import result_samples

        extra = result_samples(results, st, resolution)
    data = build_dataset(body, st, list(range(n_subjects)), resolution, cache, scan_triangles,
                         _progress(stream), extra, family)
    data_s = time.perf_counter() - t0
    s = len(data["disp"])
    val_idx = np.arange(n_subjects - n_val, n_subjects)
    train_idx = np.setdiff1d(np.arange(s), val_idx)
    train_data = {k: (v[train_idx] if k != "coverage" else v) for k, v in data.items()}
    val_data = {k: (v[val_idx] if k != "coverage" else v) for k, v in data.items()}
    val_rng = np.random.default_rng([seed, 999_999])
    val_batch = completion_net.artificial_batch(val_data, np.arange(len(val_idx)), val_rng)
    config = {**completion_net.DEFAULT_CONFIG, "width": width, "levels": levels, "resolution": resolution,
              "units": f"({completion_net.DISP_SCALE} m)^2"}
    model = completion_net.build_net(config)

    def batch_fn(rng, step):
        return completion_net.artificial_batch(train_data, rng.integers(0, len(train_idx), batch), rng)

    meta = {"data": {"subjects": int(n_subjects - n_val), "validation_subjects": int(n_val),
                     "user_results": 0 if extra is None else len(extra), "seeds": f"0..{n_subjects - 1}", "family": family,
                     "families": {f: int((data["family"][train_idx] == f).sum()) for f in np.unique(data["family"])},
                     "cuts": {c: int((data["cut"][train_idx] == c).sum()) for c in np.unique(data["cut"])},
                     "scan_triangles": scan_triangles, "dataset_seconds": round(data_s, 1)},
            "batch": batch, "torch_threads": torch.get_num_threads()}
    log = training.fit(model, batch_fn, completion_net.hidden_loss, steps, out, completion_net.KIND, config,
                       seed=seed, lr=lr, val_batch=val_batch, resume=resume, device=device, meta=meta, stream=stream,
                       max_minutes=max_minutes)
    return {"out": str(out), "steps": steps, "seconds_training": round(log["seconds"], 1),
            "seconds_dataset": round(data_s, 1), "final": log["final"], "device": log["device"],
            "train_samples": int(len(train_idx)), "validation_samples": int(len(val_idx)),
            "stopped_early": log.get("stopped_early")}


def refinement_batch(data: dict, index: np.ndarray, rng: np.random.Generator | None = None, fd_mask=None,
                     colour_drop: float = 0.3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs (B, 29, R, R), targets (B, 7, R, R) (``refinement_net.targets_from``) and loss
    regions (B, 2, R, R) of samples ``index`` of a ``refinement_data.build_dataset`` dict; with
    ``rng``, each sample loses its colour channels with probability ``colour_drop`` (scans
    without colour)."""
    from ..core.learned.refine_maps import N_VIEW_FEATURES
    from ..core.learned.refinement_net import targets_from

    x = data["x"][index].copy()
    if rng is not None:
        drop = rng.random(len(index)) < colour_drop
        for v in range(2):
            c0 = 12 + v * N_VIEW_FEATURES + 5
            x[drop, c0:c0 + 3] = 0.0
    valid = data["valid"][index] > 0.5
    r = valid.shape[-1]
    fd = np.zeros_like(valid)
    fd[:, :-1, :-1] = valid[:, :-1, :-1] & valid[:, :-1, 1:] & valid[:, 1:, :-1]
    if fd_mask is not None:
        fd[:, :-1, :-1] &= fd_mask[None] > 0.5
    region = np.stack([valid, fd], axis=1).astype(np.float32)
    assert region.shape[-1] == r
    return x, targets_from(x, data["z"][index]), region


def train_refinement(out: str | Path, steps: int = 600, batch: int = 6, n_subjects: int = 56, n_val: int | None = None,
                     resolution: int = 128, width: int = 16, levels: int = 4, lr: float = 2e-3, seed: int = 0,
                     smooth_iterations: int | None = None, cache: str | Path | None = None, resume: bool = True,
                     device: str = "auto", threads: int | None = None, scan_triangles: int = 30_000,
                     stream=None, max_minutes: float | None = None, results=None) -> dict:
    """Train the refinement U-Net (``core.learned.refinement_net``) on degraded virtual scans
    (``refinement_data``: per seed one dense-noise and one low-resolution scan) and write
    ``out`` (+ ``.ckpt``, ``.log.json``, ``.loss.png``); the last ``n_val`` seeds (default
    max(2, N/10)) validate. Returns a summary dict."""
    torch = require_torch()
    from ..core.body import load_body_model
    from ..core.learned import refinement_net
    from ..core.learned.refine_maps import difference_mask
    from ..core.learned.uvmaps import UVSampler
    from ..core.registration.subtemplate import build_subtemplate
    from .refinement_data import build_dataset

    if results:
        raise ValueError("train refinement: --results is not supported (a result holds no clean ground truth)")
    stream = stream or sys.stderr
    n_val = _split(n_subjects, max(2, n_subjects // 10) if n_val is None else n_val, threads)
    smooth = int(refinement_net.DEFAULT_CONFIG["smooth_iterations"] if smooth_iterations is None else smooth_iterations)
    t0 = time.perf_counter()
    body = load_body_model("anny")
    st = build_subtemplate(body)
    cache = Path(cache) if cache else Path("build/learned/refinement_subjects")
    data = build_dataset(body, st, list(range(n_subjects)), resolution, smooth, cache, scan_triangles,
                         _progress(stream))
    data_s = time.perf_counter() - t0
    fd_mask = difference_mask(UVSampler(st.faces, st.corner_uvs, st.n_vertices, resolution))
    is_val = data["seeds"] >= n_subjects - n_val
    train_idx, val_idx = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    val_batch = refinement_batch(data, val_idx, None, fd_mask)
    config = {**refinement_net.DEFAULT_CONFIG, "width": width, "levels": levels, "resolution": resolution,
              "smooth_iterations": smooth, "units": f"({refinement_net.REFINE_SCALE} m)^2 + "
              f"{refinement_net.NORMAL_WEIGHT} (1 - cos)"}
    model = refinement_net.build_net(config)

    def batch_fn(rng, step):
        return refinement_batch(data, train_idx[rng.integers(0, len(train_idx), batch)], rng, fd_mask)

    meta = {"data": {"subjects": int(n_subjects - n_val), "validation_subjects": int(n_val),
                     "samples": int(len(train_idx)), "seeds": f"0..{n_subjects - 1}",
                     "families": {f: int((data["family"][train_idx] == f).sum()) for f in np.unique(data["family"])},
                     "conditions": {c: int((data["condition"][train_idx] == c).sum())
                                    for c in np.unique(data["condition"])},
                     "scan_triangles": scan_triangles, "dataset_seconds": round(data_s, 1)},
            "batch": batch, "torch_threads": torch.get_num_threads()}
    log = training.fit(model, batch_fn, refinement_net.refine_loss, steps, out, refinement_net.KIND, config,
                       seed=seed, lr=lr, val_batch=val_batch, resume=resume, device=device, meta=meta, stream=stream,
                       max_minutes=max_minutes, loss_name="displacement MSE + normal term")
    return {"out": str(out), "steps": steps, "seconds_training": round(log["seconds"], 1),
            "seconds_dataset": round(data_s, 1), "final": log["final"], "device": log["device"],
            "train_samples": int(len(train_idx)), "validation_samples": int(len(val_idx)),
            "stopped_early": log.get("stopped_early")}
