"""Training / benchmark data for the completion network: real SNS outputs of synthetic
subjects registered with their true parameters, as UV maps (``core.learned.uvmaps``).

A sample is what the completer of a real run sees: the sampled displacement and the SNS
hole mask (``CompletionInput``), in the canonical star pose. Subjects alternate between the
tight family (``subjects.make_subject``) and the realistic family (``realistic``: clothes,
hair, hoods, skirts, cut holes); a share of the scans also lose large regions before SNS
(the whole back, the outer side of an arm: :func:`cut_scan`) so the hole patterns include
large ones. ``family="dressed"``: the dressed family's development subjects instead
(``dressed.py``: MakeHuman's CC0 suits, shoes and hair; seeds 0..99,999 are its development
split, so no held-out subject or garment is ever drawn). Deterministic by seed. A second source: a folder of the user's registered
results (``services.learned.result_samples``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.registration.completion import CompletionInput
from ..core.learned.uvmaps import UVSampler, completion_channels
from ..core.mesh_ops import face_normals
from ..core.registration.pipeline import RegistrationSettings
from ..core.inputs.scan import ScanData
from ..services.registration import register_scan
from .realistic import make_realistic_subject
from .subjects import make_subject
from .synthetic import Scan

CUTS = ("none", "back", "arm_side")
DATA_VERSION = 1


def cut_scan(scan: Scan, kind: str, rng: np.random.Generator) -> Scan:
    """``scan`` without a large region: "back" (faces facing +Y, the body's back, between 35% and
    85% of the height), "arm_side" (faces on the outer side of one arm: beyond 0.16 m from the
    body's vertical axis and facing outward), "none" (unchanged)."""
    if kind == "none":
        return scan
    v, f = scan.vertices, scan.faces
    n = face_normals(v, f)
    mid = v[f].mean(axis=1)
    lo, hi = v.min(axis=0), v.max(axis=0)
    z = (mid[:, 2] - lo[2]) / (hi[2] - lo[2])
    centre_x = 0.5 * (lo[0] + hi[0])
    if kind == "back":
        drop = (n[:, 1] > rng.uniform(0.0, 0.3)) & (z > 0.35) & (z < 0.85)
    elif kind == "arm_side":
        side = 1.0 if rng.random() < 0.5 else -1.0
        drop = (side * (mid[:, 0] - centre_x) > 0.16) & (side * n[:, 0] > 0.2) & (z > 0.45)
    else:
        raise ValueError(f"unknown cut {kind!r}: choose from {CUTS}")
    used = np.zeros(len(v), bool)
    used[f[~drop].ravel()] = True
    remap = np.cumsum(used) - 1
    colors = None if scan.colors is None else scan.colors[used]
    return Scan(v[used], remap[f[~drop]], colors, scan.voxel_size, scan.truncation, scan.cameras, scan.seed)


class _Capture:
    """A completer that keeps what it was given (and fills nothing)."""

    data: CompletionInput | None = None

    def complete(self, data: CompletionInput) -> np.ndarray:
        self.data = data
        return np.where(data.known, data.displacement, 0.0)


@dataclass
class SubjectSample:
    """One registered subject's SNS output (vertex level, sub-template topology):
    the ``CompletionInput`` and how it was made."""

    data: CompletionInput
    seed: int
    family: str
    cut: str


_WARDROBES: dict = {}


def _dressed(body, seed: int, scan_triangles: int):
    """A development subject of the dressed family (the wardrobe loaded once per body)."""
    from .dressed import make_dressed_subject, split_of
    from .makehuman import load_wardrobe

    if split_of(seed) != "dev":
        raise ValueError(f"seed {seed} is a held-out dressed subject: never train on it")
    if id(body) not in _WARDROBES:
        _WARDROBES[id(body)] = load_wardrobe(body)
    return make_dressed_subject(body, seed, scan_triangles, _WARDROBES[id(body)])


def subject_sample(body, subtemplate, seed: int, scan_triangles: int = 60_000, family: str = "mixed") -> SubjectSample:
    """Make subject ``seed`` (family and cut drawn from the seed; ``family`` "mixed": tight
    and realistic alternate, "dressed": the dressed family's development split), scan it, run
    SNS with the true parameters, and return what completion would see."""
    rng = np.random.default_rng(seed + 77_000)
    if family not in ("mixed", "dressed"):
        raise ValueError(f"unknown training family {family!r}: mixed or dressed")
    if family == "mixed":
        family = "realistic" if seed % 2 else "tight"
    if family == "dressed":
        subject = _dressed(body, seed, scan_triangles)
    elif family == "realistic":
        subject = make_realistic_subject(body, seed, scan_triangles=scan_triangles)
    else:
        subject = make_subject(body, seed, scan_triangles=scan_triangles)
    cut = str(rng.choice(CUTS, p=[0.6, 0.2, 0.2]))
    scan = cut_scan(subject.scan, cut, rng)
    capture = _Capture()
    data = ScanData.from_arrays({"vertices": scan.vertices, "faces": scan.faces}, orient=False)
    # large cuts can leave more than the default 60% uncovered: completion data still
    settings = RegistrationSettings(max_hole_fraction=0.95)
    register_scan(data, subtemplate, subject.params, settings, texture_resolution=None, completer=capture)
    return SubjectSample(capture.data, seed, family, cut)


def _sample_file(folder: Path, seed: int, resolution: int, scan_triangles: int, family: str = "mixed") -> Path:
    tag = "" if family == "mixed" else f"{family}_"
    return folder / f"{tag}subject{seed}_r{resolution}_t{scan_triangles}_v{DATA_VERSION}.npz"


def build_dataset(body, subtemplate, seeds, resolution: int, cache: str | Path, scan_triangles: int = 60_000,
                  progress=None, extra: list[dict] | None = None, family: str = "mixed") -> dict:
    """UV-map dataset of ``seeds`` (see ``uvmaps.completion_channels``), stacked: ``disp``,
    ``known`` (S, R, R), ``pos``, ``nrm`` (S, R, R, 3), ``coverage`` (R, R), ``seeds`` (S,),
    ``family``, ``cut`` (S,) str. Each subject is cached in the folder ``cache`` (one .npz per
    seed, resolution and scan size; made once, reused by later runs and by concurrent
    builders of other seeds; not committed). ``extra``: more samples already as channel
    dicts (the user's results), appended. ``family``: see :func:`subject_sample`."""
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    sampler = None
    rows, t0 = [], time.perf_counter()
    for i, seed in enumerate(seeds):
        path = _sample_file(cache, int(seed), resolution, scan_triangles, family)
        if not path.is_file():
            if sampler is None:
                sampler = UVSampler(subtemplate.faces, subtemplate.corner_uvs, subtemplate.n_vertices, resolution)
            s = subject_sample(body, subtemplate, int(seed), scan_triangles, family)
            d = s.data
            ch = completion_channels(sampler, d.star_vertices, d.star_normals, d.displacement, d.known)
            tmp = path.with_name(path.stem + ".tmp.npz")
            np.savez_compressed(tmp, family=np.asarray(s.family), cut=np.asarray(s.cut), **ch)
            tmp.replace(path)
        z = np.load(path)
        rows.append({k: z[k] for k in z.files})
        if progress:
            progress((i + 1) / len(seeds), f"subject {seed} ({rows[-1]['family']}, cut {rows[-1]['cut']}) "
                     f"{time.perf_counter() - t0:.0f} s")
    out = {k: np.stack([r[k] for r in rows]).astype(np.float32) for k in ("disp", "known", "pos", "nrm")}
    out["coverage"] = rows[0]["coverage"]
    out["seeds"] = np.asarray(seeds, np.int64)
    out["family"] = np.asarray([str(r["family"]) for r in rows])
    out["cut"] = np.asarray([str(r["cut"]) for r in rows])
    if extra:
        for k in ("disp", "known", "pos", "nrm"):
            out[k] = np.concatenate([out[k], np.stack([e[k] for e in extra]).astype(np.float32)])
        out["seeds"] = np.concatenate([out["seeds"], -np.arange(1, len(extra) + 1)])
        out["family"] = np.concatenate([out["family"], ["user"] * len(extra)])
        out["cut"] = np.concatenate([out["cut"], ["none"] * len(extra)])
    return out
