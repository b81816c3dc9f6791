"""Scan arrays -> registered, textured arrays: the array half of Register, shared by the
command line and the operators (which run it in a worker thread: nothing here touches bpy).
Then ``scene.make_result_object`` turns the outcome into Blender objects."""
from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..core.metrics import measures as metrics
from ..core.registration.completion import Completer
from ..core.registration.garment_mesh import extract_garment, settle_under
from ..core.registration.garments import DETECT, SkirtPolicy, detect_skirt, upright_thighs
from ..core.registration.follow import follow_result
from ..core.registration.rounds import alternate
from ..core.inputs.params import BodyParams
from ..core.registration.pipeline import (Registrar, RegistrationResult, RegistrationSettings, check_scale,
                                          refine_result)
from ..core.inputs.scan import ScanData
from ..core.inputs.scan_checks import ScanFrame
from ..core.registration.subtemplate import SubTemplate
from ..core.registration.targets import Target, index_builds
from ..core.texture.transfer import prepare_texture_lookup, texture_from_scan
from .memory import peak_rss_mb
from .progress import Progress


@dataclass
class Registered:
    """A registration and its texture: texture (R, R, 3) float32 sRGB or None (texturing
    off), texture_source "image" / "vertex_colors" / "none". ``pending``: the texture still
    being made in a background thread (``register_scan(..., texture_async=True)``): read it
    through :meth:`wait_texture`."""

    result: RegistrationResult
    texture: np.ndarray | None
    texture_source: str
    pending: Future | None = None

    def wait_texture(self) -> np.ndarray | None:
        """The texture, once made (its error, if making it failed, is raised here, and again
        on a later call)."""
        if self.pending is not None:
            self.texture = self.pending.result()
            self.pending = None
        return self.texture

    def discard(self) -> None:
        """Give up a texture still being made (the caller failed before needing it): not
        started, it never starts; started, its result and error are dropped."""
        if self.pending is not None:
            self.pending.cancel()
            self.pending = None


REPORT_FORMAT, REPORT_VERSION = "shert-report", 1  # report.json (read back by batch resume)


#: The one thread that prepares and makes textures (jobs run in order: a texture's layout work,
#: then the texture), so the registration or the caller's Blender work goes on meanwhile.
TEXTURE_THREAD = ThreadPoolExecutor(1, thread_name_prefix="shert-texture")


def register_scan(scan: ScanData, subtemplate: SubTemplate, params: BodyParams,
                  settings: RegistrationSettings | None = None, texture_resolution: int | None = 1024,
                  progress: Progress | None = None, completer: Completer | None = None,
                  target: Target | None = None, texture_async: bool = False, band=DETECT) -> Registered:
    """Register ``scan`` (metres, Z up, aligned with the body posed by ``params``) and texture
    the result from the scan's colours (``texture_resolution`` None: no texture). The scan's
    BVH is built once and shared by SNS and the texture lookup. ``target``: what SNS casts
    onto instead of the scan mesh (e.g. an ``ImplicitTarget`` SDF); colours still come from ``scan``.
    What was repaired on the scan (``scan.repairs``, e.g. reversed faces) is said through ``progress``.
    ``texture_async``: return as soon as the registration is done, the texture still being made
    in a background thread (``Registered.pending``): the caller builds its Blender objects
    meanwhile (the texture's rays and array work release the GIL), then ``wait_texture()``, or
    ``discard()`` if it fails first. ``band``: the skirt the fit detected on this scan
    (``garments.SkirtBand`` or None: none), so it is not looked for twice; by default looked for here."""
    check_scale(scan.vertices, subtemplate.body.height(params.shape))
    settings = settings or RegistrationSettings()
    for note in scan.repairs if progress else ():
        progress(0.02, note)
    on_scan_mesh = target is None
    t = time.perf_counter()
    target = scan.target if target is None else target
    bvh_s = time.perf_counter() - t
    # the follow step's and the metrics' exact index, built meanwhile (a failed run waits for its thread)
    with metrics.prebuilt_index(target, on_scan_mesh and settings.follow.enabled and settings.follow.closest):
        source = scan.colour_source()
        if texture_resolution and source != "none":
            # the texture's layout work meanwhile, in its thread (the registration barely uses two cores)
            TEXTURE_THREAD.submit(prepare_texture_lookup, subtemplate.faces, subtemplate.corner_uvs,
                                  subtemplate.n_vertices, int(texture_resolution), target if on_scan_mesh else None)
        band = skirt_band(scan, settings, on_scan_mesh, band, subtemplate.body, params)
        completer, refiner = learned_stages(settings, completer)
        registrar = Registrar(subtemplate, settings, completer)
        skirt = SkirtPolicy(band, scan.vertices, scan.faces, scan.oriented)

        def sample(p: BodyParams):  # an SNS pass; the rounds complete the one they keep (rounds.alternate)
            return skirt.sample(registrar, target, p, progress, complete=False)

        result = sample(params)
        if result.garment and progress:
            progress(0.15, "a skirt or dress: the legs under it come from the body model")
        result = alternate(result, sample, settings.refit_rounds, progress, settings.refit_skip_coverage)
        from .learned import completer_name

        result.completer = completer_name(completer)
        result.timings["bvh_build_s"] = bvh_s
        follow_result(result, target, settings.follow)
        if refiner is not None:
            if progress:
                progress(0.88, f"refining ({settings.refine_iterations} pass(es))")
            colors = scan.colors[:, :3] if source == "vertex_colors" else None
            refine_result(result, refiner, scan.target, colors, settings.refine_iterations, keep=result.excluded,
                          max_stretch=settings.sns.t_stretch)
        if band is not None:
            keep_garment(result, scan, band, settings.garment == "garment")
        made = with_texture(result, scan, source, texture_resolution, progress)
        if not texture_async:
            made.wait_texture()
        return made


def keep_garment(result: RegistrationResult, scan: ScanData, band, as_mesh: bool) -> None:
    """Under a detected skirt (``band``): with ``as_mesh`` the scan's skirt kept as a garment
    mesh on the rig (``result.garment_mesh``), and the legs under it settled on the body,
    inside the garment (``garment_mesh.settle_under``); the seconds in ``timings["garment_s"]``."""
    t = time.perf_counter()
    if as_mesh:
        result.garment_mesh = extract_garment(scan, band, result)
    settle_under(result, result.garment_mesh)
    result.timings["garment_s"] = time.perf_counter() - t


def skirt_band(scan: ScanData, settings: RegistrationSettings, on_scan_mesh: bool, band=DETECT, body=None,
               params: BodyParams | None = None):
    """The detected skirt or dress of ``scan`` (``garments.SkirtBand``) or None: none, the
    garment followed like any surface, or no scan mesh to cut it from; ``band`` the fit's own
    detection (``DETECT``: detect it here). A tight skirt on a body (posed by ``params``) whose
    thighs are not upright is none (``garments.upright_thighs``: a crouch)."""
    if settings.garment == "follow" or not on_scan_mesh:
        return None
    band = detect_skirt(scan.vertices, scan.faces) if band is DETECT else band
    if band is not None and getattr(band, "tight", False) and body is not None and \
            not upright_thighs(body, params):
        return None
    return band


def learned_stages(settings: RegistrationSettings, completer: Completer | None) -> tuple:
    """(the completer ``settings`` name, or ``completer`` itself; the refiner, or None): a
    missing or bad weights file fails here, in one line, before any work."""
    from .learned import make_completer, make_refiner

    completer = completer or make_completer(settings.completion, settings.completion.weights)
    refiner = make_refiner(settings.refine_weights) if settings.refine_iterations > 0 else None
    return completer, refiner


def with_texture(result: RegistrationResult, scan: ScanData, source: str, resolution: int | None,
                 progress: Progress | None) -> Registered:
    """The result with its texture being made in the texture thread (None: no texture), after
    the layout work queued there before (never two jobs at once on one scan)."""
    if not resolution:
        return Registered(result, None, source)
    if progress:
        progress(0.92, "texturing")
    st = result.subtemplate

    def make_texture() -> np.ndarray:
        t = time.perf_counter()
        texture, _, _ = texture_from_scan(result.posed_vertices, st.faces, st.corner_uvs, scan, int(resolution),
                                          laplacian=st.laplacian)
        result.timings["texture_s"] = time.perf_counter() - t
        return texture

    return Registered(result, None, source, pending=TEXTURE_THREAD.submit(make_texture))


def index_builds_since(before: dict[str, int]) -> dict[str, int]:
    """Acceleration structures built since ``before`` (a ``targets.index_builds()`` copy), by
    kind: embree_bvh (scan ray casting), scan_kdtree (k-d trees of scan points: the fit's
    samples, the texture lookup's fallback), closest_point_index (exact distances: metrics,
    fit check; these index the reference / result / fitted body as well as the scan)."""
    now = index_builds()
    return {k: now[k] - before.get(k, 0) for k in sorted(now) if now[k] - before.get(k, 0)}


METRIC_SAMPLES = {"full": 50_000, "fast": 10_000, "none": None}  # the ``metrics`` setting: samples each way


def build_report(result: RegistrationResult, scan_faces: int, reference: tuple[np.ndarray, np.ndarray],
                 reference_name: str, frame: ScanFrame | None = None, n_points: int | None = 50_000,
                 repairs: list[str] | None = None, index_builds_before: dict[str, int] | None = None,
                 reference_index=None) -> dict:
    """report.json content: sizes, timings, metrics against ``reference`` (V, F) from
    ``n_points`` exact samples each way (None: no distances, the rest kept; ``reference_index``:
    its exact index if the run has one, e.g. the scan's, built by the follow step); ``repairs``:
    what was fixed on the scan (``ScanData.repairs``); with ``index_builds_before``
    (``targets.index_builds()`` at the start of the run) also ``scan_index_builds``, the
    acceleration structures the run built (metrics included)."""
    st = result.subtemplate
    t_metrics = time.perf_counter()
    if n_points:
        m = metrics.registration_metrics(result.posed_vertices, st.faces, reference[0], reference[1],
                                         result.hole_mask, n_points=n_points, gt_index=reference_index)
        distances = {k: m[k] for k in ("p2s_cm", "p2s_over_3cm_fraction", "p2s_result_to_gt_cm", "chamfer_cm",
                                       "chamfer_cm_outside_holes")}
    else:
        m, distances = metrics.mesh_quality(result.posed_vertices, st.faces), {}
    template_quality = metrics.mesh_quality(result.template_posed, st.faces)
    result.timings["metrics_s"] = time.perf_counter() - t_metrics
    report = {
        "format": REPORT_FORMAT, "version": REPORT_VERSION,
        "body_model": st.body.name,
        "uv_source": st.body.uv_source,
        "template_vertices": int(st.n_vertices),
        "template_faces": int(len(st.faces)),
        "scan_faces": int(scan_faces),
        "timings": {k: round(float(v), 4) for k, v in result.timings.items()},
        "sns_timings": {k: round(float(v), 4) for k, v in result.sns_timings.items()},
        "metrics_reference": reference_name if n_points else None,
        "metrics_samples": n_points or 0,
        "metrics": {
            **distances, "g_avg": m["g_avg"], "theta_lt30_pct": m["theta_lt30_pct"],
            "hole_fraction": float(result.hole_fraction),
            "distortion": metrics.distortion_fraction(result.template_posed, result.posed_vertices, st.faces,
                                                      st.face_edges),
        },
        "template_quality": template_quality,
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }
    if index_builds_before is not None:
        report["scan_index_builds"] = index_builds_since(index_builds_before)
    if frame is not None:
        report["scan_frame"] = {"units": frame.units, "up": frame.up, "notes": frame.notes}
    if result.refit:
        report["refit"] = result.refit
    report["completion"] = {"completer": result.completer, "refiner": result.refiner,
                            "refine_iterations": int(result.refine_iterations)}
    if result.parts:
        report["parts"] = parts_report(result.parts)
    if result.follow:
        report["follow"] = dict(result.follow)
    if n_points:
        t_artefacts = time.perf_counter()
        report["artefacts"] = artefacts_report(result, reference)
        report["timings"]["artefacts_s"] = round(time.perf_counter() - t_artefacts, 4)
    if result.garment:
        report["garment"] = garment_record(result)
    if repairs is not None:
        report["scan_repairs"] = list(repairs)
    return report


def garment_record(result: RegistrationResult) -> dict:
    """report.json's "garment" block: what was detected, where the legs under it came from and
    whether the garment was kept as a mesh on the rig (its size)."""
    mesh = getattr(result, "garment_mesh", None)
    block = {"detected": result.garment, "legs": "body model under the garment (holes completed)",
             "kept_as_mesh": mesh is not None}
    if mesh is not None:
        block.update(mesh.record())
    return block
def parts_report(parts: dict) -> dict:
    """report.json's "parts": per part label "scan" or "template", why, and the evidence
    (``core.registration.parts``: coverage, noise_mm, culled, distance_mm); a kept foot whose shoe
    the scan leaves open at the floor also its sole's plane and vertices (``soles.py``: sole_z m,
    sole_vertices)."""
    keys = ("source", "why", "coverage", "noise_mm", "culled", "distance_mm")
    return {label: {k: (None if isinstance(v.get(k), float) and not np.isfinite(v[k]) else v.get(k))
                    for k in keys + tuple(k for k in ("sole_z", "sole_vertices") if k in v)}
            for label, v in parts.items()}


def artefacts_report(result: RegistrationResult, reference: tuple[np.ndarray, np.ndarray]) -> dict:
    """report.json's "artefacts": the result's roughness against the reference's at
    the same places (``core.metrics.artefacts``), overall and on the sampled / completed seam."""
    from ..core.metrics.artefacts import artefact_figure, seam_band

    st = result.subtemplate
    return artefact_figure(result.posed_vertices, st.faces, reference[0], reference[1], n_centres=2000,
                           seam=seam_band(result.completed_mask, st.adjacency))


def fit_report(fit) -> dict:
    lm = fit.details.get("landmarks", {})
    return {"score": round(float(fit.score), 3), "warnings": list(fit.warnings),
            "frame": {"units": fit.frame.units, "up": fit.frame.up, "scale": fit.frame.scale},
            "landmarks": {"method": lm.get("method", "geometric"), "count": len(lm.get("points", {}))},
            "hand_closure": fit.details.get("hand_closure", {}),
            "hand_turns": fit.details.get("hand_turns", {}),
            "hand_placed": fit.details.get("hand_placed", {}),
            "timings": {k: round(float(v), 3) for k, v in fit.timings.items()}}
