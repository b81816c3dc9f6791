"""Fit quality: a score, warnings for likely failures, FitError for non-people.

Both directions are measured: scan -> body (scan far from the body: loose clothing,
props, a second person) and body -> scan (a body part far from the scan: a limb fitted in
the air). Only input that is not one person is refused: a scan whose far part the body
explains nowhere (the body is not covered by the scan either) or that is mostly far."""
from __future__ import annotations

import numpy as np

from ..body.limbs import vertex_limbs
from ..metrics.measures import ClosestPointIndex
from .initialise import FitError

FAR_M = 0.08  # a scan point this far from the fitted body is unexplained
POOR_SCORE_CM = 2.0
REFUSE_SCORE_CM = 5.0
COVERED_M = 0.06  # a body vertex with scan this close is covered by the scan
LIMB_AWAY_M = 0.07  # a limb whose median body -> scan distance exceeds this lies away from the scan
MIN_COVERAGE = 0.55  # below: the body is not where the scan is (not a person, or not this one)
CONTACT_M = 0.015  # a hand / forearm vertex this close to another part of the body touches it
def assess(body, params, scan, best, contenders) -> tuple[float, list[str], dict]:
    """(score (cm), warnings, details) of a fitted body against the prepared scan.

    score = mean of min(d, 10 cm) over scan samples (exact point-to-mesh, cm)
            + 10 * the fraction of samples farther than 8 cm.
    """
    posed = body.pose(params.shape, params.pose).vertices
    d, _, face = ClosestPointIndex(posed, body.faces).query(scan.points)
    far = float(np.mean(d > FAR_M))
    robust = float(np.mean(np.minimum(d, 0.10)) * 100.0)
    score = robust + 10.0 * far
    warnings: list[str] = []
    details = {"robust_cm": robust, "far_fraction": far, "median_cm": float(np.median(d) * 100.0)}
    # body -> scan: which of the body the scan covers (only where a partial scan has data)
    near, _ = scan.point_tree.query(posed, k=1)
    seen = posed[:, 2] >= scan.points[:, 2].min() - 0.02 if scan.partial else np.ones(len(posed), bool)
    coverage = float(np.mean(near[seen] < COVERED_M)) if seen.any() else 0.0
    details["body_coverage"] = coverage
    if far > 0.6 or ((score > REFUSE_SCORE_CM or far > 0.3) and coverage < MIN_COVERAGE):
        raise FitError(f"the scan does not look like one person: the best body fit leaves {100 * far:.0f}% "
                       f"of it unexplained (mean distance {robust:.1f} cm) and only {100 * coverage:.0f}% of the "
                       "body near the scan")
    loose = far > 0.3 or score > REFUSE_SCORE_CM
    if loose:
        warnings.append(f"{100 * far:.0f}% of the scan is far from the body, but the body is covered: loose "
                        "clothing, a hood or a skirt? registered with the template under the garment")
    limb, limb_names = vertex_limbs(body.bone_names, body.skin_indices, body.skin_weights)
    away = {}
    for k, name in enumerate(limb_names):
        if scan.garment is not None and ("thigh" in name or "shin" in name):
            continue  # under a skirt: not seen by the scan, fitted from the hips and lower legs
        sel = (limb == k) & seen
        if sel.sum() >= 30:
            away[name] = float(np.median(near[sel]))
    details["limb_away_cm"] = {k: round(100 * v, 2) for k, v in away.items()}
    off = [f"{k} ({100 * v:.0f} cm)" for k, v in away.items() if v > LIMB_AWAY_M]
    if off:
        warnings.append(f"body part away from the scan: {', '.join(off)}: the fitted pose is likely wrong there "
                        "(or that part is inside loose clothing); check it, or pin it with landmarks")
    contacts = self_contacts(posed, limb, limb_names)
    details["self_contact"] = contacts
    if contacts:
        said = ", ".join(f"the {a} touches the {b}" for a, b in contacts.items())
        warnings.append(f"self-contact: {said}: fitted as seen, but the registration cannot sample touching "
                        "surfaces apart (the template fills them in); check the result there")
    if score > POOR_SCORE_CM:
        warnings.append(f"fit quality poor (score {score:.2f}): check facing / limbs")
    if far > 0.08 and not loose:
        warnings.append(f"{100 * far:.0f}% of the scan is far from the body (loose clothing, props or a second person?)")
    # per-part residual: scan points labelled by the part of the nearest body face's first vertex
    part = body.vertex_part[body.faces[face, 0]]
    per_part = {}
    for k, label in enumerate(body.part_labels):
        sel = part == k
        if sel.sum() >= 30:
            per_part[label] = float(np.mean(np.minimum(d[sel], 0.10)) * 100.0)
    details["part_cm"] = per_part
    bad = [p for p, v in per_part.items() if v > 3.0]
    if bad:
        warnings.append(f"poor fit at {', '.join(bad)}: check limbs")
    # coverage: body vertices with scan nearby, per part (missing legs -> partial scan)
    covered = near < 0.04
    cover = {label: float(covered[body.vertex_part == k].mean()) for k, label in enumerate(body.part_labels)
             if (body.vertex_part == k).any()}
    details["coverage"] = cover
    feet = [v for p, v in cover.items() if p.startswith("foot")]
    if not scan.partial and feet and max(feet) < 0.2:
        thighs = _thigh_vertices(body, params.shape)
        thigh_cover = float(covered[thighs].mean()) if thighs.any() else 1.0
        details["coverage"]["thighs"] = thigh_cover
        missing = "the legs are" if thigh_cover < 0.2 else "the feet / lower legs are"
        warnings.append(f"partial scan: {missing} missing")
    # facing ambiguity: a clearly different facing nearly as good after the coarse stage
    ref = contenders[0]  # the coarse state the fine fit started from
    alt = [c for c in contenders[1:] if _angle_between(c.rotation(), ref.rotation()) > 60]
    details["facing_margin"] = (min(c.energy for c in alt) / max(ref.energy, 1e-9)) if alt else None
    if alt and details["facing_margin"] < 1.15:
        warnings.append("facing ambiguous: another facing fits almost as well; check the result or pass facing")
    return score, warnings, details


def self_contacts(posed: np.ndarray, limb: np.ndarray, limb_names: list[str]) -> dict[str, str]:
    """Hands and forearms that touch another part of the fitted body (V, 3): {"left hand":
    "torso", ...} for those with 20 or more vertices within ``CONTACT_M`` of a vertex of a
    part other than their own arm (hands on the belly, arms crossed, a hand on the head)."""
    from scipy.spatial import cKDTree

    out = {}
    for k, name in enumerate(limb_names):
        if not name.endswith(("hand", "forearm")):
            continue
        side = name.split()[0]
        own_arm = np.isin(limb, [i for i, n in enumerate(limb_names)
                                 if n.startswith(side) and ("arm" in n or n.endswith("hand"))])
        others = np.flatnonzero(~own_arm)
        mine = np.flatnonzero(limb == k)
        if len(mine) < 20 or not len(others):
            continue
        d, j = cKDTree(posed[others]).query(posed[mine], k=1, distance_upper_bound=CONTACT_M)
        touching = np.isfinite(d)
        if touching.sum() >= 20:
            hit = limb[others[j[touching]]]
            part = np.bincount(hit + 1, minlength=len(limb_names) + 1).argmax() - 1
            out[name] = "torso" if part < 0 else limb_names[part]
    return out


def _thigh_vertices(body, shape) -> np.ndarray:
    """(N,) bool: the upper half (rest height) of the legs: vertices skinned mostly to a bone
    in a hip bone's subtree, feet excluded."""
    parents = np.asarray(body.parents)
    in_leg = np.zeros(body.n_bones, bool)
    in_leg[[body.bone_index(b) for b in body.hip_bones]] = True
    for _ in range(body.n_bones):  # propagate down the tree (J ~ 100 bones)
        grown = in_leg | (parents >= 0) & in_leg[np.maximum(parents, 0)]
        if (grown == in_leg).all():
            break
        in_leg = grown
    dominant = body.skin_indices[np.arange(body.n_vertices), np.argmax(body.skin_weights, axis=1)]
    feet = np.isin(body.vertex_part, [k for k, label in enumerate(body.part_labels) if label.startswith("foot")])
    leg = in_leg[dominant] & ~feet
    if not leg.any():
        return leg
    z = body.rest_vertices(shape)[:, 2]
    return leg & (z > np.median(z[leg]))


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Degrees between the bodies' forward directions (rotations (3, 3) of -Y) about up."""
    fa, fb = a @ np.array([0.0, -1.0, 0.0]), b @ np.array([0.0, -1.0, 0.0])
    fa[2] = fb[2] = 0.0
    c = float(fa @ fb / max(np.linalg.norm(fa) * np.linalg.norm(fb), 1e-9))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
