"""Cut-and-re-registered hole cases for the residual fill (issue 24, third pass).

What the cut-hole benchmark (``cut_holes``) measures, made on training subjects: per
subject one SNS run of the whole scan with the true parameters, then ``sets`` cut sets:
each cuts 3 patches of the scan's own surface (``cut_holes.cut_and_register``: the same
centre rule and patch shape, one size per set drawn around 5, 9 and 15 cm in turn) and
registers the cut scan again. Stored per set: the cut scan's SNS output (what the completer
sees: ``cut_disp``, ``cut_known`` (S, N), ``cut_replace``) and the vertices the cut hid near
a patch (``test`` (S, N) bool, as the benchmark picks them); per subject the whole scan's
output (``whole_disp``, ``whole_known``: the target), ``star_vertices`` / ``star_normals``.

Subjects: the dressed family's development split (``completion_data._dressed`` refuses a
held-out seed: held-out subjects and garments are never drawn) and, as ``family``
"realistic", realistic seeds outside the benchmark's range (``REALISTIC_BENCH`` refused).
Cached per subject as ``<cache>/<family><seed>_t<T>_s<S>_v<V>.npz``. Deterministic by seed.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from . import cut_holes

CUT_VERSION = 1
REALISTIC_BENCH = (3000, 4000)  # realistic seeds the benchmarks use: never trained on
SIZES_CM = (5.0, 9.0, 15.0)


def _subject(body, family: str, seed: int, scan_triangles: int):
    if family == "dressed":
        from .completion_data import _dressed

        return _dressed(body, seed, scan_triangles)
    if family == "realistic":
        from .realistic import make_realistic_subject

        if REALISTIC_BENCH[0] <= seed < REALISTIC_BENCH[1]:
            raise ValueError(f"realistic seed {seed} is a benchmark subject: never train on it")
        return make_realistic_subject(body, seed, scan_triangles=scan_triangles)
    raise ValueError(f"unknown family {family!r}: dressed or realistic")


def subject_cuts(registrar, scan, params, sets: int, rng: np.random.Generator, first_size: int = 0) -> dict:
    """The arrays of one subject (module docstring), ``sets`` cut sets; set s has the size
    ``SIZES_CM[(s + first_size) % 3]``."""
    from ..core.registration.completion import CompletionSettings, part_mask
    from ..core.metrics.measures import ClosestPointIndex

    st = registrar.subtemplate
    whole, template, normals = cut_holes._sns(registrar, scan, params)
    sampled = template + np.where(whole.known, whole.displacement, 0.0)[:, None] * normals
    parts = part_mask(st.vertex_part, st.body.part_labels, tuple(CompletionSettings().replace))
    index = ClosestPointIndex(scan.vertices, scan.faces)
    disp, known, test, replace = [], [], [], []
    for s in range(sets):
        radius = 0.005 * SIZES_CM[(s + first_size) % len(SIZES_CM)] * rng.uniform(0.8, 1.25)
        got = cut_holes.cut_and_register(registrar, scan, params, index, sampled, whole.known & ~parts,
                                         ~whole.known | parts, radius, 3, rng)
        if got is None:
            continue
        cut, _, q = got
        near = (np.linalg.norm(sampled[:, None] - q[None], axis=2) < radius + cut_holes.MARGIN).any(axis=1)
        disp.append(cut.displacement.astype(np.float32))
        known.append(cut.known)
        test.append(whole.known & ~cut.known & near)
        replace.append(list(cut.replace or ()))
    n = len(template)
    return {"whole_disp": whole.displacement.astype(np.float32), "whole_known": whole.known,
            "star_vertices": whole.star_vertices.astype(np.float32), "star_normals": whole.star_normals.astype(np.float32),
            "whole_replace": json.dumps(list(whole.replace or ())),
            "cut_disp": np.asarray(disp, np.float32).reshape(-1, n), "cut_known": np.asarray(known, bool).reshape(-1, n),
            "test": np.asarray(test, bool).reshape(-1, n), "cut_replace": json.dumps(replace)}


def _file(cache: Path, family: str, seed: int, scan_triangles: int, sets: int, stream: int = 0) -> Path:
    return cache / f"{family}{seed}_t{scan_triangles}_s{sets}_v{CUT_VERSION}{f'_r{stream}' if stream else ''}.npz"


def load_cut_subject(path: Path) -> dict:
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["whole_replace"] = tuple(json.loads(str(out["whole_replace"])))
    out["cut_replace"] = [tuple(r) for r in json.loads(str(out["cut_replace"]))]
    return out


def build_cut_dataset(subjects, cache: str | Path, sets: int = 3, scan_triangles: int = 60_000,
                      progress=print, body=None, subtemplate=None, stream: int = 0) -> list[dict]:
    """One dict per (family, seed) of ``subjects`` (keys above, plus ``family``, ``seed``), made
    once and cached in ``cache``. ``stream`` > 0: other cut sets of the same subjects (another
    random stream, the sizes starting at ``seed % 3``; fourth pass: extra training holes)."""
    from ..core.body import load_body_model
    from ..core.inputs.scan import ScanData
    from ..core.registration.pipeline import Registrar, RegistrationSettings
    from ..core.registration.subtemplate import build_subtemplate

    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    body, registrar, out, t0 = body, None, [], time.perf_counter()
    for family, seed in subjects:
        path = _file(cache, family, int(seed), scan_triangles, sets, stream)
        if not path.is_file():
            if registrar is None:
                body = body or load_body_model("anny")
                registrar = Registrar(subtemplate or build_subtemplate(body),
                                      RegistrationSettings(max_hole_fraction=0.95), cut_holes._Capture())
            subject = _subject(body, family, int(seed), scan_triangles)
            scan = ScanData.from_arrays({"vertices": subject.scan.vertices, "faces": subject.scan.faces}, orient=False)
            arrays = subject_cuts(registrar, scan, subject.params, sets,
                                  np.random.default_rng([int(seed), 24_003 + stream, int(family == "realistic")]),
                                  int(seed) % 3 if stream else 0)
            tmp = path.with_name(path.stem + ".tmp.npz")
            np.savez_compressed(tmp, **arrays)
            tmp.replace(path)
        out.append({"family": family, "seed": int(seed), **load_cut_subject(path)})
        if progress:
            progress(f"{family} {seed}: {len(out[-1]['test'])} cut sets, {int(out[-1]['test'].sum())} test vertices "
                     f"({time.perf_counter() - t0:.0f} s)")
    return out
