"""Forward-pass time of the shipped U-Nets (assets/completion_unet.pt, refinement_unet.pt) at
their resolution, torch against the numpy path, in one process, calls interleaved (developers
only; used for docs/benchmarks.md, "Learned stages without torch"):

    python tools/unet_backend_timings.py [--threads 1] [--repeats 20] [--json timings.json]

``--threads`` caps torch's intra-op threads and numpy's BLAS threads (set before numpy loads).
Prints per network: best and median milliseconds of each backend, their ratio, and the
largest difference of the outputs relative to the largest torch output."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args()
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)
    import numpy as np
    import torch

    from shert_addon.core.learned import completion_net, refinement_net
    from shert_addon.core.learned.backends import load_network
    from shert_addon.services import learned

    torch.set_num_threads(args.threads)
    rows = []
    for kind, name, default in (("completion", learned.WEIGHTS_NAME, completion_net.DEFAULT_CONFIG),
                                ("refinement", learned.REFINE_WEIGHTS_NAME, refinement_net.DEFAULT_CONFIG)):
        path = learned.default_weights(name)
        loaded = {b: load_network(path, kind, default, backend=b) for b in ("torch", "numpy")}
        config, nets = loaded["numpy"][0], {b: net for b, (_, _, net) in loaded.items()}
        r = int(config["resolution"])
        x = np.random.default_rng(0).normal(size=(1, int(config["in_channels"]), r, r)).astype(np.float32)
        outs = {b: net(x) for b, net in nets.items()}  # warm-up
        times = {b: [] for b in nets}
        for i in range(args.repeats):
            for b in (("torch", "numpy") if i % 2 == 0 else ("numpy", "torch")):
                t = time.perf_counter()
                nets[b](x)
                times[b].append(time.perf_counter() - t)
        row = {"network": kind, "resolution": r, "in_channels": int(config["in_channels"]), "threads": args.threads,
               "repeats": args.repeats,
               **{f"{b}_{q}_ms": round(1e3 * float(f(times[b])), 2) for b in nets for q, f in
                  (("best", np.min), ("median", np.median))},
               "max_rel_diff": float(np.abs(outs["numpy"] - outs["torch"]).max() / np.abs(outs["torch"]).max())}
        row["numpy_over_torch_median"] = round(row["numpy_median_ms"] / row["torch_median_ms"], 2)
        rows.append(row)
        print(f"{kind:10s} {r}^2 x{row['in_channels']:2d}, {args.threads} thread(s): "
              f"torch {row['torch_best_ms']:7.1f} ms best / {row['torch_median_ms']:7.1f} median; numpy {row['numpy_best_ms']:7.1f} best / "
              f"{row['numpy_median_ms']:7.1f} median ({row['numpy_over_torch_median']}x); "
              f"max rel diff {row['max_rel_diff']:.2g}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
