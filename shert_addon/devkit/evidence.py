"""Defaults by evidence (issue 24, item 6): which fill or refinement a benchmark's figures
make the default.

A learned completion becomes the default only if it beats the best classical fill by at
least ``MARGIN`` (15 %) on both the mean and the p95 of the held-out cut holes (the best
classical figure of each: the lower of harmonic and biharmonic); the refinement only if it
beats the best smoothing on both the distance and the normal error by that margin.
"""
from __future__ import annotations

MARGIN = 0.15
CLASSICAL_DEFAULT = "biharmonic"  # what ships when no learned stage earns its place


def choose_completion(figures: dict, learned: str = "learned", classical=("harmonic", "biharmonic"),
                      margin: float = MARGIN) -> dict:
    """``figures``: {fill: {"mean_mm", "p95_mm"}}. Returns {"default": the fill to ship,
    "ratio_mean" / "ratio_p95": learned / best classical (<= 1 - margin needed),
    "best_classical_mean" / "best_classical_p95": which fill set each bar}."""
    best_mean = min(classical, key=lambda k: figures[k]["mean_mm"])
    best_p95 = min(classical, key=lambda k: figures[k]["p95_mm"])
    ratio_mean = figures[learned]["mean_mm"] / figures[best_mean]["mean_mm"]
    ratio_p95 = figures[learned]["p95_mm"] / figures[best_p95]["p95_mm"]
    wins = ratio_mean <= 1.0 - margin and ratio_p95 <= 1.0 - margin
    return {"default": learned if wins else CLASSICAL_DEFAULT, "ratio_mean": round(float(ratio_mean), 4),
            "ratio_p95": round(float(ratio_p95), 4), "best_classical_mean": best_mean,
            "best_classical_p95": best_p95, "needed": round(1.0 - margin, 4)}


def choose_refinement(figures: dict, refined: str, baselines, margin: float = MARGIN) -> dict:
    """``figures``: {method: {"mean_mm", "normal_deg"}}; ``baselines``: the smoothing methods
    (and "none"). Returns {"on_by_default": bool, "ratio_distance", "ratio_normals": refined
    / the best baseline of each figure}."""
    best_d = min(figures[m]["mean_mm"] for m in baselines)
    best_n = min(figures[m]["normal_deg"] for m in baselines)
    rd, rn = figures[refined]["mean_mm"] / best_d, figures[refined]["normal_deg"] / best_n
    return {"on_by_default": bool(rd <= 1.0 - margin and rn <= 1.0 - margin), "ratio_distance": round(float(rd), 4),
            "ratio_normals": round(float(rn), 4), "needed": round(1.0 - margin, 4)}
