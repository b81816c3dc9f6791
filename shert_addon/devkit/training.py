"""The training loop shared by the learned stages: deterministic batches, Adam with cosine
decay, resumable checkpoints, a progress bar, a JSON log and a loss-curve PNG.

``fit(model, batch_fn, loss_fn, steps, out, ...)``: ``batch_fn(rng, step)`` returns numpy
arrays (inputs, targets, region); the batch of step k depends only on (seed, k), so a resumed
run draws exactly the batches an uninterrupted one would. Checkpoint: ``<out>.ckpt``
(model, optimiser, step, log), written every ``checkpoint_every`` steps; the final weights
go through ``core.learned.weights.save_weights``.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..core.learned import require_torch
from ..core.learned.weights import save_weights
from .plots import line_plot


def pick_device(name: str = "auto"):
    torch = require_torch()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def _bar(step: int, steps: int, loss: float, val: float | None, per_step: float, stream) -> None:
    width = 30
    done = int(width * step / steps)
    eta = per_step * (steps - step) / 60
    text = (f"[{'#' * done}{'.' * (width - done)}] {step}/{steps} loss {loss:.4g}"
            + (f" val {val:.4g}" if val is not None else "") + f" {per_step:.2f} s/step eta {eta:.1f} min")
    if stream.isatty():
        stream.write("\r" + text + ("\n" if step == steps else ""))
    elif step == steps or step % 25 == 0:
        stream.write(text + "\n")
    stream.flush()


def fit(model, batch_fn: Callable, loss_fn: Callable, steps: int, out: str | Path, kind: str, config: dict,
        seed: int = 0, lr: float = 2e-3, val_batch=None, eval_every: int = 50, checkpoint_every: int = 100,
        resume: bool = True, device: str = "auto", meta: dict | None = None, stream=None,
        max_minutes: float | None = None, loss_name: str = "hidden-region MSE") -> dict:
    """Train ``model`` for ``steps`` steps; write ``out`` (weights), ``<out>.ckpt``,
    ``<out stem>.log.json`` and ``<out stem>.loss.png``. ``max_minutes``: stop this run
    earlier (after a checkpoint; the log says ``stopped_early``; running again resumes).
    Returns the log dict."""
    torch = require_torch()
    stream = stream or sys.stderr
    out = Path(out)
    ckpt = out.with_name(out.name + ".ckpt")
    dev = pick_device(device)
    torch.manual_seed(seed)
    model.to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(k, steps) / steps)))
    log = {"kind": kind, "config": config, "seed": seed, "lr": lr, "steps": steps, "device": str(dev),
           "train": [], "val": [], "seconds": 0.0, **(meta or {})}
    start = 0
    if resume and ckpt.is_file():
        state = torch.load(ckpt, map_location=dev, weights_only=False)
        if state["config"] != config or state["seed"] != seed:
            raise ValueError(f"{ckpt}: a checkpoint of another configuration or seed; delete it or pass the same options")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        start, log = int(state["step"]), state["log"]
        log["steps"] = steps
        stream.write(f"resuming {kind} training at step {start} from {ckpt}\n")

    def to_t(a):
        return torch.from_numpy(np.ascontiguousarray(a)).to(dev)

    def evaluate():
        model.eval()
        with torch.no_grad():
            x, y, r = (to_t(a) for a in val_batch)
            v = float(loss_fn(model(x), y, r))
        model.train()
        return v

    def save_ckpt(step):
        tmp = ckpt.with_name(ckpt.name + ".tmp")
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(), "step": step,
                    "log": log, "config": config, "seed": seed}, tmp)
        tmp.replace(ckpt)

    model.train()
    t_run = time.perf_counter()
    seconds0 = log["seconds"]
    val = log["val"][-1][1] if log["val"] else None
    recent = []
    for step in range(start, steps):
        rng = np.random.default_rng([seed, step])
        x, y, r = (to_t(a) for a in batch_fn(rng, step))
        loss = loss_fn(model(x), y, r)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        value = float(loss.detach())
        recent.append(value)
        log["train"].append([step + 1, value])
        done = step + 1
        if val_batch is not None and (done % eval_every == 0 or done == steps):
            val = evaluate()
            log["val"].append([done, val])
        log["seconds"] = seconds0 + time.perf_counter() - t_run
        per_step = log["seconds"] / max(done, 1) if start == 0 else (time.perf_counter() - t_run) / (done - start)
        _bar(done, steps, float(np.mean(recent[-25:])), val, per_step, stream)
        late = max_minutes is not None and time.perf_counter() - t_run > 60.0 * max_minutes
        if done % checkpoint_every == 0 or done == steps or late:
            save_ckpt(done)
        if late and done < steps:
            log["stopped_early"] = {"step": done, "of": steps, "reason": f"--max-minutes {max_minutes}"}
            stream.write(f"stopped at step {done} of {steps} (time limit); run again to resume\n")
            break
    if "stopped_early" in log and len(log["train"]) >= steps:
        del log["stopped_early"]
    model.eval()
    final = {"train_loss_last100": float(np.mean([v for _, v in log["train"][-100:]])) if log["train"] else None,
             "val_loss": log["val"][-1][1] if log["val"] else None}
    log["final"] = final
    save_weights(out, kind, model, config, {k: log[k] for k in log if k not in ("train", "val")})
    stem = out.with_suffix("")
    Path(f"{stem}.log.json").write_text(json.dumps(log, indent=1))
    if log["train"]:
        tr = np.asarray(log["train"], float)
        k = max(1, min(25, len(tr) // 10))
        smooth = np.convolve(tr[:, 1], np.ones(k) / k, mode="valid")
        series = {"train (running mean)": (tr[k - 1:, 0], smooth)}
        if log["val"]:
            va = np.asarray(log["val"], float)
            series["validation"] = (va[:, 0], va[:, 1])
        line_plot(f"{stem}.loss.png", series, f"{kind} training loss ({loss_name}, units {config.get('units', '')})",
                  "step", "loss")
    return log
