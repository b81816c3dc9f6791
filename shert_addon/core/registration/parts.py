"""Parts by evidence: which of hands, feet, face and head keep the scan's samples and which
are taken from the template, decided per part from what SNS found there.

A part keeps the scan (its holes completed like any other) where the scan explains it: a
shoe, a fist, a hat or a hood sampled over most of the part, smoothly. It is taken from the
template (displacement 0, blended into the scan around it) where the scan is missing
(little of the part's area sampled) or noise (the sampled displacement rough from vertex to
vertex, or most of what the rays hit culled). The evidence, per part:

- ``coverage``: share of the part's template area whose vertices hold a kept sample;
- ``noise_mm``: RMS of the sampled displacement minus the mean of its sampled neighbours
  (mm; a smooth surface, even one cm off the template, gives well under 1 mm);
- ``culled``: share of the part's vertices whose ray hit the scan but whose sample was culled;
- ``distance_mm``: median |displacement| of the kept samples (mm, how far the scan lies
  from the template there: informative, not a criterion).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg  # noqa: F401  (sp.linalg)

#: the parts decided one by one, by their body part labels (a body without a label skips it)
DECIDED_PARTS = ("hand.L", "hand.R", "foot.L", "foot.R", "face", "head")
#: setting groups -> part labels (the ``replace`` setting's spelling)
GROUPS = {"face": ("face",), "hands": ("hand.L", "hand.R"), "feet": ("foot.L", "foot.R")}


@dataclass
class PartEvidence:
    """Thresholds of the decision: the scan is kept when ``coverage >= min_coverage`` (feet:
    ``min_foot_coverage``: their soles are never seen by a standing scan, and a shoe the scan
    saw only in part is still closer than the template's bare foot: a crouch's shoes under
    the trouser cuffs, 0.12-0.37 covered, docs/benchmarks.md issue 23 far points; a foot covered
    under ``partial_foot_coverage`` is kept only as smooth as ``partial_foot_noise_mm``: a
    misplaced foot's few samples are rougher, 1.2 mm, and crumple), ``noise_mm <=
    max_noise_mm`` and ``culled <= max_culled`` (1: the culled share only reported)."""

    min_coverage: float = 0.5
    min_foot_coverage: float = 0.1
    partial_foot_coverage: float = 0.4
    partial_foot_noise_mm: float = 1.1
    max_noise_mm: float = 1.5
    max_culled: float = 1.0


def sample_roughness(displacement: np.ndarray, valid: np.ndarray, adjacency: sp.csr_matrix) -> np.ndarray:
    """(N,) |d - mean of the sampled neighbours' d| (metres) at sampled vertices with a sampled
    neighbour; NaN elsewhere."""
    v = np.asarray(valid, np.float64)
    d = np.where(valid, displacement, 0.0).astype(np.float64)
    count = adjacency @ v
    mean = (adjacency @ d) / np.maximum(count, 1.0)
    return np.where(valid & (count > 0), np.abs(d - mean), np.nan)


def part_evidence(displacement: np.ndarray, valid: np.ndarray, hit: np.ndarray | None, vertex_part: np.ndarray,
                  part_labels: list[str], areas: np.ndarray, adjacency: sp.csr_matrix) -> dict[str, dict]:
    """{part label: {"coverage", "noise_mm", "culled", "distance_mm", "vertices"}} for the
    ``DECIDED_PARTS`` the body labels. ``displacement`` (N,) metres, ``valid`` (N,) kept
    samples, ``hit`` (N,) rays that hit the scan before culling (None: taken as ``valid``),
    ``areas`` (N,) vertex areas."""
    rough = sample_roughness(displacement, valid, adjacency)
    hit = valid if hit is None else np.asarray(hit, bool)
    out = {}
    for label in DECIDED_PARTS:
        if label not in part_labels:
            continue
        on = np.asarray(vertex_part) == part_labels.index(label)
        if not on.any():
            continue
        a = areas[on]
        ok = valid[on]
        r = rough[on]
        r = r[np.isfinite(r)]
        hits = int(hit[on].sum())
        out[label] = {
            "coverage": round(float(a[ok].sum() / max(a.sum(), 1e-20)), 4),
            "noise_mm": round(float(np.sqrt(np.mean(r ** 2)) * 1000.0) if r.size else float("nan"), 3),
            "culled": round(float((hit[on] & ~valid[on]).sum() / max(hits, 1)), 4),
            "distance_mm": round(float(np.median(np.abs(displacement[on][ok])) * 1000.0) if ok.any() else float("nan"), 2),
            "vertices": int(on.sum()),
        }
    return out


def decide_parts(evidence: dict[str, dict], forced: tuple[str, ...] = (), auto: bool = True,
                 thresholds: PartEvidence | None = None) -> dict[str, dict]:
    """{part label: evidence + {"source": "scan" | "template", "why": ...}}. ``forced``: part
    labels always taken from the template (an explicit ``replace`` list); with ``auto`` the
    others are decided on the evidence, without it they keep the scan."""
    t = thresholds or PartEvidence()
    out = {}
    for label, e in evidence.items():
        if label in forced:
            source, why = "template", "asked"
        elif not auto:
            source, why = "scan", "asked"
        elif e["coverage"] < (least := t.min_foot_coverage if label.startswith("foot") else t.min_coverage):
            source, why = "template", f"coverage {e['coverage']:.2f} < {least}"
        elif not np.isfinite(e["noise_mm"]) or e["noise_mm"] > (
                most := t.partial_foot_noise_mm if label.startswith("foot") and e["coverage"] < t.partial_foot_coverage
                else t.max_noise_mm):
            source, why = "template", f"noise {e['noise_mm']:.2f} mm > {most}"
        elif e["culled"] > t.max_culled:
            source, why = "template", f"culled {e['culled']:.2f} > {t.max_culled}"
        else:
            source, why = "scan", "sampled over the part"
        out[label] = {**e, "source": source, "why": why}
    return out


def forced_labels(replace: tuple[str, ...]) -> tuple[bool, tuple[str, ...]]:
    """(auto, the part labels always replaced) of a ``replace`` setting: "auto" decides the
    parts not listed on the evidence; the groups listed ("face", "hands", "feet") or labels
    ("hand.L", ...) are always replaced."""
    auto = "auto" in replace
    labels = tuple(p for g in replace if g != "auto" for p in GROUPS.get(g, (g,)))
    return auto, labels


def template_labels(decision: dict[str, dict]) -> tuple[str, ...]:
    """The part labels the decision takes from the template."""
    return tuple(k for k, v in decision.items() if v["source"] == "template")


@dataclass
class PartResample:
    """A second SNS over the parts that keep the scan, with culling fit for a shoe, a fist or a
    hat: their surface lies centimetres off the template's bare foot, curled hand or head, so
    the first SNS culls most of what its rays hit there (``culled`` 0.5-0.9 on the dressed
    family's shoes) as stretched faces and small islands, and the fill leaves the sole and the
    toe box 3-4 cm inside the shoe (the far points at the feet). Here the rays of those parts
    are cast again; faces are culled only by ``t_angle`` and a loose area / edge test (no shard test: the
    shards are repaired after completion, ``completion.repair_shards``), islands from
    ``t_connect`` faces are kept, and a new sample is taken at a hole of the part only where
    it is as smooth as ``max_roughness_mm`` against its sampled neighbours.

    The kept parts of ``smooth_parts`` (the feet: a shoe over the template's toes) are cast
    along their normals smoothed over ``smooth_scale_m`` (``smoothed_normals``) instead, every
    vertex of them, and their first samples (along the template normals) are dropped; the
    registration then places those vertices along the same smoothed normals, and the shard
    repair after completion tests their sampled faces (every corner holds a sample) for folds
    and for stretch beyond ``smooth_stretch`` x the template's (a bare foot's toes and the gaps
    between them stretch over a shoe's toe box by construction: at the default 3 x the repair
    shrank the whole shoe back onto the bare foot, docs/benchmarks.md "Issue 23, fourth pass");
    a face touching a hole keeps the 3 x test, so a filled sole or a shoe cut off at the scan's
    floor is pulled back (``stretch_holes=True`` allows it the stretch too: measured worse)."""

    t_connect: int = 30
    t_area: float = 12.0
    t_edge: float = 12.0
    t_stretch: float | None = None
    max_roughness_mm: float = 1.5
    smooth_parts: tuple[str, ...] = ("foot.L", "foot.R")
    smooth_scale_m: float = 0.03
    smooth_stretch: float = 1000.0
    stretch_holes: bool = False


def resample_kept_parts(run, decision: dict[str, dict], vertex_part: np.ndarray, part_labels: list[str],
                        displacement: np.ndarray, valid: np.ndarray, adjacency: sp.csr_matrix,
                        settings: PartResample | None = None, recast: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray, dict]:
    """(displacement (N,), valid (N,), {part: new samples}) with the holes of the parts the
    decision keeps from the scan sampled again. ``run(cast_mask, overrides) -> (d, valid)``
    casts SNS on the vertices of ``cast_mask`` with the SNS settings changed by ``overrides``
    (a dict). ``displacement`` / ``valid``: the first SNS's. ``recast`` (N,) bool: vertices
    cast along other normals than the first SNS (``kept_smooth_mask``): their first samples are
    dropped and they take the second cast's wherever it is smooth."""
    s = settings or PartResample()
    kept = [k for k, v in decision.items() if v.get("source") == "scan"]
    index = [part_labels.index(k) for k in kept if k in part_labels]
    on = np.isin(vertex_part, index)
    if not on.any():
        return displacement, valid, {}
    overrides = {"t_connect": s.t_connect, "t_area": s.t_area, "t_edge": s.t_edge, "t_stretch": s.t_stretch}
    recast = None if recast is None else np.asarray(recast, bool) & on
    if recast is None or not recast.any():
        recast = None
        d_new, v_new = run(on, overrides)
    else:  # the recast vertices without the star-space culling (their normals are not the star's), the rest with it
        rest = on & ~recast
        d_new, v_new = run(rest, overrides) if rest.any() else (displacement, np.zeros_like(valid))
        d_re, v_re = run(recast, {**overrides, "cull_canonical": False})
        d_new, v_new = np.where(recast, d_re, d_new), np.where(recast, v_re, v_new)
    if recast is not None:
        valid = valid & ~recast
        displacement = np.where(recast, 0.0, displacement).astype(displacement.dtype)
    take = v_new & on & ~valid
    d = np.where(take, d_new, displacement)
    both = valid | take
    rough = sample_roughness(d, both, adjacency)
    take &= ~(rough > s.max_roughness_mm / 1000.0)  # NaN (no sampled neighbour) passes: an island's own
    d = np.where(take, d_new, displacement)
    counts = {k: int((take & (np.asarray(vertex_part) == part_labels.index(k))).sum()) for k in kept}
    return d.astype(displacement.dtype), valid | take, {k: c for k, c in counts.items() if c}


def smoothed_normals(vertices: np.ndarray, normals: np.ndarray, adjacency: sp.csr_matrix, mask: np.ndarray,
                     scale_m: float = 0.02) -> np.ndarray:
    """(N, 3) unit normals: ``normals`` with those of the ``mask`` vertices (N,) bool replaced by a
    screened-Laplace smoothing of them over about ``scale_m`` metres, held to the given normals at
    the vertices around the mask (so the field stays continuous there). A shoe or a hat stands
    centimetres off the template's toes, fingers or ears, whose normals diverge: cast along them,
    neighbouring rays part and the faces between them stretch into shards; along the smoothed
    normals they stay nearly parallel at the scale of the part."""
    mask = np.asarray(mask, bool)
    out = np.asarray(normals, np.float64).copy()
    if not mask.any():
        return out.astype(normals.dtype)
    a = sp.csr_matrix(adjacency, dtype=np.float64)
    inside = np.flatnonzero(mask)
    rows, cols = a[inside].nonzero()
    edge = float(np.median(np.linalg.norm(vertices[inside[rows]] - vertices[cols], axis=1)))
    lam = (scale_m / max(edge, 1e-6)) ** 2
    a_uu = a[inside][:, inside]
    degree = np.asarray(a[inside].sum(axis=1)).ravel()
    system = sp.identity(len(inside), format="csc") + lam * (sp.diags(degree) - a_uu).tocsc()
    boundary = a[inside][:, ~mask] @ out[~mask]  # (U, 3) sum of the neighbours' normals outside
    rhs = out[inside] + lam * boundary
    solve = sp.linalg.factorized(system)
    smooth = np.stack([solve(rhs[:, k]) for k in range(3)], axis=1)
    out[inside] = smooth / np.maximum(np.linalg.norm(smooth, axis=1, keepdims=True), 1e-12)
    return out.astype(normals.dtype)


def kept_smooth_mask(decision: dict[str, dict], vertex_part: np.ndarray, part_labels: list[str],
                     settings: PartResample | None = None) -> np.ndarray:
    """(N,) bool vertices of the kept parts cast along smoothed normals (``PartResample.smooth_parts``)."""
    s = settings or PartResample()
    index = [part_labels.index(k) for k in s.smooth_parts
             if k in part_labels and decision.get(k, {}).get("source") == "scan"]
    return np.isin(vertex_part, index)


def stretch_allowance(longest_sq: np.ndarray, faces: np.ndarray, mask: np.ndarray | None, scale: float,
                      every: bool = False) -> np.ndarray:
    """(M,) the template faces' squared longest edges ``longest_sq``, times ``scale**2`` on the
    faces (M, 3) with a corner (``every``: all corners) in ``mask`` (N,) bool: what ``repair_shards`` tests a kept shoe's
    faces against (``scale``: ``PartResample.smooth_stretch`` / the repair's own stretch)."""
    if mask is None or not np.any(mask):
        return longest_sq
    corners = np.asarray(mask, bool)[np.asarray(faces)]
    m = corners.all(axis=1) if every else corners.any(axis=1)
    return np.where(m, longest_sq * np.float32(scale ** 2), longest_sq).astype(longest_sq.dtype)


def redecide_recast(decision: dict[str, dict], displacement: np.ndarray, valid: np.ndarray, vertex_part: np.ndarray,
                    part_labels: list[str], areas: np.ndarray, adjacency: sp.csr_matrix,
                    settings: PartResample | None = None, thresholds: PartEvidence | None = None) -> np.ndarray:
    """The parts of ``smooth_parts`` kept from the scan, decided again (``decide_parts``) on the
    samples their cast along smoothed normals left them (``displacement`` / ``valid`` (N,)): a
    foot the first SNS saw as a shoe but whose recast is sparse or rough goes to the template
    after all. Updates ``decision`` in place (``recast``: the new evidence; ``source`` / ``why``);
    returns (N,) bool the vertices of the parts it sent to the template."""
    s = settings or PartResample()
    names = [k for k in s.smooth_parts if decision.get(k, {}).get("source") == "scan"]
    evidence = part_evidence(displacement, valid, None, vertex_part, part_labels, areas, adjacency)
    again = decide_parts({k: evidence[k] for k in names if k in evidence}, thresholds=thresholds)
    out = np.zeros(len(valid), bool)
    for k, e in again.items():
        decision[k]["recast"] = {x: e[x] for x in ("coverage", "noise_mm", "distance_mm")}
        if e["source"] == "template":
            decision[k].update(source="template", why=f"after the recast: {e['why']}")
            out |= np.asarray(vertex_part) == part_labels.index(k)
    return out
