"""Training / benchmark data for the refinement network: degraded virtual scans registered
with the true body parameters, and the clean ground truth they should come back to.

A subject (tight family for even seeds, realistic for odd: ``subjects`` / ``realistic``) is
scanned at ``scan_triangles``, then degraded one of two ways (:func:`degrade`):
- "noise": every scan vertex moves along its normal by Gaussian noise of std ``sigma`` x
  body height (training: sigma uniform in 0.2-0.8 %; benchmark: 0.3 % and 0.7 %);
- "lowres": the subject scanned again at a few thousand triangles (training 2k-6k,
  benchmark 3k), 1 mm depth noise.
The degraded scan is registered as a real run would (``services.registration.register_scan``,
true parameters, classical completion); the refinement input is that complete mesh smoothed,
plus the degraded scan's front / back renders. Ground truth: the subject's clean surface
(``Subject.gt_vertices`` / ``gt_faces``, the surface the virtual scanner scanned), as the
signed distance along the smoothed normal (``refine_maps.displacement_to``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.learned.refine_maps import (REFINE_SCALE, RefineContext, displacement_to, make_context,
                                        refinement_input, render_target, smoothed_surface)
from ..core.learned.uvmaps import UVSampler
from ..core.mesh_ops import vertex_normals
from ..core.registration.pipeline import RegistrationSettings
from ..core.inputs.scan import ScanData
from ..core.registration.targets import MeshTarget
from ..services.registration import register_scan
from .realistic import make_realistic_subject
from .subjects import make_subject
from .synthetic import Scan, virtual_scan, voxel_size_for_triangles

DATA_VERSION = 1
NOISE_MODE = "depth"
CONDITIONS = ("noise", "lowres")


def degrade(subject, condition: str, rng: np.random.Generator, sigma: float | None = None,
            triangles: int | None = None) -> tuple[Scan, dict]:
    """(degraded scan, what was done): "noise" with ``sigma`` (fraction of the body height;
    drawn from 0.2-0.8 % when None), "lowres" with ``triangles`` (drawn from 2k-6k)."""
    scan = subject.scan
    height = float(np.ptp(subject.gt_vertices[:, 2]))
    if condition == "noise":
        sigma = float(rng.uniform(0.002, 0.008)) if sigma is None else float(sigma)
        if NOISE_MODE == "vertex":
            n = vertex_normals(scan.vertices, scan.faces)
            v = scan.vertices + rng.normal(0.0, sigma * height, len(scan.vertices))[:, None] * n
            noisy = Scan(v, scan.faces, scan.colors, scan.voxel_size, scan.truncation, scan.cameras, scan.seed)
        else:
            noisy = virtual_scan(subject.gt_vertices, subject.gt_faces, voxel_size=scan.voxel_size,
                                 depth_noise_std=sigma * height, seed=int(rng.integers(1 << 30)))
        return noisy, {"condition": "noise", "sigma": sigma, "noise_mm": 1000 * sigma * height}
    if condition == "lowres":
        triangles = int(rng.integers(2000, 6000)) if triangles is None else int(triangles)
        voxel = voxel_size_for_triangles(subject.gt_vertices, subject.gt_faces, triangles)
        low = virtual_scan(subject.gt_vertices, subject.gt_faces, voxel_size=voxel, depth_noise_std=0.001,
                           seed=int(rng.integers(1 << 30)))
        return low, {"condition": "lowres", "triangles": int(len(low.faces))}
    raise ValueError(f"unknown condition {condition!r}: choose from {CONDITIONS}")


@dataclass
class RefinementCase:
    """One degraded, registered subject: the registration's complete mesh ``positions`` (N, 3),
    its ``context``, the degraded scan's BVH ``target`` and ``colors``, the clean ground truth
    ``gt_target``, and ``info`` (seed, family, condition...)."""

    positions: np.ndarray
    context: RefineContext
    target: MeshTarget
    colors: np.ndarray | None
    gt_vertices: np.ndarray
    gt_faces: np.ndarray
    info: dict

    @property
    def gt_target(self) -> MeshTarget:
        if not hasattr(self, "_gt"):
            self._gt = MeshTarget(self.gt_vertices, self.gt_faces)
        return self._gt


def make_case(body, subtemplate, seed: int, condition: str, scan_triangles: int = 30_000,
              sigma: float | None = None, triangles: int | None = None, family: str = "mixed",
              allow_heldout: bool = False) -> RefinementCase:
    """Subject ``seed`` degraded by ``condition`` and registered with its true parameters.
    ``family`` "mixed": tight for even seeds, realistic for odd; "dressed": the dressed
    family (``dressed.py``), whose held-out seeds are refused unless ``allow_heldout`` (the
    benchmark)."""
    rng = np.random.default_rng([seed, 55_000, CONDITIONS.index(condition)])
    if family == "dressed":
        subject = dressed_subject(body, seed, scan_triangles, allow_heldout)
    elif family == "mixed":
        family = "realistic" if seed % 2 else "tight"
        if family == "realistic":
            subject = make_realistic_subject(body, seed, scan_triangles=scan_triangles)
        else:
            subject = make_subject(body, seed, scan_triangles=scan_triangles)
    else:
        raise ValueError(f"unknown family {family!r}: mixed or dressed")
    scan, info = degrade(subject, condition, rng, sigma, triangles)
    data = ScanData.from_arrays({"vertices": scan.vertices, "faces": scan.faces}, orient=False)
    # a skirt's legs come from the template, which can leave more than the default 60 % uncovered: data still
    settings = RegistrationSettings(max_hole_fraction=0.95)
    reg = register_scan(data, subtemplate, subject.params, settings, texture_resolution=None).result
    context = make_context(subtemplate, reg.template_posed)
    info = {"seed": int(seed), "family": family, **info}
    return RefinementCase(reg.posed_vertices, context, data.target, scan.colors, subject.gt_vertices,
                          subject.gt_faces, info)


def dressed_subject(body, seed: int, scan_triangles: int, allow_heldout: bool = False):
    """A dressed subject: the development split only (``completion_data._dressed`` refuses a
    held-out seed, whose subjects and garments are never trained on) unless ``allow_heldout``."""
    from .completion_data import _WARDROBES, _dressed
    from .dressed import make_dressed_subject, split_of
    from .makehuman import load_wardrobe

    if not allow_heldout or split_of(seed) == "dev":
        return _dressed(body, seed, scan_triangles)
    if id(body) not in _WARDROBES:
        _WARDROBES[id(body)] = load_wardrobe(body)
    return make_dressed_subject(body, seed, scan_triangles, _WARDROBES[id(body)])


def case_maps(case: RefinementCase, sampler: UVSampler, smooth_iterations: int) -> dict:
    """The training maps of a case: ``x`` (29, R, R) network input, ``z`` (R, R) ground-truth
    displacement (units REFINE_SCALE) and ``valid`` (R, R) its share of vertices with a hit."""
    s, n = smoothed_surface(case.context, case.positions, smooth_iterations)
    images = render_target(case.target, case.context, case.colors)
    x = refinement_input(sampler, case.context, s, n, images)
    z, ok = displacement_to(case.gt_target, s, n)
    zm, share = sampler.to_uv(z / REFINE_SCALE, ok.astype(np.float64))
    cov = sampler.coverage
    valid = np.where(cov > 0, share / np.maximum(cov, 1e-6), 0.0)
    return {"x": x, "z": zm[..., 0], "valid": valid.astype(np.float32)}


def _file(folder: Path, seed: int, condition: str, resolution: int, smooth: int, scan_triangles: int) -> Path:
    return folder / f"ref{seed}_{condition}_r{resolution}_s{smooth}_t{scan_triangles}_v{DATA_VERSION}.npz"


def build_dataset(body, subtemplate, seeds, resolution: int, smooth_iterations: int, cache: str | Path,
                  scan_triangles: int = 30_000, progress=None) -> dict:
    """Stacked maps of every (seed, condition): ``x`` (S, 29, R, R), ``z``, ``valid`` (S, R, R),
    ``seeds`` (S,), ``condition`` / ``family`` (S,) str. One cached .npz per sample in ``cache``
    (reused by later runs and concurrent builders; not committed)."""
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    sampler = None
    rows, t0 = [], time.perf_counter()
    jobs = [(int(s), c) for s in seeds for c in CONDITIONS]
    for i, (seed, condition) in enumerate(jobs):
        path = _file(cache, seed, condition, resolution, smooth_iterations, scan_triangles)
        if not path.is_file():
            if sampler is None:
                sampler = UVSampler(subtemplate.faces, subtemplate.corner_uvs, subtemplate.n_vertices, resolution)
            case = make_case(body, subtemplate, seed, condition, scan_triangles)
            maps = case_maps(case, sampler, smooth_iterations)
            tmp = path.with_name(path.stem + ".tmp.npz")
            np.savez_compressed(tmp, family=np.asarray(case.info["family"]), condition=np.asarray(condition), **maps)
            tmp.replace(path)
        z = np.load(path)
        rows.append({k: z[k] for k in z.files})
        if progress:
            progress((i + 1) / len(jobs), f"subject {seed} ({rows[-1]['family']}, {condition}) "
                     f"{time.perf_counter() - t0:.0f} s")
    out = {k: np.stack([r[k] for r in rows]).astype(np.float32) for k in ("x", "z", "valid")}
    out["seeds"] = np.asarray([s for s, _ in jobs], np.int64)
    out["condition"] = np.asarray([c for _, c in jobs])
    out["family"] = np.asarray([str(r["family"]) for r in rows])
    return out
