"""Tiny line / bar plots as PNG with Pillow (no plotting library needed): loss curves and
benchmark figures."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]


def line_plot(path: str | Path, series: dict[str, tuple[np.ndarray, np.ndarray]], title: str, xlabel: str,
              ylabel: str, log_y: bool = True, size=(720, 420)) -> None:
    """Write ``series`` {name: (x (K,), y (K,))} as lines to a PNG at ``path``."""
    w, h = size
    left, right, top, bottom = 70, 20, 30, 50
    img = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(img)
    xs = np.concatenate([np.asarray(x, float) for x, _ in series.values()])
    ys = np.concatenate([np.asarray(y, float) for _, y in series.values()])
    f = (lambda y: np.log10(np.maximum(y, 1e-12))) if log_y else (lambda y: np.asarray(y, float))
    x0, x1 = xs.min(), max(xs.max(), xs.min() + 1e-9)
    y0, y1 = f(ys).min(), max(f(ys).max(), f(ys).min() + 1e-9)

    def to_px(x, y):
        px = left + (np.asarray(x, float) - x0) / (x1 - x0) * (w - left - right)
        py = h - bottom - (f(y) - y0) / (y1 - y0) * (h - top - bottom)
        return px, py

    draw.rectangle([left, top, w - right, h - bottom], outline="black")
    for k in range(5):
        yv = y0 + (y1 - y0) * k / 4
        py = h - bottom - (yv - y0) / (y1 - y0) * (h - top - bottom)
        draw.line([left - 4, py, left, py], fill="black")
        draw.text((4, py - 6), f"{10 ** yv if log_y else yv:.3g}", fill="black")
        xv = x0 + (x1 - x0) * k / 4
        px = left + (xv - x0) / (x1 - x0) * (w - left - right)
        draw.line([px, h - bottom, px, h - bottom + 4], fill="black")
        draw.text((px - 10, h - bottom + 8), f"{xv:.4g}", fill="black")
    for i, (name, (x, y)) in enumerate(series.items()):
        px, py = to_px(x, y)
        colour = COLOURS[i % len(COLOURS)]
        draw.line(list(zip(px.tolist(), py.tolist())), fill=colour, width=2)
        draw.text((left + 10, top + 8 + 14 * i), name, fill=colour)
    draw.text((left, 8), title, fill="black")
    draw.text((w // 2 - 40, h - 18), xlabel, fill="black")
    draw.text((4, top - 22), ylabel, fill="black")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def bar_plot(path: str | Path, groups: list[str], bars: dict[str, list[float]], title: str, ylabel: str,
             size=(720, 420)) -> None:
    """Grouped bars: ``bars`` {series name: one value per group} to a PNG at ``path``."""
    w, h = size
    left, right, top, bottom = 60, 20, 40, 50
    img = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(img)
    top_value = max(max(v) for v in bars.values()) * 1.1 or 1.0
    draw.rectangle([left, top, w - right, h - bottom], outline="black")
    slot = (w - left - right) / len(groups)
    bw = slot * 0.8 / len(bars)
    for k in range(5):
        yv = top_value * k / 4
        py = h - bottom - yv / top_value * (h - top - bottom)
        draw.line([left - 4, py, left, py], fill="black")
        draw.text((4, py - 6), f"{yv:.3g}", fill="black")
    for gi, g in enumerate(groups):
        draw.text((left + gi * slot + 4, h - bottom + 8), g, fill="black")
        for si, (name, values) in enumerate(bars.items()):
            x = left + gi * slot + slot * 0.1 + si * bw
            py = h - bottom - values[gi] / top_value * (h - top - bottom)
            draw.rectangle([x, py, x + bw - 2, h - bottom], fill=COLOURS[si % len(COLOURS)])
    for si, name in enumerate(bars):
        draw.text((left + 10 + 110 * si, top - 16), name, fill=COLOURS[si % len(COLOURS)])
    draw.text((left, 6), title, fill="black")
    draw.text((4, h - 18), ylabel, fill="black")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
