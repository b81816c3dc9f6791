"""The batch summary: ``summary.csv`` (one row per scan, worst first within each status; its
``preview`` column names each scan's picture, ``<id>/preview.png``) and ``summary.png``
(histograms of scan-to-result distance, hole fraction, fit score and time per scan, with the
worst cases and the failures listed; needs matplotlib, an optional package: without it the
PNG is skipped and the summary says so)."""
from __future__ import annotations

import csv
import io
import math
import textwrap
import warnings
from pathlib import Path

import numpy as np

from .task import write_atomic

COLUMNS = ("id", "status", "scan_to_result_cm", "chamfer_cm", "hole_fraction", "distortion", "fit_score",
           "seconds", "peak_rss_mb", "worker", "result", "preview", "scan", "error")
PLOTS = (("scan_to_result_cm", "scan -> result distance (cm, mean)"), ("hole_fraction", "hole fraction"),
         ("fit_score", "fit score (cm, lower is better)"), ("seconds", "time per scan (s)"))


def _number(v) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def worst(records: list[dict], n: int = 8) -> list[dict]:
    """The ``n`` registered scans farthest from their results (largest scan-to-result distance)."""
    good = [r for r in records if r.get("status") != "failed" and _number(r.get("scan_to_result_cm")) is not None]
    return sorted(good, key=lambda r: -float(r["scan_to_result_cm"]))[:n]


def write_csv(path: Path, records: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    order = {"failed": 0, "ok": 1, "skipped": 1}
    for r in sorted(records, key=lambda r: (order.get(r.get("status"), 2),
                                            -(_number(r.get("scan_to_result_cm")) or 0.0))):
        w.writerow({k: ("" if r.get(k) is None else round(r[k], 5) if isinstance(r.get(k), float) else r[k])
                    for k in COLUMNS})
    write_atomic(path, buf.getvalue())


def write_png(path: Path, records: list[dict], title: str) -> str | None:
    """The summary plot; returns None, or why it was not drawn (matplotlib missing)."""
    try:
        with warnings.catch_warnings():  # matplotlib 3.9 with pyparsing 3.3: deprecation notices only
            warnings.simplefilter("ignore", DeprecationWarning)
            import matplotlib

            matplotlib.use("Agg")
            from matplotlib.figure import Figure
            import matplotlib.mathtext  # noqa: F401 - imported here, under the filter
    except ImportError:
        return "summary.png not drawn: matplotlib is not installed (pip install -r requirements-batch.txt)"
    fig = Figure(figsize=(12, 8), dpi=100)
    grid = fig.add_gridspec(2, 3, width_ratios=(1, 1, 1.15))
    done = [r for r in records if r.get("status") != "failed"]
    for n, (key, label) in enumerate(PLOTS):
        ax = fig.add_subplot(grid[n // 2, n % 2])
        values = [v for v in (_number(r.get(key)) for r in done) if v is not None]
        if values:
            ax.hist(values, bins=min(30, max(5, len(values) // 2)), color="#4a7ab8", edgecolor="white")
            ax.axvline(float(np.median(values)), color="#c0392b", lw=1, label="median")
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "no values" + (" (no scan was fitted)" if key == "fit_score" else ""),
                    ha="center", va="center", transform=ax.transAxes, color="grey")
        ax.set_title(f"{label}  (n={len(values)})", fontsize=10)
        ax.set_ylabel("scans")
    ax = fig.add_subplot(grid[:, 2])
    ax.axis("off")
    lines = ["worst scan -> result distance:"]
    lines += [f"  {r['id'][:28]:28s} {float(r['scan_to_result_cm']):6.2f} cm" for r in worst(records)] or ["  (none)"]
    failed = [r for r in records if r.get("status") == "failed"]
    lines += ["", f"failed ({len(failed)}):"]
    for r in failed[:12]:
        lines.append(f"  {r['id'][:36]}")
        lines += [f"    {part}" for part in textwrap.wrap(str(r.get("error", "")), 44, max_lines=3)]
    if len(failed) > 12:
        lines.append(f"  ... and {len(failed) - 12} more (summary.csv)")
    ax.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", family="monospace", fontsize=8.5,
            transform=ax.transAxes)
    fig.suptitle(title, fontsize=12)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_atomic(path, buf.getvalue())
    return None
