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


def train_completion(out: str | Path, steps: int = 900, batch: int = 8, n_subjects: int = 176, n_val: int | None = None,
                     resolution: int = 128, width: int = 16, levels: int = 4, lr: float = 2e-3, seed: int = 0,
                     results: str | Path | None = None, cache: str | Path | None = None, resume: bool = True,
                     device: str = "auto", threads: int | None = None, scan_triangles: int = 60_000,
                     stream=None, max_minutes: float | None = None) -> dict:
    """Train and write ``out`` (+ ``.ckpt``, ``.log.json``, ``.loss.png``); returns a summary dict."""
    torch = require_torch()
    from ..core.body import load_body_model
    from ..core.subtemplate import build_subtemplate
    from .completion_data import build_dataset

    stream = stream or sys.stderr
    n_val = min(16, max(2, n_subjects // 10)) if n_val is None else n_val
    if n_subjects >= BENCH_SEED0:
        raise ValueError(f"at most {BENCH_SEED0 - 1} training subjects (seeds from {BENCH_SEED0} are held out)")
    if not 2 <= n_val < n_subjects - 1:
        raise ValueError("need at least 2 validation subjects and 2 training subjects")
    if threads:
        torch.set_num_threads(int(threads))
    t0 = time.perf_counter()
    body = load_body_model("anny")
    st = build_subtemplate(body)
    cache = Path(cache) if cache else Path("build/learned/completion_subjects")
    extra = None
    if results:
        from ..services.learned import result_samples

        extra = result_samples(results, st, resolution)
    data = build_dataset(body, st, list(range(n_subjects)), resolution, cache, scan_triangles,
                         _progress(stream), extra)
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
                     "user_results": 0 if extra is None else len(extra), "seeds": f"0..{n_subjects - 1}",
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


def train_refinement(out, **kwargs) -> dict:
    """Placeholder until the refinement network lands (see ``core.learned`` docstring)."""
    raise ValueError("train refinement: the refinement network is not built yet (completion only)")
