"""``learned-bench --scans DIR``: the cut-hole benchmark, on any scans with body parameters.

Folder layout: ``DIR/<name>.<ply|obj|glb|gltf|stl>`` beside ``DIR/<name>.json``, the body
parameters of that scan (SHERT's ``body_params.json`` keys: ``register --body-params``
reads the same file; the scan in metres or other units, Z or Y up, as ``register`` takes
it). Real captures with fitted parameters work as well as ours: :func:`write_family_folder`
writes such a folder from the dressed or realistic family with the true parameters.

Per scan: one registration of the whole scan with the fixed parameters (SNS; which body
vertices the scan covers). Per patch size (``sizes_cm``: across, e.g. 5 / 9 / 15 cm),
``patches`` patches of the scan's own surface are cut out at once: each is the connected
piece of the scan's faces within half the size of a centre, the centres on covered body
surface at least half a size plus 2 cm from an SNS hole of the whole scan and from the
parts the template replaces (face, hands, feet), and apart from each other. The cut scan
is registered again (same parameters), and every completer fills the same SNS output
(default dilation and part replacement): zero (the template), harmonic, biharmonic and the
learned one (as shipped, and "learned detail": the biharmonic fill plus the network's
detail, ``LearnedCompleter(base="biharmonic")``; "learned residual" and others: the
biharmonic fill plus a learned correction, ``core.learned.residual_fill``). Measured per
fill: the distance from each body vertex the cut hid (covered in the whole scan, a hole in
the cut one, within the patch's radius + 2 cm of its centre) in the filled result to the removed scan patch (exact point-to-triangle), in mm: mean and p95
per scan and size, and pooled per size and over all.
"""
from __future__ import annotations

import json
import time
from functools import partial
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..core.inputs.scan import ScanData
from ..core.metrics.measures import ClosestPointIndex
from ..core.registration.completion import ClassicalCompleter, CompletionSettings, part_mask

SCAN_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl")
PATCH_SIZES_CM = (5.0, 9.0, 15.0)
MARGIN = 0.02  # metres: centres this much further from holes, replaced parts and each other
CLASSICAL = ("harmonic", "biharmonic")


def find_scans(folder: str | Path) -> list[tuple[str, Path, Path]]:
    """(name, scan file, params file) of every ``<name>.<scan suffix>`` with a ``<name>.json``."""
    folder = Path(folder)
    out = [(p.stem, p, p.with_suffix(".json")) for p in sorted(folder.iterdir())
           if p.suffix.lower() in SCAN_SUFFIXES and p.with_suffix(".json").is_file()] if folder.is_dir() else []
    if not out:
        raise ValueError(f"{folder}: no <name>.ply|obj|glb|gltf|stl with a <name>.json of body parameters")
    return out


def write_family_folder(folder: str | Path, family: str = "dressed", split: str = "heldout", n: int = 6,
                        seed: int | None = None, scan_triangles: int = 60_000) -> list[str]:
    """Write ``n`` subjects of ``family`` ("dressed": seeds from the start of ``split``, or
    "realistic": from ``seed``, default 3000, its held-out seeds) as ``<family>_<seed>.ply`` +
    ``.json`` (true parameters) into ``folder``; subjects already there are kept. Returns the names."""
    from ..core.body import load_body_model
    from ..core.inputs.params import save_body_params
    from .synthetic import write_ply

    body = load_body_model("anny")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if family == "dressed":
        from .dressed import SPLIT_SEEDS, make_dressed_subject
        from .makehuman import load_wardrobe

        first = SPLIT_SEEDS[split][0] if seed is None else seed
        make = partial(make_dressed_subject, body, scan_triangles=scan_triangles, wardrobe=load_wardrobe(body))
    elif family == "realistic":
        from .realistic import make_realistic_subject

        first = 3000 if seed is None else seed
        make = partial(make_realistic_subject, body, scan_triangles=scan_triangles)
    else:
        raise ValueError(f"unknown family {family!r}: dressed or realistic")
    names = []
    for s in range(first, first + n):
        name = f"{family}_{s}"
        if not (folder / f"{name}.ply").is_file():
            subject = make(s)
            save_body_params(folder / f"{name}.json", subject.params, body)
            write_ply(folder / f"{name}.ply", subject.scan.vertices, subject.scan.faces, subject.scan.colors)
        names.append(name)
    return names


def patch_faces(vertices: np.ndarray, faces: np.ndarray, centre: np.ndarray, centre_face: int,
                radius: float) -> np.ndarray:
    """(F,) bool: the connected piece (faces sharing a vertex) of the faces whose centroid lies
    within ``radius`` of ``centre`` that holds ``centre_face``."""
    near = np.flatnonzero(np.linalg.norm(vertices[faces].mean(axis=1) - centre, axis=1) < radius)
    out = np.zeros(len(faces), bool)
    if not np.isin(centre_face, near):
        near = np.append(near, centre_face)
    inc = sp.csr_matrix((np.ones(3 * len(near)), (np.repeat(np.arange(len(near)), 3), faces[near].ravel())),
                        shape=(len(near), len(vertices)))
    _, label = connected_components(inc @ inc.T, directed=False)
    out[near[label == label[np.flatnonzero(near == centre_face)[0]]]] = True
    return out


def without_faces(scan: ScanData, drop: np.ndarray) -> ScanData:
    """``scan`` without the faces ``drop`` (F,) bool (vertices no face uses removed)."""
    used = np.zeros(len(scan.vertices), bool)
    used[scan.faces[~drop].ravel()] = True
    remap = np.cumsum(used) - 1
    return ScanData.from_arrays({"vertices": scan.vertices[used], "faces": remap[scan.faces[~drop]]}, orient=False)


def pick_centres(points: np.ndarray, allowed: np.ndarray, blocked: np.ndarray, radius: float, count: int,
                 rng: np.random.Generator) -> np.ndarray:
    """Up to ``count`` vertex indices among ``allowed`` (N,) bool, ``radius`` + MARGIN from
    every ``blocked`` (N,) bool vertex and 2 (``radius`` + MARGIN) from each other (``points`` (N, 3))."""
    free = allowed.copy()
    if blocked.any():
        free &= cKDTree(points[blocked]).query(points, distance_upper_bound=radius + MARGIN)[0] > radius + MARGIN
    picked = []
    for _ in range(count):
        idx = np.flatnonzero(free)
        if not idx.size:
            break
        c = int(rng.choice(idx))
        picked.append(c)
        free &= np.linalg.norm(points - points[c], axis=1) > 2 * (radius + MARGIN)
    return np.asarray(picked, np.int64)


class _Capture:
    """A completer that keeps what it was given and fills with the template."""

    data = None

    def complete(self, data):
        self.data = data
        return np.where(data.known, data.displacement, 0.0)


RESIDUAL_WEIGHTS = "completion_residual.npz"


def make_fills(weights: str | Path | None = None, learned: bool = True, residual: str | Path | None = None) -> dict:
    """name -> completer (None: the template), each with the default dilation and replacement;
    "learned residual" (``core.learned.residual_fill``: the biharmonic fill plus its learned
    correction) with ``residual`` weights (comma-separated files, each named by its
    ``fill_name``), or the shipped ``assets/completion_residual.npz`` if present."""
    from ..services.learned import default_weights

    fills = {"zero": None, **{m: ClassicalCompleter(CompletionSettings(m)) for m in CLASSICAL}}
    from ..core.learned.residual_fill import ResidualCompleter

    paths = [Path(p) for p in str(residual).split(",")] if residual else [default_weights(RESIDUAL_WEIGHTS)]
    for path in paths:
        if path.is_file() or residual:
            fill = ResidualCompleter(path, CompletionSettings())
            name = fill.meta.get("fill_name", "learned residual")
            fills[name if name not in fills else f"{name} ({path.stem})"] = fill
    if learned:
        from ..core.learned.completion_net import LearnedCompleter

        path = Path(weights) if weights else default_weights()
        fills["learned"] = LearnedCompleter(path, CompletionSettings())
        fills["learned detail"] = LearnedCompleter(path, CompletionSettings(), base="biharmonic")
    return fills


def _sns(registrar, scan: ScanData, params):
    """(CompletionInput, posed template (N, 3), its normals (N, 3)) of one SNS run."""
    from ..core.mesh_ops import vertex_normals

    capture = registrar.completer
    result = registrar.register(scan.target, params)
    return capture.data, result.template_posed, vertex_normals(result.template_posed, result.faces)


def cut_and_register(registrar, scan: ScanData, params, scan_index, sampled: np.ndarray, allowed: np.ndarray,
                     blocked: np.ndarray, radius: float, patches: int, rng):
    """Cut ``patches`` pieces of radius ``radius`` out of ``scan`` (centres: :func:`pick_centres`
    on ``sampled`` (N, 3)) and register the cut scan: (its CompletionInput, the pieces (F,) bool
    each, the centres on the scan (P, 3)), or None when no centre fits."""
    centres = pick_centres(sampled, allowed, blocked, radius, patches, rng)
    if not centres.size:
        return None
    _, q, face = scan_index.query(sampled[centres])
    pieces = [patch_faces(scan.vertices, scan.faces, q[k], int(face[k]), radius) for k in range(len(centres))]
    cut, _, _ = _sns(registrar, without_faces(scan, np.logical_or.reduce(pieces)), params)
    return cut, pieces, q


def bench_scan(registrar, scan: ScanData, params, fills: dict, sizes_cm, patches: int, rng) -> dict:
    """One scan's figures: {size: {"patches", "vertices", fill: {"mean_mm", "p95_mm"}, "per_patch":
    [{"vertices", "part", "region", fill: {...}}]}} plus the raw errors per size and fill (``errors``, mm), for pooling."""
    st = registrar.subtemplate
    whole, template, normals = _sns(registrar, scan, params)
    sampled = template + np.where(whole.known, whole.displacement, 0.0)[:, None] * normals
    parts = part_mask(st.vertex_part, st.body.part_labels, tuple(CompletionSettings().replace))
    scan_index = ClosestPointIndex(scan.vertices, scan.faces)
    out, errors = {}, {}
    for size in sizes_cm:
        radius = 0.005 * float(size)
        got = cut_and_register(registrar, scan, params, scan_index, sampled, whole.known & ~parts,
                               ~whole.known | parts, radius, patches, rng)
        if got is None:
            continue
        cut, pieces, q = got
        hidden = whole.known & ~cut.known
        errs = {name: [] for name in fills}
        filled = {name: template + (np.zeros(len(template)) if f is None else f.complete(cut))[:, None] * normals
                  for name, f in fills.items()}
        counts, per_patch = [], []
        for k, piece in enumerate(pieces):
            test = hidden & (np.linalg.norm(sampled - q[k], axis=1) < radius + MARGIN)
            counts.append(int(test.sum()))
            if not test.any():
                continue
            index = ClosestPointIndex(scan.vertices, scan.faces[piece])
            for name in fills:
                errs[name].append(1000.0 * index.query(filled[name][test])[0])
            per_patch.append({"vertices": counts[-1], "part": _main_part(st, test), "region": _region(whole, test),
                              **{name: _stats(errs[name][-1]) for name in fills}})
        errors[size] = {name: np.concatenate(e) if e else np.zeros(0) for name, e in errs.items()}
        out[str(size)] = {"patches": len(pieces), "vertices": int(sum(counts)),
                          **{name: _stats(errors[size][name]) for name in fills}, "per_patch": per_patch}
    return {"sizes": out, "errors": errors}


def _main_part(st, test: np.ndarray) -> str:
    """The body part label most of the ``test`` (N,) bool vertices carry (which holes make the tail)."""
    ids = np.bincount(st.vertex_part[test].astype(np.int64), minlength=len(st.body.part_labels))
    return str(st.body.part_labels[int(np.argmax(ids))])


def _region(data, test: np.ndarray) -> str:
    """arm, leg or torso: the coarse star-pose region (``residual_fill.template_shape``) most
    of the ``test`` (N,) bool vertices lie in."""
    from ..core.learned.residual_fill import template_shape

    _, region = template_shape(data, data.operators()[1])
    return ("arm", "leg", "torso")[int(np.argmax(region[test].sum(axis=0)))]


def _stats(e: np.ndarray) -> dict:
    if not e.size:
        return {"mean_mm": None, "p95_mm": None}
    return {"mean_mm": round(float(e.mean()), 3), "p95_mm": round(float(np.percentile(e, 95)), 3)}


def cut_hole_bench(folder: str | Path, sizes_cm=PATCH_SIZES_CM, patches: int = 3, weights=None, seed: int = 0,
                   json_path=None, learned: bool = True, progress=print, residual=None) -> dict:
    """Run the benchmark (module docstring) on every scan of ``folder``; ``json_path``: write
    the figures there. Returns per scan and size the figures, pooled summaries and the
    evidence rule's choice for each learned fill (``evidence.choose_completion`` on the pooled figures)."""
    from ..core.body import load_body_model
    from ..core.inputs.params import load_body_params
    from ..core.registration.pipeline import Registrar, RegistrationSettings
    from ..core.registration.subtemplate import build_subtemplate
    from ..services.files import load_scan
    from .evidence import choose_completion

    body = load_body_model("anny")
    registrar = Registrar(build_subtemplate(body), RegistrationSettings(max_hole_fraction=0.95), _Capture())
    fills = make_fills(weights, learned, residual)
    rows, pooled, t0 = [], {s: {n: [] for n in fills} for s in sizes_cm}, time.perf_counter()
    for i, (name, scan_path, params_path) in enumerate(find_scans(folder)):
        scan = load_scan(scan_path)
        res = bench_scan(registrar, scan, load_body_params(params_path, body), fills, sizes_cm, patches,
                         np.random.default_rng([seed, i]))
        for size, by_fill in res["errors"].items():
            for n, e in by_fill.items():
                pooled[size][n].append(e)
        rows.append({"scan": name, "scan_faces": int(len(scan.faces)), "sizes": res["sizes"]})
        if progress:
            progress(f"{name}: " + "; ".join(f"{s} cm " + ", ".join(f"{n} {v[n]['mean_mm']}" for n in fills)
                                             for s, v in res["sizes"].items()) + f" ({time.perf_counter() - t0:.0f} s)")
    by_size = {str(s): {n: _stats(np.concatenate(e) if e else np.zeros(0)) for n, e in v.items()}
               for s, v in pooled.items()}
    overall = {n: _stats(np.concatenate([e for s in sizes_cm for e in pooled[s][n]] or [np.zeros(0)])) for n in fills}
    out = {"folder": str(folder), "scans": len(rows), "sizes_cm": list(sizes_cm), "patches_per_size": patches,
           "seed": seed, "weights": str(getattr(fills.get("learned"), "path", None)),
           "residual_weights": {n: f.meta.get("path") for n, f in fills.items() if hasattr(f, "smooth_sweeps")},
           "summary": overall,
           "by_size": by_size,
           "choice": {n: choose_completion(overall, n) for n in fills if n.startswith("learned")} or None,
           "seconds": round(time.perf_counter() - t0, 1), "per_scan": rows}
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(out, indent=1))
    return out
