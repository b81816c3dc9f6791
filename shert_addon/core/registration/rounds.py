"""Fit <-> SNS alternation: refit the body to the SNS pairs of a registration
(``fitting.refit``), sample again, keep the new result while the covered surface grows."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from ..fitting import diff_body
from ..fitting.refit import refit_to_pairs
from .pipeline import RegistrationResult

Progress = Callable[[float, str], None]


def alternate(first: RegistrationResult, sample, rounds: int, progress: Progress | None = None,
              skip_coverage: float | None = None) -> RegistrationResult:
    """Fit <-> SNS alternation: refit the body to the SNS pairs of the latest result
    (``fitting.refit``), ``sample`` again (params -> RegistrationResult), keep the new result
    unless the covered surface shrinks (by > 0.5 % of the body surface); stop when it grows by
    less than 0.3 %, or after ``rounds``. Skipped when the first SNS covers at least ``skip_coverage`` of the body surface (None: never
    skipped): the fit already matches the scan there. The returned result's ``refit`` lists
    the rounds (pairs, mean pair distance before the refit in cm, hole fraction after, kept),
    or why they were skipped, and its timings hold every round's."""
    history: list[dict] = []
    if rounds <= 0:
        return first
    covered = 1.0 - float(first.hole_fraction)
    if skip_coverage is not None and covered >= skip_coverage:
        why = (f"the first SNS covers {100 * covered:.1f}% of the body surface (>= {100 * skip_coverage:.0f}%): "
               "the fit already matches the scan")
        if progress:
            progress(0.5, f"fit <-> SNS rounds skipped: {why}")
        first.refit = [{"skipped": why, "coverage": round(covered, 4)}]
        return first
    best = first
    for k in range(rounds):
        t = time.perf_counter()
        st = best.subtemplate
        n0 = st.body.n_vertices
        pairs = np.flatnonzero(~best.completed_mask[:n0])
        normals = st.normals(best.template_posed)[:n0]
        if progress:
            progress(0.5, f"refit {k + 1}: the body to {len(pairs)} SNS pairs")
        params, info = refit_to_pairs(diff_body(st.body), best.params, pairs, best.posed_vertices[pairs],
                                      normals[pairs])
        refit_s = time.perf_counter() - t
        candidate = sample(params)
        gain = best.hole_fraction - candidate.hole_fraction
        kept = gain > -0.005
        history.append({"round": k + 1, "pairs": int(len(pairs)), "pair_cm": info["start_cm"],
                        "hole_fraction": round(float(candidate.hole_fraction), 4), "kept": bool(kept),
                        "refit_s": round(refit_s, 3), "sns_s": round(candidate.timings["total_s"], 3)})
        timings = {**best.timings, f"round{k + 1}_refit_s": refit_s,
                   **{f"round{k + 1}_{key}": v for key, v in candidate.timings.items()}}
        if kept:
            best = candidate
        best.timings = timings
        if not kept or gain < 0.003:
            break
    best.refit = history
    return best


__all__ = ["alternate"]
