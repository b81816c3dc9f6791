"""The figures real captures are judged by (issue 23's target table), for ``fit_bench``:
scan -> result (mean and median over scan samples), result -> scan, the share of the scan
more than 3 cm from the result, the fitted body -> scan mean distance, and wrong limbs
(a limb whose end joint lies more than ``WRONG_LIMB_CM`` from the truth).

Distances are exact point-to-triangle distances from area-uniform samples (20,000 per
direction, seed 0: the same scan samples as ``p2s_cm``), in cm; meshes in metres.
"""
from __future__ import annotations

import numpy as np

from ..core.metrics.measures import ClosestPointIndex, sample_surface

N_POINTS = 20_000
FAR_CM = 3.0
WRONG_LIMB_CM = 10.0
LIMB_END = {"upper arm": "elbow", "forearm": "wrist", "thigh": "knee", "shin": "ankle"}
TARGETS = {  # summary key -> (target, "<" or "=")
    "scan_to_result_median_cm": (0.35, "<"), "result_to_scan_median_cm": (0.45, "<"),
    "far_worst": (0.03, "<"), "body_to_scan_median_cm": (1.2, "<"), "refused": (0, "="), "wrong_limbs": (0, "="),
}  # medians over subjects of the per-subject mean distances; far_worst: the worst subject's share


def directed_cm(src_vertices, src_faces, dst: ClosestPointIndex, n_points: int = N_POINTS, seed: int = 0) -> np.ndarray:
    """(n_points,) distances (cm) from area-uniform samples of the source mesh to ``dst``."""
    points, _ = sample_surface(src_vertices, src_faces, n_points, seed)
    return dst.query(points)[0] * 100.0


def registration_distances(scan_vertices, scan_faces, result_vertices, result_faces,
                           scan_index: ClosestPointIndex | None = None, face_region: np.ndarray | None = None,
                           region_names: list[str] | None = None) -> dict:
    """scan -> result mean and median (``_p50``) (cm), the scan's share farther than
    ``FAR_CM``, and result -> scan mean and median (cm). With ``face_region`` (M,) int (an
    index into ``region_names`` per result face) also ``far_by_part``: {region: share of the
    scan's samples farther than ``FAR_CM`` whose closest result point lies on that region}
    (the shares sum to ``far_fraction``)."""
    scan_index = scan_index if scan_index is not None else ClosestPointIndex(scan_vertices, scan_faces)
    points, _ = sample_surface(scan_vertices, scan_faces, N_POINTS, 0)
    d, _, face = ClosestPointIndex(result_vertices, result_faces).query(points)
    s2r = d * 100.0
    r2s = directed_cm(result_vertices, result_faces, scan_index, seed=1)
    out = {"scan_to_result_cm": float(s2r.mean()), "scan_to_result_p50_cm": float(np.median(s2r)),
           "far_fraction": float((s2r > FAR_CM).mean()),
           "result_to_scan_cm": float(r2s.mean()), "result_to_scan_p50_cm": float(np.median(r2s))}
    if face_region is not None:
        far = s2r > FAR_CM
        counts = np.bincount(np.asarray(face_region)[face[far]], minlength=len(region_names))
        out["far_by_part"] = {n: round(float(c) / len(s2r), 5) for n, c in zip(region_names, counts) if c}
    return out


#: the regions ``far_by_part`` reports: the decided parts, then the rest of the body by limb
FAR_REGIONS = ("hand.L", "hand.R", "foot.L", "foot.R", "face", "head", "arms", "legs", "torso")


def face_regions(subtemplate) -> np.ndarray:
    """(M,) index into ``FAR_REGIONS`` per face of ``subtemplate`` (its first corner's part;
    the "body" part split into arms, legs and torso by the corner's most weighted bone)."""
    from ..core.body.limbs import vertex_limbs

    st = subtemplate
    labels = np.asarray(st.body.part_labels)[np.asarray(st.vertex_part)]
    limbs, names = vertex_limbs(st.body.bone_names, st.skin_indices, st.skin_weights)
    limb_word = np.array([("arms" if "arm" in n else "legs" if ("thigh" in n or "shin" in n) else "torso")
                          for n in names] + ["torso"])
    region = np.where(labels == "body", limb_word[limbs], labels)  # limbs -1 (torso) -> the appended "torso"
    names, inverse = np.unique(region, return_inverse=True)
    index = np.array([FAR_REGIONS.index(n) if n in FAR_REGIONS else FAR_REGIONS.index("torso") for n in names])
    return index[inverse][np.asarray(st.faces)[:, 0]]


def result_figures(scan_vertices, scan_faces, result, scan_index: ClosestPointIndex | None = None) -> dict:
    """``registration_distances`` of a ``RegistrationResult`` and the figures of issue 23 items
    2, 4, 5: hole fraction, the parts taken from the template (``template_parts``), the
    share of vertices the follow step put on the scan, and the artefact figure
    (``core.metrics.artefacts``: result roughness / the scan's, median and 90th percentile,
    overall and on the seam band)."""
    from ..core.metrics.artefacts import artefact_figure, seam_band

    st = result.subtemplate
    out = registration_distances(scan_vertices, scan_faces, result.posed_vertices, st.faces, scan_index,
                                 face_regions(st), list(FAR_REGIONS))
    art = artefact_figure(result.posed_vertices, st.faces, scan_vertices, scan_faces,
                          seam=seam_band(result.completed_mask, st.adjacency))
    out.update(hole_fraction=float(result.hole_fraction),
               template_parts=[k for k, v in result.parts.items() if v.get("source") == "template"],
               parts={k: f"{v['source']} c{v['coverage']:.2f} n{v['noise_mm']:.2f} x{v['culled']:.2f}"
                      for k, v in result.parts.items()},
               follow=dict(result.follow),
               **{f"artefact_{k}": v for k, v in art.items()})
    if getattr(result, "garment_mesh", None) is not None:  # the result and the kept skirt together
        g = result.garment_mesh
        both = (np.concatenate([result.posed_vertices, g.vertices]),
                np.concatenate([st.faces, g.faces + len(result.posed_vertices)]))
        out.update({k + "_with_garment": v for k, v in
                    registration_distances(scan_vertices, scan_faces, *both, scan_index).items()},
                   garment_faces=int(len(g.faces)))
    return out


def body_to_scan_cm(body, params, scan_index: ClosestPointIndex) -> float:
    """Mean distance (cm) from the body posed by ``params`` (its own mesh) to the scan."""
    posed = body.pose(params.shape, params.pose).vertices
    return float(directed_cm(posed, body.faces, scan_index, seed=2).mean())


def wrong_limbs(joint_names: list[str], estimated: np.ndarray, true: np.ndarray) -> list[str]:
    """Limbs ("left forearm", ...) whose end joint (named as in ``fitting.priors.joint_bones``:
    "wrist.L", ...) lies more than ``WRONG_LIMB_CM`` from the truth; joints (K, 3) in metres."""
    err = dict(zip(joint_names, np.linalg.norm(estimated - true, axis=1) * 100.0))
    out = []
    for side, suffix in (("left", ".L"), ("right", ".R")):
        for limb, joint in LIMB_END.items():
            if err.get(joint + suffix, 0.0) > WRONG_LIMB_CM:
                out.append(f"{side} {limb}")
    return out


def summarise_capture(rows: list[dict]) -> dict:
    """The target table over subjects: ``<figure>_median_cm`` is the median over subjects of a
    per-subject figure (``_p50``: the per-subject median over samples); the worst far share
    and how many subjects are over 3 %; refusals (fit or registration); wrong limbs. A subject
    whose skirt was kept as a garment mesh counts with it (``*_with_garment``: what the user gets)."""
    reg = [{**r, **{k[:-len("_with_garment")]: v for k, v in r.items() if k.endswith("_with_garment")}}
           for r in rows if "far_fraction" in r]
    out = {"subjects": len(rows), "refused": sum(("error" in r) or ("register_error" in r) for r in rows),
           "wrong_limbs": sum(len(r.get("wrong_limbs", [])) for r in rows),
           "wrong_limbs_fit": sum(len(r.get("wrong_limbs_fit", [])) for r in rows),
           "subjects_with_wrong_limbs": sum(bool(r.get("wrong_limbs")) for r in rows)}
    if reg:
        for key in ("scan_to_result", "scan_to_result_p50", "result_to_scan", "result_to_scan_p50", "body_to_scan",
                    "body_to_scan_after_refit"):
            if all(f"{key}_cm" in r for r in reg):
                out[f"{key}_median_cm"] = float(np.median([r[f"{key}_cm"] for r in reg]))
        for key in ("hole_fraction", "artefact_ratio_p50", "artefact_ratio_p90", "artefact_seam_ratio_p50",
                    "artefact_seam_ratio_p90"):
            values = [r[key] for r in reg if key in r]
            if values:
                out[f"{key}_median"] = float(np.median(values))
        far = [r["far_fraction"] for r in reg]
        out.update(far_median=float(np.median(far)), far_worst=float(max(far)),
                   subjects_over_3pct=sum(f > FAR_CM / 100.0 for f in far))
    return out


def print_targets(summary: dict) -> None:
    """The issue's target table, measured against target."""
    print("\nfigure                                  measured   target")
    for key, (target, op) in TARGETS.items():
        value = summary.get(key)
        shown = "-" if value is None else f"{100 * value:.1f} %" if key == "far_worst" else (
            f"{value:.3f}" if isinstance(value, float) else str(value))
        goal = f"< {100 * target:.0f} % every subject" if key == "far_worst" else f"{op} {target}"
        print(f"{key:<38} {shown:>10}   {goal}")
