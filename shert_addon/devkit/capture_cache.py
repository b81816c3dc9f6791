"""Fit once, register many times: the fitted scans of ``fit_bench`` saved to a folder, then
registered again from those fits with the code as it is (to compare registration changes on
the same starts, without refitting).

    python -m shert_addon.devkit.capture_cache fit --family dressed --split heldout --n 12 --dir D
    python -m shert_addon.devkit.capture_cache register --dir D [--seeds 100000,100003] [--pictures P]
        [--json out.json] [--set replace=face,hands,feet --set follow=false]

``fit`` writes ``D/<family>_<seed>.npz`` (the scan in the fit's frame: metres, Z up; its
faces; the fitted shape, rotations and translation). ``register`` runs ``register_scan``
(two fit <-> SNS rounds, no texture) on each and prints ``capture_figures`` per subject
(scan -> result, result -> scan, far share, hole fraction, the parts and artefact figures).
``--set name=value`` (repeatable): registration settings as the command line spells them.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def fit_subjects(family: str, split: str, seed: int | None, n: int, folder: Path) -> None:
    """Make, transform and fit ``n`` subjects (as ``fit_bench.run_subject``), saving each."""
    from ..core.body import load_body_model
    from ..core.fitting import FitError, fit_body
    from .fit_bench import raw_transform, to_raw

    body = load_body_model("anny")
    if family == "dressed":
        from .dressed import SPLIT_SEEDS, make_dressed_subject as make
        seed = SPLIT_SEEDS[split][0] if seed is None else seed
    else:
        from .realistic import make_realistic_subject as make
        seed = 3000 if seed is None else seed
    folder.mkdir(parents=True, exist_ok=True)
    for s in range(seed, seed + n):
        subject = make(body, s)
        tf = raw_transform(s)
        raw = to_raw(subject.scan.vertices, tf)
        try:
            res = fit_body(raw, subject.scan.faces, body, seed=s)
        except FitError as exc:
            print(s, "refused:", exc)
            continue
        np.savez_compressed(folder / f"{family}_{s}.npz", vertices=res.frame.apply(raw), faces=subject.scan.faces,
                            shape=res.params.shape, rotations=res.params.pose.rotations,
                            translation=res.params.pose.translation, seed=s)
        print(s, "fitted", flush=True)


def _settings(pairs: list[str]):
    from ..services.settings import BY_NAME, to_registration

    values = {}
    for pair in pairs:
        name, _, value = pair.partition("=")
        values[name] = BY_NAME[name].parse(value)
    return to_registration(values)


def register_cached(path: Path, settings, picture: Path | None = None) -> dict:
    """Register one cached fit; its figures (``capture_figures``)."""
    from ..core.body import load_body_model
    from ..core.body.base import Pose
    from ..core.inputs.params import BodyParams
    from ..core.inputs.scan import ScanData
    from ..core.metrics.measures import ClosestPointIndex
    from ..services.bodies import get_subtemplate
    from ..services.registration import register_scan
    from .capture_figures import result_figures

    data = np.load(path)
    body = load_body_model("anny")
    st = get_subtemplate(body)
    params = BodyParams("anny", data["shape"], Pose(data["rotations"], data["translation"]))
    scan = ScanData(data["vertices"], data["faces"])
    t = time.perf_counter()
    r = register_scan(scan, st, params, settings, texture_resolution=None).result
    row = {"seed": int(data["seed"]), "register_s": time.perf_counter() - t}
    row.update(result_figures(scan.vertices, scan.faces, r, ClosestPointIndex(scan.vertices, scan.faces)))
    if picture is not None:
        from ..core.metrics import preview
        from ..core.metrics.picture import write_png

        figures = {"p2s_cm": row["scan_to_result_cm"], "p2s_over_3cm_fraction": row["far_fraction"],
                   "p2s_result_to_gt_cm": row["result_to_scan_cm"]}
        write_png(picture, preview.result_picture(scan.vertices, scan.faces, r, figures))
    return row


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stage", choices=("fit", "register"))
    ap.add_argument("--dir", required=True)
    ap.add_argument("--family", choices=("dressed", "realistic"), default="dressed")
    ap.add_argument("--split", choices=("dev", "heldout"), default="heldout")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--seeds", default=None, help="register: only these seeds (comma-separated)")
    ap.add_argument("--set", action="append", default=[], help="register: a setting, name=value")
    ap.add_argument("--pictures", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    folder = Path(args.dir)
    if args.stage == "fit":
        return fit_subjects(args.family, args.split, args.seed, args.n, folder)
    from .capture_figures import summarise_capture

    settings = _settings(args.set)
    settings.refit_rounds = 2
    wanted = None if args.seeds is None else {int(s) for s in args.seeds.split(",")}
    rows = []
    for path in sorted(folder.glob("*.npz")):
        seed = int(path.stem.rsplit("_", 1)[1])
        if wanted is not None and seed not in wanted:
            continue
        picture = Path(args.pictures) / f"{path.stem}.png" if args.pictures else None
        if picture is not None:
            picture.parent.mkdir(parents=True, exist_ok=True)
        row = register_cached(path, settings, picture)
        rows.append(row)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    summary = summarise_capture(rows)
    print("summary:", json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in summary.items()}))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "summary": summary}, indent=1, default=float))


if __name__ == "__main__":
    main()
