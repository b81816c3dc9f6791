"""Fit <-> SNS alternation: refit the body to the SNS pairs of a registration
(``fitting.refit``), sample again, keep the new result while the covered surface grows."""
from __future__ import annotations

import time
from typing import Callable

from ..fitting import diff_body
from ..fitting.refit import refit_to_pairs
from .pipeline import RegistrationResult

Progress = Callable[[float, str], None]


def alternate(first, sample, rounds: int, progress: Progress | None = None,
              skip_coverage: float | None = None) -> RegistrationResult:
    """Fit <-> SNS alternation: refit the body to the SNS pairs of the latest pass
    (``refit_pairs()``; ``fitting.refit``), ``sample`` again (params -> a pass), keep the new
    pass unless the covered surface shrinks (by > 0.5 % of the body surface); stop when it grows
    by less than 0.3 %, or after ``rounds``. A pass is a ``pipeline.SampledPass`` (SNS only: the
    fill, the shard repair and the unpose run once, on the pass kept last, ``completed()``) or a
    RegistrationResult. Skipped when the first SNS covers at least ``skip_coverage`` of the body
    surface (None: never skipped): the fit already matches the scan. The returned result's
    ``refit`` lists the rounds (pairs, mean pair distance before the refit in cm, hole fraction
    after, kept), or why they were skipped, and its timings hold every round's (a pass's
    completion under its own keys: ``completion_s``, ``round1_completion_s``, ...)."""
    history: list[dict] = []
    covered = 1.0 - float(first.hole_fraction)
    if rounds > 0 and skip_coverage is not None and covered >= skip_coverage:
        why = (f"the first SNS covers {100 * covered:.1f}% of the body surface (>= {100 * skip_coverage:.0f}%): "
               "the fit already matches the scan")
        if progress:
            progress(0.5, f"fit <-> SNS rounds skipped: {why}")
        result = first.completed(progress)
        result.refit = [{"skipped": why, "coverage": round(covered, 4)}]
        return result
    best, prefix, timings = first, "", dict(first.timings)
    for k in range(max(rounds, 0)):
        t = time.perf_counter()
        st = best.subtemplate
        pairs, points, normals = best.refit_pairs()
        if progress:
            progress(0.5, f"refit {k + 1}: the body to {len(pairs)} SNS pairs")
        params, info = refit_to_pairs(diff_body(st.body), best.params, pairs, points, normals)
        refit_s = time.perf_counter() - t
        candidate = sample(params)
        gain = best.hole_fraction - candidate.hole_fraction
        kept = gain > -0.005
        history.append({"round": k + 1, "pairs": int(len(pairs)), "pair_cm": info["start_cm"],
                        "hole_fraction": round(float(candidate.hole_fraction), 4), "kept": bool(kept),
                        "refit_s": round(refit_s, 3), "sns_s": round(candidate.timings["total_s"], 3)})
        timings.update({f"round{k + 1}_refit_s": refit_s,
                        **{f"round{k + 1}_{key}": v for key, v in candidate.timings.items()}})
        if kept:
            best, prefix = candidate, f"round{k + 1}_"
        if not kept or gain < 0.003:
            break
    result = best.completed(progress)
    timings.update({prefix + key: v for key, v in result.timings.items()})
    result.timings = timings
    if rounds > 0:
        result.refit = history
    return result


__all__ = ["alternate"]
