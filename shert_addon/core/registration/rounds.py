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


#: the refit's pairs: every k-th of them, at most this many (docs/benchmarks.md "Issues 23 and 26, fifth
#: pass": the refit's joints move by as much with a third of the pairs, at under half the time)
MAX_PAIRS = 2500
#: the parts whose pairs the refit leaves out: the scalp, under hair, hoods and hats, whose cloth lies
#: off the head by uneven depths and tips it (the face and the neck hold the head; docs/benchmarks.md
#: "Issues 23 and 26, fifth pass": realistic joints after one refit 1.57 -> 1.49 cm, mean of 5)
LEFT_OUT_PARTS = ("head",)
#: on a scan the first SNS covers well (``skip_coverage``), a refit that moves the paired body vertices
#: by less than this (cm, mean) ends the rounds unsampled: the fit already matches the scan. Coverage
#: alone said nothing of the joints (docs/benchmarks.md "Issues 23 and 26, fifth pass": realistic 3002
#: and 3005 cover 91-95 % and their rounds take 0.09-0.43 cm off the joint error; their refits move 0.3-0.45 cm)
MIN_MOVE_CM = 0.2


def alternate(first, sample, rounds: int, progress: Progress | None = None,
              skip_coverage: float | None = None, min_move_cm: float = MIN_MOVE_CM) -> RegistrationResult:
    """Fit <-> SNS alternation: refit the body to the SNS pairs of the latest pass
    (``refit_pairs()``; ``fitting.refit``, on at most ``MAX_PAIRS`` of them), ``sample`` again
    (params -> a pass), keep the new pass unless the covered surface shrinks (by > 0.5 % of the
    body surface); stop when it grows by less than 0.3 %, or after ``rounds``. A pass is a
    ``pipeline.SampledPass`` (SNS only: the fill, the shard repair and the unpose run once, on
    the pass kept last, ``completed()``) or a RegistrationResult. When the first SNS covers at
    least ``skip_coverage`` of the body surface (None: never), a refit that moves the paired body
    vertices by less than ``min_move_cm`` (mean) is not sampled and ends the rounds, the pass
    before it kept (the first: ``refit`` says "skipped"). The returned result's ``refit`` lists
    the rounds (pairs, mean pair distance before the refit and how far the refit moved the
    body, in cm, hole fraction after, kept), or why they were skipped, and its timings hold
    every round's (a pass's completion under its own keys: ``completion_s``, ``round1_completion_s``, ...)."""
    history: list[dict] = []
    covered = 1.0 - float(first.hole_fraction)
    trial = skip_coverage is not None and covered >= skip_coverage
    best, prefix, timings = first, "", dict(first.timings)
    for k in range(max(rounds, 0)):
        t = time.perf_counter()
        st = best.subtemplate
        pairs, points, normals = refit_pairs(best)
        if progress:
            progress(0.5, f"refit {k + 1}: the body to {len(pairs)} SNS pairs")
        params, info = refit_to_pairs(diff_body(st.body), best.params, pairs, points, normals, max_pairs=MAX_PAIRS)
        refit_s = time.perf_counter() - t
        timings[f"round{k + 1}_refit_s"] = refit_s
        entry = {"round": k + 1, "pairs": int(len(pairs)), "pair_cm": info["start_cm"], "moved_cm": info["moved_cm"],
                 "refit_s": round(refit_s, 3)}
        history.append(entry)
        if trial and info["moved_cm"] < min_move_cm:
            why = (f"the first SNS covers {100 * covered:.1f}% of the body surface (>= {100 * skip_coverage:.0f}%) "
                   f"and the refit moves the body {info['moved_cm']:.2f} cm (< {min_move_cm:.2f}): "
                   "the fit already matches the scan")
            history.pop()  # not sampled: said on the round before it, or as the rounds' skip
            if history:
                history[-1]["stopped"] = f"round {k + 1}: {why}"
            else:
                if progress:
                    progress(0.5, f"fit <-> SNS rounds skipped: {why}")
                history.append({"skipped": why, "coverage": round(covered, 4), "moved_cm": info["moved_cm"],
                                "refit_s": entry["refit_s"]})
            break
        candidate = sample(params)
        gain = best.hole_fraction - candidate.hole_fraction
        kept = gain > -0.005
        entry.update(hole_fraction=round(float(candidate.hole_fraction), 4), kept=bool(kept),
                     sns_s=round(candidate.timings["total_s"], 3))
        timings.update({f"round{k + 1}_{key}": v for key, v in candidate.timings.items()})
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


def refit_pairs(sampled) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A pass's ``refit_pairs()`` less those on the body's ``LEFT_OUT_PARTS``."""
    pairs, points, normals = sampled.refit_pairs()
    body = sampled.subtemplate.body
    out = [i for i, name in enumerate(body.part_labels) if name in LEFT_OUT_PARTS]
    keep = ~np.isin(np.asarray(body.vertex_part)[pairs], out)
    return pairs[keep], points[keep], normals[keep]


__all__ = ["alternate", "refit_pairs"]
