"""Benchmark of automatic body fitting (and registration) on synthetic subjects (held-out
seeds >= 1000).

    python -m shert_addon.devkit.fit_bench --n 20 --seed 1000 [--smplx N] [--json FILE]
    python -m shert_addon.devkit.fit_bench --family realistic --n 20 --seed 2000 --register
    python -m shert_addon.devkit.fit_bench --family dressed --split heldout --n 10 --register --smplx 0

Family ``tight`` (``subjects.make_subject``: random shape, random pose, tight clothing,
holes, noise; bare-skin heads and hands), ``realistic`` (``realistic.make_realistic_subject``:
fists, hair, baggy sleeves / trousers, hoods, skirts, 10k-300k triangles, more noise, cut
holes) or ``dressed`` (``dressed.make_dressed_subject``: MakeHuman's CC0 suits, shoes, hats
and hair in capture poses, 10k-1M triangles; ``--split dev|heldout`` picks the seeds and the
garments, ``--seed`` defaults to the split's first seed). Each scan is moved by a random rotation about up (any angle), a small tilt
(<= 6 deg), a random translation (<= 1 m), a random unit (m / cm / mm) and, one time in
four, a Y-up export. The fit sees only that raw scan. Reported per subject: joint error
(cm; bone heads of the body joints in ``fitting.priors.joint_bones``: pelvis, spine,
chest, neck, head, hips, knees, ankles, shoulders, elbows, wrists), compared in the raw
scan frame; P2S scan -> fitted body (cm, before SNS); seconds; the fit's warnings;
whether units / up were detected correctly. With ``--register``: the registration on the
fitted body too, its scan -> result distance (cm), distortion (share of shard faces),
hole fraction and the fit + register time, and the real-capture figures of
``capture_figures`` (scan -> result median, result -> scan, the share of the scan more than
3 cm from the result, fitted body -> scan, wrong limbs) with their target table;
``--pictures DIR`` draws each result (``core.preview``: scan, result, distance; front, back).
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from ..core.body.base import BodyModel
from ..core.metrics.measures import p2s_cm
from ..core.inputs.scan_checks import UNIT_SCALES, Y_UP_TO_Z_UP
from .subjects import make_subject, random_params

JOINT_TARGET_CM, WORST_TARGET_CM, P2S_TARGET_CM, TIME_TARGET_S = 3.0, 8.0, 1.5, 30.0


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    from ..core.body.lbs import rotvec_to_matrix

    a = np.asarray(axis, float)
    return rotvec_to_matrix(a / np.linalg.norm(a) * np.radians(deg))


def raw_transform(seed: int) -> dict:
    """A random export transform: raw = (M @ p + t) / unit_scale, M = [C^T] tilt Rz."""
    rng = np.random.default_rng(seed + 77_777)
    rz = _rot([0, 0, 1], rng.uniform(-180, 180))
    tilt_axis = np.r_[rng.normal(size=2), 0.0]
    tilt = _rot(tilt_axis, rng.uniform(0, 6))
    m = tilt @ rz
    y_up = bool(rng.random() < 0.25)
    if y_up:
        m = Y_UP_TO_Z_UP.T @ m
    unit = str(rng.choice(list(UNIT_SCALES)))
    return {"m": m, "t": rng.uniform(-1, 1, 3), "unit": unit, "scale": UNIT_SCALES[unit], "y_up": y_up}


def to_raw(points: np.ndarray, tf: dict) -> np.ndarray:
    return (points @ tf["m"].T + tf["t"]) / tf["scale"]


def run_subject(body: BodyModel, seed: int, scan_triangles: int = 100_000, pose_scale: float = 1.0,
                family: str = "tight", register: bool = False, refit: int = 2, picture: Path | None = None) -> dict:
    """Make, transform and fit (and with ``register``, register) one subject; returns its row.
    ``picture``: a PNG of the registration (with ``register``)."""
    from ..core.fitting import FitError, fit_body
    from ..core.fitting.priors import joint_bones, joint_indices
    from .capture_figures import wrong_limbs

    if family == "realistic":
        from .realistic import make_realistic_subject

        subject = make_realistic_subject(body, seed)
        params = subject.params
    elif family == "dressed":
        from .dressed import make_dressed_subject

        subject = make_dressed_subject(body, seed)
        params = subject.params
    else:
        params = random_params(body, seed, pose_scale=pose_scale)
        subject = make_subject(body, seed, scan_triangles=scan_triangles, params=params)
    tf = raw_transform(seed)
    raw = to_raw(subject.scan.vertices, tf)
    row = {"seed": seed, "unit": tf["unit"], "y_up": tf["y_up"], "tags": list(getattr(subject, "tags", [])),
           "scan_faces": int(len(subject.scan.faces))}
    if family == "dressed":
        row["outfit"] = subject.outfit
    t = time.perf_counter()
    try:
        res = fit_body(raw, subject.scan.faces, body, seed=seed)
    except FitError as exc:
        row.update(error=str(exc), seconds=time.perf_counter() - t, flagged=True)
        return row
    row["seconds"] = time.perf_counter() - t
    ji = joint_indices(body)
    gt_j = to_raw(body.pose(params.shape, params.pose).joints[ji], tf)
    fit = body.pose(res.params.shape, res.params.pose)
    fit_j = res.frame.invert(fit.joints[ji])
    err = np.linalg.norm(fit_j - gt_j, axis=1) * tf["scale"] * 100.0
    scan_n = res.frame.apply(raw)
    true_v = to_raw(body.pose(params.shape, params.pose).vertices, tf)
    row["head_angle_deg"] = head_angle_deg(body, res.frame.apply(true_v), fit.vertices)
    row.update(joint_mean_cm=float(err.mean()), joint_max_cm=float(err.max()),
               joint_worst=list(joint_bones(body))[int(np.argmax(err))],
               p2s_cm=p2s_cm(scan_n, subject.scan.faces, fit.vertices, body.faces, n_points=20_000),
               score=res.score, warnings=res.warnings, units_ok=res.frame.units == tf["unit"],
               up_ok=(res.frame.up == "Y") == tf["y_up"], start=res.details.get("start"),
               flagged=any(("poor" in w or "ambiguous" in w or "far from" in w) for w in res.warnings),
               timings={k: round(v, 2) for k, v in res.timings.items()},
               wrong_limbs_fit=wrong_limbs(list(joint_bones(body)), fit_j * tf["scale"], gt_j * tf["scale"]))
    if register:
        row.update(register_figures(body, scan_n, subject.scan.faces, res.params, refit, res.frame.apply(gt_j),
                                    picture, band=res.details.get("garment")))
        row["fit_register_s"] = row["seconds"] + row.get("register_s", 0.0)
    return row


def head_angle_deg(body: BodyModel, true_vertices: np.ndarray, fitted_vertices: np.ndarray) -> float:
    """Head orientation error (degrees) between two posed bodies (V, 3) in one frame: the
    larger angle between their ear-to-ear axes and their ears-to-nose directions."""
    from ..core.fitting.priors import face_vertices

    f = face_vertices(body)
    if len(f) < 3:
        return float("nan")

    def axes(v):
        ears = v[f["ear.L"]] - v[f["ear.R"]]
        fwd = v[f["nose"]] - 0.5 * (v[f["ear.L"]] + v[f["ear.R"]])
        return [a / np.linalg.norm(a) for a in (ears, fwd)]

    return float(max(np.degrees(np.arccos(np.clip(a @ b, -1, 1)))
                     for a, b in zip(axes(true_vertices), axes(fitted_vertices))))


def register_figures(body: BodyModel, scan_vertices: np.ndarray, scan_faces: np.ndarray, params,
                     refit: int = 2, true_joints: np.ndarray | None = None, picture: Path | None = None,
                     band="detect") -> dict:
    """Register a scan (metres, Z up) on fitted ``params`` without and with ``refit`` fit <-> SNS
    rounds (the plain figures get the suffix ``_no_refit``):
    scan -> result distance (cm, the figure real captures are judged by), distortion, hole
    fraction, seconds (no texture); with ``true_joints`` (K, 3) (same frame, the bench's
    joints) the mean joint error after the rounds (cm) and the wrong limbs. After the rounds
    also ``capture_figures.result_figures`` (distances, holes, parts, artefacts) and the fitted
    body -> scan distance (before and after the rounds); ``picture``: the registration drawn
    there (PNG); ``band``: the fit's detected skirt (``garments.SkirtBand`` or None; "detect":
    looked for here). With a skirt kept as a garment mesh, the distances are also measured to
    the result and the garment together (``*_with_garment``), and ``garment_faces`` says its size."""
    from ..core.metrics import preview
    from ..core.metrics.picture import write_png
    from ..core.fitting.priors import joint_bones, joint_indices
    from ..core.registration.pipeline import RegistrationSettings
    from ..core.metrics.measures import ClosestPointIndex, distortion_fraction
    from .capture_figures import body_to_scan_cm, result_figures, wrong_limbs
    from ..core.inputs.scan import ScanData
    from ..services.bodies import get_subtemplate
    from ..services.registration import register_scan

    st = get_subtemplate(body)
    scan = ScanData(scan_vertices, scan_faces)
    out = {}
    for rounds in sorted({0, refit}):  # without the rounds first: the same fit, side by side
        t = time.perf_counter()
        try:
            r = register_scan(scan, st, params, RegistrationSettings(refit_rounds=rounds), texture_resolution=None,
                              band=band).result
        except ValueError as exc:
            return {"register_error": str(exc), "register_s": time.perf_counter() - t}
        seconds = time.perf_counter() - t
        tag = "" if rounds == refit else "_no_refit"
        if true_joints is not None:
            joints = body.pose(r.params.shape, r.params.pose).joints[joint_indices(body)]
            out["joint_after_refit_cm" + tag] = float(np.linalg.norm(joints - true_joints, axis=1).mean() * 100.0)
            if not tag:
                out["wrong_limbs"] = wrong_limbs(list(joint_bones(body)), joints, true_joints)
        out.update({"register_s" + tag: seconds, "hole_fraction" + tag: float(r.hole_fraction),
                    "distortion" + tag: distortion_fraction(r.template_posed, r.posed_vertices, st.faces,
                                                            st.face_edges)})
        if tag:  # after the rounds: in registration_distances below (the same samples)
            out["scan_to_result_cm" + tag] = p2s_cm(scan_vertices, scan_faces, r.posed_vertices, st.faces,
                                                    n_points=20_000)
    out["refit_rounds"] = sum(bool(x.get("kept")) for x in r.refit)
    out["refit"] = r.refit  # the rounds (pairs, pair distance, coverage, kept) or why they were skipped
    scan_index = ClosestPointIndex(scan_vertices, scan_faces)
    out.update(result_figures(scan_vertices, scan_faces, r, scan_index))  # with the kept skirt too
    out.update(body_to_scan_cm=body_to_scan_cm(body, params, scan_index),
               body_to_scan_after_refit_cm=body_to_scan_cm(body, r.params, scan_index))
    if picture is not None:
        tag = "_with_garment" if r.garment_mesh is not None else ""
        figures = {"p2s_cm": out["scan_to_result_cm" + tag], "p2s_over_3cm_fraction": out["far_fraction" + tag],
                   "p2s_result_to_gt_cm": out["result_to_scan_cm" + tag]}
        write_png(picture, preview.result_picture(scan_vertices, scan_faces, r, figures))
    return out


def summarise(rows: list[dict]) -> dict:
    ok = [r for r in rows if "joint_mean_cm" in r]
    je = np.array([r["joint_mean_cm"] for r in ok]) if ok else np.zeros(0)
    fails = [r for r in ok if r["joint_mean_cm"] > WORST_TARGET_CM]
    out = {"n": len(rows), "fitted": len(ok), "refused": len(rows) - len(ok)}
    if ok:
        out.update(joint_median_cm=float(np.median(je)), joint_worst_cm=float(je.max()),
                   joint_max_single_cm=float(max(r["joint_max_cm"] for r in ok)),
                   p2s_median_cm=float(np.median([r["p2s_cm"] for r in ok])),
                   head_angle_median_deg=float(np.nanmedian([r.get("head_angle_deg", np.nan) for r in ok])),
                   head_angle_worst_deg=float(np.nanmax([r.get("head_angle_deg", np.nan) for r in ok])),
                   seconds_median=float(np.median([r["seconds"] for r in ok])),
                   seconds_max=float(max(r["seconds"] for r in ok)),
                   units_ok=sum(r["units_ok"] for r in ok), up_ok=sum(r["up_ok"] for r in ok),
                   failures=len(fails), failures_flagged=sum(r["flagged"] for r in fails),
                   false_flags=sum(r["flagged"] for r in ok if r["joint_mean_cm"] <= WORST_TARGET_CM))
    reg = [r for r in ok if "scan_to_result_cm" in r]
    if reg:
        if "joint_after_refit_cm" in reg[0]:
            after = np.array([r["joint_after_refit_cm"] for r in reg])
            out.update(joint_after_refit_median_cm=float(np.median(after)), joint_after_refit_worst_cm=float(after.max()))
        if "scan_to_result_cm_no_refit" in reg[0]:
            out.update(scan_to_result_no_refit_median_cm=float(np.median([r["scan_to_result_cm_no_refit"] for r in reg])),
                       distortion_no_refit_median=float(np.median([r["distortion_no_refit"] for r in reg])),
                       hole_no_refit_median=float(np.median([r["hole_fraction_no_refit"] for r in reg])),
                       hole_median=float(np.median([r["hole_fraction"] for r in reg])))
        out.update(scan_to_result_median_cm=float(np.median([r["scan_to_result_cm"] for r in reg])),
                   scan_to_result_worst_cm=float(max(r["scan_to_result_cm"] for r in reg)),
                   distortion_median=float(np.median([r["distortion"] for r in reg])),
                   distortion_worst=float(max(r["distortion"] for r in reg)),
                   fit_register_median_s=float(np.median([r["fit_register_s"] for r in reg])),
                   fit_register_max_s=float(max(r["fit_register_s"] for r in reg)),
                   register_refused=sum("register_error" in r for r in ok))
    return out


def print_table(name: str, rows: list[dict], summary: dict) -> None:
    print(f"\n== {name} ==")
    print(f"{'seed':>6} {'unit':>4} {'Yup':>3} {'joint':>6} {'jmax':>6} {'p2s':>5} {'score':>5} {'sec':>5} "
          f"{'s2r':>5} {'dist%':>5} {'j-ref':>5} {'far%':>5} {'r2s':>5} {'b2s':>5} {'head':>5} {'tags':<24} warnings")
    for r in rows:
        tags = ",".join(r.get("tags", []))
        if "error" in r:
            print(f"{r['seed']:>6} {r['unit']:>4} {int(r['y_up']):>3}  REFUSED ({tags}): {r['error']}")
            continue
        reg = (f"{r['scan_to_result_cm']:5.2f} {100 * r['distortion']:5.2f} {r.get('joint_after_refit_cm', 0):5.2f} "
               f"{100 * r['far_fraction']:5.1f} {r['result_to_scan_cm']:5.2f} {r['body_to_scan_cm']:5.2f}"
               if "far_fraction" in r else " ".join(f"{'-':>5}" for _ in range(6)))
        print(f"{r['seed']:>6} {r['unit']:>4} {int(r['y_up']):>3} {r['joint_mean_cm']:6.2f} {r['joint_max_cm']:6.2f} "
              f"{r['p2s_cm']:5.2f} {r['score']:5.2f} {r['seconds']:5.1f} {reg} {r.get('head_angle_deg', 0):5.1f} "
              f"{tags:<24} {'; '.join(r['warnings'])}")
    print("summary:", json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in summary.items()}))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=None,
                    help="first seed (default 1000; dressed: the split's first seed)")
    ap.add_argument("--smplx", type=int, default=5, help="subjects for the SMPL-X fixture path (0: skip)")
    ap.add_argument("--scan-triangles", type=int, default=100_000)
    ap.add_argument("--pose-scale", type=float, default=1.0)
    ap.add_argument("--json", type=str, default=None)
    ap.add_argument("--family", choices=("tight", "realistic", "dressed"), default="tight")
    ap.add_argument("--split", choices=("dev", "heldout"), default="dev",
                    help="dressed family: development or held-out subjects and garments (default dev)")
    ap.add_argument("--pictures", metavar="DIR", help="with --register: draw each registration into DIR/<family>_<seed>.png")
    ap.add_argument("--register", action="store_true", help="also register each fitted scan")
    ap.add_argument("--refit", type=int, default=2, help="fit <-> SNS rounds in the registration (default 2)")
    ap.add_argument("--no-face-landmarks", action="store_true",
                    help="the fit without the nose / ear landmarks (their weights 0), for comparison")
    args = ap.parse_args(argv)
    if args.no_face_landmarks:
        from ..core import fitting

        fitting.FACE_WEIGHTS.update({k: 0.0 for k in fitting.FACE_WEIGHTS})

    from ..core.body import load_body_model
    from .capture_figures import print_targets, summarise_capture

    seed = args.seed if args.seed is not None else 1000
    if args.family == "dressed":
        from .dressed import SPLIT_SEEDS, split_of

        seed = SPLIT_SEEDS[args.split][0] if args.seed is None else args.seed
        if split_of(seed) != args.split or split_of(seed + args.n - 1) != args.split:
            ap.error(f"seeds {seed}..{seed + args.n - 1} are not all in the {args.split} split {SPLIT_SEEDS[args.split]}")
    pictures = Path(args.pictures) if args.pictures else None
    if pictures is not None:
        pictures.mkdir(parents=True, exist_ok=True)
    report = {}
    anny = load_body_model("anny")
    rows = []
    for i in range(args.n):
        picture = pictures / f"{args.family}_{seed + i}.png" if pictures is not None else None
        rows.append(run_subject(anny, seed + i, args.scan_triangles, args.pose_scale, args.family, args.register,
                                args.refit, picture))
        print_table(f"anny ({args.family}), so far", rows[-1:], {})
    report["anny"] = {"family": args.family, "split": args.split if args.family == "dressed" else None, "rows": rows,
                      "summary": summarise(rows)}
    print_table(f"anny ({args.family})", rows, report["anny"]["summary"])
    if args.register:
        report["anny"]["capture"] = summarise_capture(rows)
        print("capture figures:", json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                                              for k, v in report["anny"]["capture"].items()}))
        print_targets(report["anny"]["capture"])
    if args.smplx > 0:
        import sys

        sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
        from smplx_fixture import make_smplx_file

        path = make_smplx_file(Path(tempfile.mkdtemp()) / "SMPLX_NEUTRAL.npz")
        smplx = load_body_model("smplx", path)
        rows = [run_subject(smplx, seed + i, args.scan_triangles, args.pose_scale) for i in range(args.smplx)]
        report["smplx_fixture"] = {"rows": rows, "summary": summarise(rows)}
        print_table("smplx (fixture)", rows, report["smplx_fixture"]["summary"])
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=float))
    return report


if __name__ == "__main__":
    main()
