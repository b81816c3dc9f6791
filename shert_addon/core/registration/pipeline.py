"""The registration pipeline: posed sub-template -> SNS -> completion -> result.

One function, ``Registrar.register``, used by the command line, the Blender operators
and batch workers alike. The target surface and the completer are injected objects
(``targets.Target``: a mesh, an SDF grid, a callable SDF; ``completion.Completer``).
Inputs and outputs are arrays (metres, Z up).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ..body import lbs
from .follow import FollowSettings
from .completion import (ClassicalCompleter, CompletionInput, CompletionSettings, Completer, fill_constraints, part_mask,
                         repair_shards)
from . import parts as part_rules
from . import soles as sole_rules
from ..metrics.measures import hole_fraction
from ..mesh_ops import vertex_areas, vertex_normals
from ..inputs.params import BodyParams
from ..inputs.scan_checks import ScanError
from .sns import SNSSettings, SNSTemplate, run_sns
from .subtemplate import SubTemplate
from .targets import Target

DEFAULT_T_CONNECT = SNSSettings.t_connect
#: metres: a vertex the shard repair moved farther than this is filled, not sampled (a hole);
#: within it, it stays as near the scan as the follow step's ``on_scan`` counts as sampled
REPAIRED_M = 0.002

Progress = Callable[[float, str], None]


class RegistrationError(ValueError):
    """Registration cannot produce a usable result (message says what to fix)."""


class CoverageError(RegistrationError):
    """SNS found too little of the scan around the body. ``covered`` (0..1): the share of the
    body surface sampled; ``cause``: what to check, chosen by the caller (given parameters by
    default; ``fitted`` says the body came from a fit here). A non-default ``t_connect`` that
    culled most of the samples is named instead."""

    def __init__(self, covered: float, allowed: float, t_connect: int | None = None, culled: float = 0.0):
        self.covered, self.allowed, self.t_connect, self.culled = covered, allowed, t_connect, culled
        super().__init__(self.explain())

    def explain(self, cause: str = "check that the body parameters match the scan's pose, position and scale"
                ) -> str:
        head = (f"the scan covers only {100 * self.covered:.0f}% of the body surface (holes {100 * (1 - self.covered):.0f}"
                f"% > {100 * self.allowed:.0f}% allowed)")
        if self.t_connect is not None and self.culled > 0.5:
            return (f"{head}: --t-connect {self.t_connect} dropped {100 * self.culled:.0f}% of the sampled faces "
                    f"(pieces under {self.t_connect} faces are culled); lower it (default {DEFAULT_T_CONNECT})")
        return f"{head}: {cause}"


@dataclass
class RegistrationSettings:
    """SNS and completion settings, the refusal threshold on uncovered surface, and what a
    detected skirt or dress does (``garment``)."""

    sns: SNSSettings = field(default_factory=SNSSettings)
    completion: CompletionSettings = field(default_factory=CompletionSettings)
    max_hole_fraction: float = 0.6
    garment: str = "garment"  # a detected skirt: legs under it from the body model and the skirt kept as a garment
    # mesh ("garment", core/registration/garment_mesh.py) or dropped ("template"), or "follow" it (garments.py)
    refit_rounds: int = 0  # fit <-> SNS alternation rounds (core.registration.rounds.alternate)
    # the rounds are skipped when the first SNS already covers at least this share of the body's
    # surface (the fit matches the scan; docs/benchmarks.md "Issue 15, third pass"); None: always run
    refit_skip_coverage: float | None = 0.9
    refine_iterations: int = 0  # learned refinement passes after completion (paper stage 4; 0 = off)
    refine_weights: str | None = None  # the refinement network's weights (None: the shipped ones)
    follow: FollowSettings = field(default_factory=FollowSettings)  # the final follow step (follow.py)
    # the parts kept from the scan (shoes, fists, hats) cast again with culling fit for them (parts.py); None: off
    resample_parts: part_rules.PartResample | None = field(default_factory=part_rules.PartResample)
    # a kept shoe cut off at the scan's floor gets a flat sole on it (soles.py); None: off
    soles: sole_rules.SoleSettings | None = field(default_factory=sole_rules.SoleSettings)


@dataclass
class RegistrationResult:
    """The registered mesh in the sub-template's topology (N vertices, M faces).

    posed_vertices (N, 3): on the scan, in the scan's pose; rest_vertices (N, 3): the same
    surface unposed by inverse LBS (what a Blender mesh bound to the armature stores);
    displacement (N,) metres along the posed template normal (its normal component where a
    vertex moved along another direction: a kept shoe's smoothed normal, the follow step,
    refinement; a flat sole's vertices, moved in 3-D: ``soles.py``); hole_mask (N,) SNS holes and the vertices the shard repair moved more than
    ``REPAIRED_M``; completed_mask (N,) vertices whose displacement came from completion,
    template replacement or that repair; hole_fraction: share of template surface area in
    ``hole_mask``.
    """

    subtemplate: SubTemplate
    params: BodyParams
    posed_vertices: np.ndarray
    rest_vertices: np.ndarray
    template_posed: np.ndarray
    displacement: np.ndarray
    hole_mask: np.ndarray
    completed_mask: np.ndarray
    hole_fraction: float
    timings: dict[str, float]
    sns_timings: dict[str, float] = field(default_factory=dict)
    garment: str | None = None  # set by the caller when a detected garment hid template parts
    refit: list[dict] = field(default_factory=list)  # fit <-> SNS rounds run after this SNS (services.registration)
    completer: str | None = None  # which completer ran ("biharmonic", "harmonic", "learned"), set by the caller
    refiner: str | None = None  # which refinement ran after completion (None: none)
    refine_iterations: int = 0  # how many refinement passes ran (refine_result)
    excluded: np.ndarray | None = None  # (N,) bool vertices ``register`` was told not to sample (``exclude``)
    garment_mesh: object = None  # a kept skirt or dress (``garment_mesh.GarmentMesh``), set by the caller
    parts: dict = field(default_factory=dict)  # per part label: "scan" / "template" and the evidence (parts.py)
    template_mask: np.ndarray | None = None  # (N,) bool vertices of the parts taken from the template
    follow: dict = field(default_factory=dict)  # the final follow step's figures (follow.py), when it ran

    @property
    def faces(self) -> np.ndarray:
        return self.subtemplate.faces

    def completed(self, progress: Progress | None = None) -> "RegistrationResult":
        """Itself (a ``SampledPass`` completes on this call)."""
        return self

    def refit_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(base-mesh vertices (P,) SNS sampled and completion left, their positions (P, 3),
        the posed template's normals there (P, 3)): what a fit <-> SNS round refits to."""
        n0 = self.subtemplate.body.n_vertices
        pairs = np.flatnonzero(~self.completed_mask[:n0])
        return pairs, self.posed_vertices[pairs], self.subtemplate.normals(self.template_posed)[:n0][pairs]

    def hole_mask_uv(self, resolution: int = 1024) -> np.ndarray:
        """(R, R) bool: the SNS hole mask rasterised in the body's UV layout (row 0 = top)."""
        from ..texture.uvmap import UVRaster, rasterize_vertex_mask

        raster = UVRaster.from_uvs(self.subtemplate.corner_uvs, resolution)
        return rasterize_vertex_mask(self.hole_mask, self.faces, raster)


def check_scale(scan_vertices: np.ndarray, body_height: float) -> None:
    """Refuse a scan at another scale than the body (e.g. cm in a metre scene)."""
    h = float(np.ptp(scan_vertices, axis=0).max())
    ratio = h / max(body_height, 1e-9)
    if ratio <= 0.3 and h >= 0.05:
        raise ScanError(f"the scan is only {h:.2f} m tall, the body {body_height:.2f} m: a partial scan this small "
                        "(under a third of the body) cannot be registered; SHERT needs at least the upper body")
    if not 0.3 < ratio < 3.0:
        raise ScanError(f"the scan is {h:.3g} units tall but the body {body_height:.3g}: they use other units; "
                        "pass --units (or scale the scan) so both are in metres, then fit the body to it")


def check_params(params: BodyParams) -> None:
    """RegistrationError unless shape, rotations and translation are all finite numbers."""
    for name, value in (("shape", params.shape), ("rotations", params.pose.rotations),
                        ("translation", params.pose.translation)):
        if not np.isfinite(np.asarray(value, dtype=np.float64)).all():
            raise RegistrationError(f"the body parameters' {name} contain NaN or infinite values: "
                                    "load or fit valid parameters")


class Registrar:
    """Registers targets to one sub-template; keeps per-template precomputation between
    targets. ``completer`` fills SNS holes (default: the classical fill of
    ``settings.completion``); each ``register`` call takes its target."""

    def __init__(self, subtemplate: SubTemplate, settings: RegistrationSettings | None = None,
                 completer: Completer | None = None):
        self.subtemplate = subtemplate
        self.settings = settings or RegistrationSettings()
        self.completer = completer or ClassicalCompleter(self.settings.completion)
        self._sns_template: SNSTemplate | None = None
        self._star_key = None

    def _star(self, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        st = self.subtemplate
        star = st.pose(shape, st.body.star_pose(shape)).vertices
        return star, vertex_normals(star, st.faces)

    def _decide_parts(self, sns, posed_vertices: np.ndarray) -> dict:
        """Per part label: "scan" or "template" and its evidence (``parts.decide_parts``)."""
        st = self.subtemplate
        auto, forced = part_rules.forced_labels(tuple(self.settings.completion.replace))
        evidence = part_rules.part_evidence(sns.displacement, sns.vertex_valid, sns.hit, st.vertex_part,
                                            st.body.part_labels, vertex_areas(posed_vertices, st.faces),
                                            st.adjacency)
        return part_rules.decide_parts(evidence, forced, auto)

    def _resample_parts(self, target: Target, posed_vertices, normals, height: float, exclude, sns, decision,
                        recast=None):
        """``parts.resample_kept_parts`` on this registration: SNS cast again on the kept parts
        (along ``normals``; ``recast``: the vertices whose normals were smoothed)."""
        st = self.subtemplate

        def run(on, overrides):
            cast = on if exclude is None else on & ~np.asarray(exclude, bool)
            posed = posed_vertices if recast is None else posed_vertices.copy()  # a copy: the template takes
            again = run_sns(target, posed, normals, faces=st.faces,  # these normals (set_posed)
                            settings=replace(self.settings.sns, **overrides), height=height,
                            template=self._sns_template, cast_mask=cast)
            return again.displacement, again.vertex_valid

        return part_rules.resample_kept_parts(run, decision, st.vertex_part, st.body.part_labels, sns.displacement,
                                              sns.vertex_valid, st.adjacency, self.settings.resample_parts, recast)

    def _with_parts_resampled(self, target: Target, posed_vertices, normals, height: float, exclude, sns, decision):
        """(``sns`` with the kept parts cast again (``_resample_parts``), the normals the pass places
        its vertices along (the kept feet's smoothed), the vertices with smoothed normals); the
        count per part in ``decision``."""
        st, s = self.subtemplate, self.settings.resample_parts
        smooth = part_rules.kept_smooth_mask(decision, st.vertex_part, st.body.part_labels, s)
        if smooth.any():
            normals = part_rules.smoothed_normals(posed_vertices, normals, st.adjacency, smooth, s.smooth_scale_m)
        sampled_d, sampled, resampled = self._resample_parts(target, posed_vertices, normals, height, exclude,
                                                             sns, decision, smooth if smooth.any() else None)
        for label, count in resampled.items():
            decision[label]["resampled"] = count
        if smooth.any():  # the smoothed parts decided again on the samples they now hold (parts.redecide_recast)
            areas = vertex_areas(posed_vertices, st.faces)
            smooth &= ~part_rules.redecide_recast(decision, sampled_d, sampled, st.vertex_part, st.body.part_labels,
                                                  areas, st.adjacency, s)
        positions = np.where(sampled[:, None], posed_vertices + sampled_d[:, None] * normals, posed_vertices)
        sns = replace(sns, positions=positions, displacement=sampled_d, vertex_valid=sampled, hole_mask=~sampled)
        return sns, normals, (smooth if smooth.any() else None)

    def register(self, target: Target, params: BodyParams, progress: Progress | None = None,
                 exclude: np.ndarray | None = None) -> RegistrationResult:
        """Register ``target`` (a ``targets.Target`` in metres, Z up, aligned with the body
        posed by ``params``; e.g. ``MeshTarget(V, F)`` or ``ScanData.target``). ``exclude``
        (N,) bool: sub-template vertices not sampled (holes for completion: legs under a
        skirt, regions a user masked)."""
        return self.sample(target, params, progress, exclude).completed(progress)

    def sample(self, target: Target, params: BodyParams, progress: Progress | None = None,
               exclude: np.ndarray | None = None) -> "SampledPass":
        """The first half of ``register``: the posed sub-template, SNS, the hole fraction (a
        CoverageError when too little is covered) and the parts' decision; ``completed()`` on
        the returned pass does the rest (the fill, the shard repair, the unpose)."""
        report = progress or (lambda f, m: None)
        check_params(params)
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        st = self.subtemplate
        report(0.05, "posing the sub-template")
        t = time.perf_counter()
        posed = st.pose(params.shape, params.pose)
        normals = vertex_normals(posed.vertices, st.faces)
        key = (tuple(np.round(params.shape, 9)),)
        if self._sns_template is None or self._star_key != key:
            star, star_normals = self._star(params.shape)
            self._sns_template = SNSTemplate(st.faces, star, star_normals, adjacency=st.face_adjacency)
            self._star_key = key
        timings["template_s"] = time.perf_counter() - t

        report(0.2, "SNS: casting rays onto the scan")
        t = time.perf_counter()
        height = float(np.ptp(posed.rest_vertices[:, 2]))
        sns = run_sns(target, posed.vertices, normals, faces=st.faces, settings=self.settings.sns,
                      height=height, template=self._sns_template,
                      cast_mask=None if exclude is None else ~np.asarray(exclude, bool))
        timings["sns_s"] = time.perf_counter() - t
        fraction = hole_fraction(sns.hole_mask, posed.vertices, st.faces)
        if fraction > self.settings.max_hole_fraction:
            t_connect = self.settings.sns.t_connect
            raise CoverageError(1 - fraction, self.settings.max_hole_fraction,
                                None if t_connect == DEFAULT_T_CONNECT else t_connect, sns.culled_by_size)
        decision = self._decide_parts(sns, posed.vertices)
        smooth, template_normals = None, normals
        if self.settings.resample_parts is not None:
            t = time.perf_counter()
            sns, normals, smooth = self._with_parts_resampled(target, posed.vertices, normals, height, exclude, sns,
                                                              decision)
            fraction = hole_fraction(sns.hole_mask, posed.vertices, st.faces)
            timings["resample_parts_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t_start
        return SampledPass(self, self._sns_template, params, posed, normals, sns, fraction, decision,
                           None if exclude is None else np.asarray(exclude, bool), timings, smoothed=smooth,
                           template_normals=template_normals,
                           soles=self._sole_planes(target, sns, decision, template_normals))

    def _sole_planes(self, target: Target, sns, decision: dict, template_normals: np.ndarray) -> dict[str, float]:
        """{kept foot label: the z of the plane its cut shoe stands on} (``soles.sole_plane``; a
        foot whose sole the scan saw (``soles.sole_seen``), a target without vertices, an SDF, or
        soles off: none)."""
        st, s = self.subtemplate, self.settings.soles
        scan = getattr(target, "vertices", None)
        feet = [k for k in ("foot.L", "foot.R") if decision.get(k, {}).get("source") == "scan"
                and k in st.body.part_labels]
        if s is None or scan is None or not feet:
            return {}
        from scipy.spatial import cKDTree

        tree, out = cKDTree(scan), {}
        for k in feet:
            foot = st.vertex_part == st.body.part_labels.index(k)
            if sole_rules.sole_seen(sns.vertex_valid, foot, template_normals, s):
                continue
            plane = sole_rules.sole_plane(scan, sns.positions[sns.vertex_valid & foot], s, tree)
            if plane is not None:
                out[k] = plane
                decision[k]["sole_z"] = round(plane, 4)
        return out

    def _flat_soles(self, p: "SampledPass", final: np.ndarray, completed: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
        """(positions (N, 3), (N,) bool the vertices moved) with the completed soles of the
        pass's cut shoes flat on their planes (``soles.flatten_sole``). The SNS samples stay
        fixed, a shard the repair refilled among them too (freed, a bare toe's shards spread
        into spikes over the floor: docs/benchmarks.md "Issue 23, fifth pass")."""
        st = self.subtemplate
        moved = np.zeros(len(final), bool)
        for label, plane in p.soles.items():
            foot = st.vertex_part == st.body.part_labels.index(label)
            before = final
            final, on = sole_rules.flatten_sole(final, p.posed.vertices, p.template_normals, p.sns.vertex_valid, foot,
                                                completed, plane, st.laplacian, st.adjacency, self.settings.soles)
            moved |= np.any(np.abs(final - before) > 1e-9, axis=1)
            p.parts[label]["sole_vertices"] = int(on.sum())
        return final, moved

    def _complete(self, p: "SampledPass", progress: Progress | None = None) -> RegistrationResult:
        """The second half of ``register`` on a pass of ``sample``."""
        report = progress or (lambda f, m: None)
        t_start = time.perf_counter()
        timings = dict(p.timings)
        st, sns, posed, normals, sns_template = self.subtemplate, p.sns, p.posed, p.normals, p.sns_template
        report(0.5, "completing holes")
        t = time.perf_counter()
        template_mask = p.template_mask
        displacement = self.completer.complete(p.completion_input())
        completed = sns.hole_mask | (np.abs(displacement - sns.displacement) > 1e-6)
        timings["completion_s"] = time.perf_counter() - t
        holes, fraction = sns.hole_mask, p.hole_fraction
        if self.settings.sns.t_stretch is not None:
            t = time.perf_counter()
            longest_sq = sns_template.posed_geom.longest_sq
            if p.smoothed is not None:  # a kept shoe's faces: folds and gross stretch only (parts.PartResample)
                rs = self.settings.resample_parts
                loose = p.smoothed if rs.stretch_holes else p.smoothed & ~sns.hole_mask
                longest_sq = part_rules.stretch_allowance(longest_sq, st.faces, loose,
                                                          rs.smooth_stretch / self.settings.sns.t_stretch,
                                                          every=not rs.stretch_holes)
            filled = displacement
            displacement, _ = repair_shards(displacement, posed.vertices, normals, sns_template.faces_t,
                                            sns_template.adjacency.pairs, longest_sq,
                                            sns_template.posed_pair_cos, st.laplacian, st.adjacency,
                                            self.settings.sns.t_stretch, movable=~template_mask)
            # a repaired shard is filled, not sampled (as SNS's own shard test makes it a hole): the kept
            # parts' second cast leaves its shards to this repair (docs/benchmarks.md "Issue 23, fourth pass")
            repaired = np.abs(displacement - filled) > REPAIRED_M
            if repaired.any():
                completed = completed | repaired
                holes = holes | repaired
                fraction = hole_fraction(holes, posed.vertices, st.faces)
            timings["repair_shards_s"] = time.perf_counter() - t

        report(0.85, "unposing the result")
        t = time.perf_counter()
        final = posed.vertices + displacement[:, None] * normals
        final, sole = self._flat_soles(p, final, completed)
        if p.smoothed is not None or sole.any():  # the kept feet moved along smoothed normals, the soles in 3-D:
            moved = sole if p.smoothed is None else p.smoothed | sole  # keep the normal component
            displacement = np.where(moved, np.einsum("ij,ij->i", final - posed.vertices, p.template_normals),
                                    displacement)
        rest = lbs.unskin_vertices(final, st.skin_indices, st.skin_weights, posed.skinning)
        timings["unpose_s"] = time.perf_counter() - t
        timings["total_s"] = timings["total_s"] + time.perf_counter() - t_start
        report(1.0, "registered")
        result = RegistrationResult(st, p.params, final, rest, posed.vertices, displacement, holes, completed,
                                    fraction, timings, dict(sns.timings), excluded=p.excluded,
                                    parts=p.parts, template_mask=template_mask)
        result.garment = p.garment
        return result


@dataclass
class SampledPass:
    """One registration before its completion (``Registrar.sample``): the posed sub-template
    ``posed`` and its vertex ``normals`` (N, 3), the SNS result, the hole fraction, the parts'
    decision, the excluded vertices and the seconds so far. ``completed()`` gives the
    RegistrationResult (made once); ``refit_pairs()`` what a fit <-> SNS round refits to, from
    the SNS hits alone (no fill is solved for a pass a round replaces)."""

    registrar: Registrar
    sns_template: SNSTemplate
    params: BodyParams
    posed: object
    normals: np.ndarray
    sns: object
    hole_fraction: float
    parts: dict
    excluded: np.ndarray | None
    timings: dict[str, float]
    garment: str | None = None
    smoothed: np.ndarray | None = None  # (N,) bool kept-part vertices placed along smoothed normals (parts.py)
    template_normals: np.ndarray | None = None  # (N, 3) the posed template's normals (``normals`` but the smoothed)
    soles: dict = field(default_factory=dict)  # {kept foot label: z of its cut shoe's floor} (soles.py)
    _result: RegistrationResult | None = None

    @property
    def subtemplate(self) -> SubTemplate:
        return self.registrar.subtemplate

    @property
    def template_mask(self) -> np.ndarray:
        """(N,) bool vertices of the parts the decision takes from the template."""
        st = self.registrar.subtemplate
        return part_mask(st.vertex_part, st.body.part_labels, part_rules.template_labels(self.parts))

    def completion_input(self) -> CompletionInput:
        st, sns = self.registrar.subtemplate, self.sns
        return CompletionInput(st.faces, st.corner_uvs, self.sns_template.star_vertices,
                               self.sns_template.star_normals, sns.displacement, sns.vertex_valid, st.vertex_part,
                               st.body.part_labels, st.laplacian, st.adjacency,
                               replace=part_rules.template_labels(self.parts))

    def completed(self, progress: Progress | None = None) -> RegistrationResult:
        if self._result is None:
            self._result = self.registrar._complete(self, progress)
        return self._result

    def refit_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(body vertex indices (P,), their points on the scan (P, 3), the posed normals (P, 3)):
        the base-mesh vertices the classical fill keeps (``fill_constraints``: sampled, off the
        holes' dilated rims and the template parts' blend bands: the pairs of the completed
        result) at their SNS hits (a shard's vertices too, which the completed result has
        repaired: docs/benchmarks.md "Issue 26, third pass" measured both)."""
        reg, sns = self.registrar, self.sns
        st = reg.subtemplate
        n0 = st.body.n_vertices
        _, fixed, replaced = fill_constraints(self.completion_input(), reg.settings.completion)
        keep = fixed & ~replaced & ~sns.hole_mask
        pairs = np.flatnonzero(keep[:n0])
        points = self.posed.vertices[pairs] + sns.displacement[pairs, None] * self.normals[pairs]
        return pairs, points, self.template_normals[pairs]


def refine_result(result: RegistrationResult, refiner, target, colors: np.ndarray | None, iterations: int,
                  name: str | None = None, keep: np.ndarray | None = None,
                  max_stretch: float | None = SNSSettings.t_stretch) -> RegistrationResult:
    """Run ``refiner`` (a ``core.learned.refine_maps.Refiner``, e.g. ``LearnedRefiner``:
    ``refine(positions, context, target, colors, iterations)``) on the completed result, in
    place: posed and rest vertices, the displacement (now the offset along the template
    normal), ``refiner`` / ``refine_iterations`` and the stage's time ``refine_s``.
    ``target``: a ``targets.MeshTarget`` of the scan (its front / back renders are the
    network's image input); ``colors`` (S, >=3) 0..1 per scan vertex or None. ``keep`` (N,)
    bool: vertices that keep their position (the legs under a detected skirt, which come from
    the body model; ``result.excluded`` for the caller), blended into the refined surface
    over three rings. ``max_stretch``: what the refiner moved passes the same shard test and
    repair as SNS (``repair_shards`` with ``SNSSettings.t_stretch``; None: no repair), so the
    stage cannot bring back the shards the registration removed; ``timings["refine_shard_faces"]``
    counts the shard faces it found (before the repair)."""
    from .completion import smooth_fill
    from ..learned.refine_maps import make_context
    from ..mesh_ops import dilate_vertex_mask

    if iterations <= 0:
        return result
    t = time.perf_counter()
    st = result.subtemplate
    context = make_context(st, result.template_posed)
    final = refiner.refine(result.posed_vertices, context, target, colors, int(iterations))
    keep = np.zeros(st.n_vertices, bool) if keep is None else np.asarray(keep, bool)
    if np.any(keep):
        ring = dilate_vertex_mask(keep, st.adjacency, 3) & ~keep
        weight = np.clip(smooth_fill(st.laplacian, keep.astype(np.float64), ~ring), 0.0, 1.0)[:, None]
        final = weight * result.posed_vertices + (1.0 - weight) * final
    if max_stretch is not None:
        final, found = refined_without_shards(st, result.template_posed, result.posed_vertices, final,
                                              context.template_normals, max_stretch, ~keep)
        result.timings["refine_shard_faces"] = found
    result.displacement = np.einsum("ij,ij->i", final - result.template_posed, context.template_normals)
    result.posed_vertices = final
    result.rest_vertices = st.unpose(final, result.params.shape, result.params.pose)
    result.refiner, result.refine_iterations = name or getattr(refiner, "name", type(refiner).__name__), int(iterations)
    result.timings["refine_s"] = time.perf_counter() - t
    return result


def refined_without_shards(st: SubTemplate, template: np.ndarray, before: np.ndarray, final: np.ndarray,
                           normals: np.ndarray, max_stretch: float = SNSSettings.t_stretch,
                           movable: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """(the refined surface ``final`` (N, 3) with its shards sent through ``repair_shards``, the
    number of shard faces found first). Shards are tested against the posed ``template`` (N,
    3), as in SNS. What the refiner moved is split into a tangential part and an offset d
    along the template ``normals`` (N, 3) from ``before`` (the registration it refined, which
    has no shards); the repair works on d, so it fills a shard's offset from its neighbours'
    and, where that is not enough, shrinks it back toward ``before`` (``movable`` (N,) bool:
    which vertices it may change). A shard it leaves (one the tangential part made) loses that
    part on its vertices and three rings around them, and is repaired again; what is still
    left takes the registration's surface back (two rings around it, blended over three)."""
    from .completion import smooth_fill
    from ..mesh_ops import dilate_vertex_mask, face_geometry_columns, grow_vertex_set, shard_mask

    tpl = SNSTemplate(st.faces, template, normals, template, normals, adjacency=st.face_adjacency)
    pairs = tpl.adjacency.pairs

    def shards(v):
        with np.errstate(invalid="ignore"):
            n, sq = face_geometry_columns(v, tpl.faces_t)
            return shard_mask(tpl.posed_geom.longest_sq, tpl.posed_pair_cos, n, sq, pairs, max_stretch)

    found = int(shards(final).sum())
    if not found:
        return final, 0
    d = np.einsum("ij,ij->i", final - before, normals)
    base = final - d[:, None] * normals  # the registration + the refiner's tangential move
    for attempt in range(2):
        d, left = repair_shards(d, base, normals, tpl.faces_t, pairs, tpl.posed_geom.longest_sq,
                                tpl.posed_pair_cos, st.laplacian, st.adjacency, max_stretch, movable=movable)
        final = base + d[:, None] * normals
        if not left or attempt:
            break
        near = grow_vertex_set(np.unique(st.faces[shards(final)]), st.adjacency, 3)
        base[near] = before[near]
    left = shards(final)
    if left.any():  # the last resort: the registration itself around what is left, blended over three rings
        stuck = np.zeros(len(final), bool)
        stuck[grow_vertex_set(np.unique(st.faces[left]), st.adjacency, 2)] = True
        ring = dilate_vertex_mask(stuck, st.adjacency, 3) & ~stuck
        weight = np.clip(smooth_fill(st.laplacian, stuck.astype(np.float64), ~ring), 0.0, 1.0)[:, None]
        final = weight * before + (1.0 - weight) * final
    return final, found
