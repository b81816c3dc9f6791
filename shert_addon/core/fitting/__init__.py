"""Automatic body fitting: raw scan mesh -> body shape, pose, orientation, translation.

``fit_body(scan_vertices, scan_faces, body)`` returns a ``FitResult`` whose params live
in the normalised scan frame (metres, Z up; ``result.frame.apply(raw)`` gives it).
Non-people (cubes, planes, point clouds, several people) raise ``FitError``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..body.base import BodyModel, Pose
from ..body.lbs import matrix_to_rotvec, rotvec_to_matrix
from ..inputs.params import BodyParams
from ..inputs.scan_checks import ScanFrame
from .hand_place import place_hands
from .hands import fit_hand_closure
from .initialise import FitError, PreparedScan, hypotheses, prepare
from .limbs import KEYPOINT_DISAGREE_M, arm_bones, check_forearms
from .optimise import FitState, Objective, StageSettings
from .quality import assess
from .diff_body import DiffBody
from .pose.blas_threads import single_blas_thread

Progress = Callable[[float, str], None]
_DIFF_BODIES: dict[int, DiffBody] = {}


@dataclass
class FitResult:
    """params: BodyParams in the normalised scan frame; frame: raw -> normalised; score:
    robust mean scan-to-body distance (cm) plus penalties (lower is better, < ~1.5 good);
    warnings: what to check; timings: seconds per stage; details: per-part figures."""

    params: BodyParams
    frame: ScanFrame
    score: float
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    details: dict = field(default_factory=dict)


def diff_body(body: BodyModel) -> DiffBody:
    """Cached differentiable evaluator of ``body`` (``diff_body.DiffBody``)."""
    key = id(body)
    if key not in _DIFF_BODIES or _DIFF_BODIES[key].body is not body:
        _DIFF_BODIES[key] = DiffBody(body)
    return _DIFF_BODIES[key]


def state_to_params(body: BodyModel, state: FitState) -> BodyParams:
    """Fold the global rotation/translation into the root bone's pose (Blender convention)."""
    shape = np.asarray(state.shape, dtype=np.float64)
    rest_root = body.rest_frames(shape)[int(np.flatnonzero(np.asarray(body.parents) < 0)[0])]
    rr, head = rest_root[:3, :3], rest_root[:3, 3]
    r = state.rotation()
    rotations = state.rotations.copy()
    root = int(np.flatnonzero(np.asarray(body.parents) < 0)[0])
    rotations[root] = matrix_to_rotvec(rr.T @ r @ rr)
    translation = r @ head + state.t - head
    return BodyParams(body.name, shape, Pose(rotations, translation))


def params_to_state(body: BodyModel, params: BodyParams, name: str = "current") -> FitState:
    """The inverse of ``state_to_params``: the root bone's rotation becomes the global
    rotation R0 (delta zero, root held at zero as the fit wants it) and the translation t."""
    shape = np.asarray(params.shape, dtype=np.float64)
    root = int(np.flatnonzero(np.asarray(body.parents) < 0)[0])
    rest_root = body.rest_frames(shape)[root]
    rr, head = rest_root[:3, :3], rest_root[:3, 3]
    rotations = np.asarray(params.pose.rotations, dtype=np.float64).copy()
    r = rr @ rotvec_to_matrix(rotations[root]) @ rr.T
    rotations[root] = 0.0
    t = np.asarray(params.pose.translation, dtype=np.float64) - r @ head + head
    return FitState(r, np.zeros(3), t, rotations, shape.copy(), name)


EDITED_WEIGHT = 10.0  # a landmark the user moved, against <= 1 for detections and untouched ones


def refit_body(scan_vertices, scan_faces, body: BodyModel, start: BodyParams, *,
               landmarks: dict | None = None, landmark_weights: dict | None = None,
               progress: Progress | None = None, seed: int = 0) -> FitResult:
    """Fit again from ``start`` (BodyParams in the scan's frame: metres, Z up, as a first
    fit returns them), e.g. after the user moved a landmark: no start hypotheses, no coarse
    stage, the fine stages only, with ``landmarks`` (bone name -> point (3,), same frame)
    weighted by ``landmark_weights`` (bone name -> weight; default 1; ``EDITED_WEIGHT`` for
    the ones the user edited). Returns a FitResult (identity frame); raises FitError. BLAS
    on one thread meanwhile, as ``fit_body``."""
    with single_blas_thread():
        return _refit(scan_vertices, scan_faces, body, start, landmarks, landmark_weights, progress, seed)


def _refit(scan_vertices, scan_faces, body, start, landmarks, landmark_weights, progress, seed) -> FitResult:
    report = progress or (lambda f, m: None)
    t0 = time.perf_counter()
    report(0.0, "checking the scan")
    scan = prepare(scan_vertices, scan_faces, "m", "Z", seed=seed)
    targets = _landmark_targets(body, landmarks, scan.frame) or {}
    weights = {body.bone_index(n): float(w) for n, w in (landmark_weights or {}).items() if n in (landmarks or {})}
    obj = Objective(diff_body(body), scan.points, scan.normals, partial=scan.partial, landmarks=targets or None,
                    seed=seed, landmark_weights=weights, tree=scan.point_tree)
    state = params_to_state(body, start)
    b2s_w = 0.25 if scan.partial else 0.5
    report(0.1, "refitting from the current pose")
    for k, (sigma, iters, n) in enumerate(((3.0, 40, 6000), (1.5, 50, 10000), (1.0, 30, 12000))):
        state = obj.run(state, StageSettings(iters=iters, n_points=n, sigma_cm=sigma, bones=1, shape=True,
                                             lr=0.6 if sigma < 2 else 1.0, b2s_weight=b2s_w,
                                             b2s_gate_cm=max(2.0 * sigma, 2.5), n_body=7000))
        report(0.1 + 0.25 * (k + 1), "refitting")
    params = state_to_params(body, state)
    score, warnings, details = assess(body, params, scan, state, [state])
    details["start"] = "refit"
    details["landmarks"] = {"method": "user", "notes": [], "points": {}, "confidence": {}}
    report(1.0, f"refitted (score {score:.2f})")
    return FitResult(params, scan.frame, score, scan.notes + warnings, {"total": time.perf_counter() - t0},
                     details)


def _landmark_targets(body, landmarks, frame: ScanFrame) -> dict[int, np.ndarray] | None:
    if not landmarks:
        return None
    out = {}
    for name, p in landmarks.items():
        if name not in body.bone_names:
            raise FitError(f"unknown landmark bone {name!r} for body model {body.name}")
        out[body.bone_index(name)] = frame.apply(np.asarray(p, dtype=np.float64).reshape(1, 3))[0]
    return out


def _facing_override(facing) -> tuple[float, ...] | None:
    """'auto' -> None (four facings square to the torso); else a direction the subject faces in the normalised frame
    ('-Y' (default front), '+X', '+Y', '-X') or an angle in degrees about up."""
    if facing in (None, "auto"):
        return None
    table = {"-Y": 0.0, "+X": 90.0, "+Y": 180.0, "-X": 270.0}
    if isinstance(facing, str) and facing.upper() in table:
        return (table[facing.upper()],)
    try:
        return (float(facing),)
    except (TypeError, ValueError):
        raise FitError(f"unknown facing {facing!r}: use auto, -Y, +X, +Y, -X or an angle in degrees") from None


def _diverse(states: list[FitState], k: int) -> list[FitState]:
    """The best state per facing (sorted), best k facings: keeps front and back contenders."""
    seen, out = set(), []
    for s in states:
        key = s.name.split(",")[0]
        if key not in seen:
            seen.add(key)
            out.append(s)
    return out[:k]


def fit_body(scan_vertices, scan_faces, body: BodyModel, *, units: str = "auto", up: str = "auto",
             facing="auto", landmarks: dict | None = None, progress: Progress | None = None,
             seed: int = 0, keypoints: str = "auto") -> FitResult:
    """Fit ``body`` to a raw scan (S, 3) / (T, 3). Returns a FitResult; raises FitError.

    ``keypoints``: landmarks detected on renders of the scan ("auto": when the detector's
    model files are found, "mediapipe", "none"; ``core.keypoints``) join ``landmarks`` (bone name ->
    point in the raw scan's coordinates, which win and weigh most) as a loss term and in
    ranking the starts. ``details["landmarks"]`` has them (normalised frame) and the path.
    BLAS runs on one thread meanwhile (``pose.blas_threads``: the fit's matrices are small)."""
    with single_blas_thread():
        return _fit(scan_vertices, scan_faces, body, units, up, facing, landmarks, progress, seed, keypoints)


FACE_WEIGHTS = {"nose": 1.0, "ear.L": 0.5, "ear.R": 0.5}  # the detector's ear sits inside the ear's rim


def _detected_landmarks(body, scan: PreparedScan, keypoints: str) -> tuple[dict, dict, dict, dict]:
    """(bone index -> point, bone index -> weight, body vertex -> (point, weight) for the
    face landmarks, report) from ``core.keypoints``."""
    from .keypoints import find_landmarks
    from .priors import face_vertices, joint_bones

    found = find_landmarks(scan.vertices, scan.faces, keypoints)
    bones = joint_bones(body)
    face = face_vertices(body)
    targets, weights, vertex_targets = {}, {}, {}
    for joint, point in found.points.items():
        if joint in face:
            vertex_targets[face[joint]] = (point, found.confidence[joint] * FACE_WEIGHTS.get(joint, 0.5))
        if joint in bones:
            j = body.bone_index(bones[joint])
            # the detector's hip sits higher and wider than the skeleton's: it weighs less
            targets[j], weights[j] = point, found.confidence[joint] * (0.3 if joint.startswith("hip") else 1.0)
    record = {"method": found.method, "notes": found.notes,
              "points": {k: [round(float(x), 4) for x in v] for k, v in found.points.items()},
              "confidence": {k: round(v, 3) for k, v in found.confidence.items()}}
    return targets, weights, vertex_targets, record


STAGE_STOP = 0.002  # a coarse or fine stage ends when its energy falls by less than 0.2 % between refreshes
SCOUT_ITERS, START_ITERS = 30, 30  # rigid steps scouting every start / aligning the best per facing
# (10 scouting steps and 20 more on the best cost dressed 100009 0.26 cm: the second run restarts Adam)
SCOUT_PRUNE_AT, SCOUT_PRUNE_RATIO = 10, 2.0  # a start whose energy at this step is this many times the best
# start's there is not scouted further (np.inf: every start scouted to the end)
SCOUT_PRUNE_FACING = False  # True: within a facing only its best start there is scouted on (off: on dressed
# 100003 the best facing's arms-A start was behind its arms-down one at step 10 and won by step 30; +0.39 cm)
CONTENDER_RATIO = 1.5  # a start whose energy is this many times the best one's is not refined further


def _scout_starts(obj: Objective, body, scan: PreparedScan, facing, b2s_w: float) -> list[FitState]:
    """The starts worth the coarse stage: every hypothesis rigidly aligned for ``SCOUT_ITERS``
    steps on few points (1,000 scan, 1,500 body: a cheap score), the best per facing (aligned
    on to ``START_ITERS`` when more) scored as before; the best three facings, less those
    ``CONTENDER_RATIO`` x worse than the best."""
    cfg = StageSettings(iters=SCOUT_ITERS, n_points=1000, sigma_cm=6.0, b2s_weight=b2s_w, b2s_gate_cm=8.0,
                        n_body=1500, lr=2.0)
    hyps = hypotheses(body, scan, facings=_facing_override(facing))
    stages = [obj.stage(FitState(h.rotation, np.zeros(3), h.translation, h.rotations, h.shape, h.name), cfg)
              for h in hyps]
    # every start to its refresh at step SCOUT_PRUNE_AT; those far above the best there stop (the others
    # go on as if never paused: the same steps, the same states)
    early = np.array([_advance(stage, SCOUT_PRUNE_AT) for stage in stages])
    keep = _scouts_kept(early, [h.name.split(",")[0] for h in hyps])
    scouts = [_finish(stage) for stage, k in zip(stages, keep) if k]
    scouts.sort(key=lambda s: s.energy)
    starts = []
    for s in _diverse(scouts, 4):
        if START_ITERS > SCOUT_ITERS:
            s = obj.run(s, StageSettings(iters=START_ITERS - SCOUT_ITERS, n_points=1500, sigma_cm=6.0,
                                         b2s_weight=b2s_w, b2s_gate_cm=8.0, n_body=2500, lr=2.0))
        s.energy = obj.evaluate(s, sigma_cm=4.0, n_points=1500)
        starts.append(s)
    starts.sort(key=lambda s: s.energy)
    starts = _diverse(starts, 3)
    return [s for s in starts if s.energy <= CONTENDER_RATIO * starts[0].energy]


def _scouts_kept(early: np.ndarray, facings: list[str]) -> np.ndarray:
    """(H,) bool: the starts scouted on from their energies ``early`` (H,) at ``SCOUT_PRUNE_AT``:
    within ``SCOUT_PRUNE_RATIO`` of the best, and (``SCOUT_PRUNE_FACING``) the best of their facing."""
    keep = early <= SCOUT_PRUNE_RATIO * early.min()
    if SCOUT_PRUNE_FACING:
        names = np.array(facings)
        best = {f: early[names == f].min() for f in set(facings)}
        first = np.zeros(len(early), bool)
        for f in best:  # 4 facings: metadata
            first[np.flatnonzero((names == f) & (early == best[f]))[:1]] = True
        keep &= first
    return keep


def _advance(stage, step: int) -> float:
    """Run ``stage`` (``Objective.stage``) to its refresh at ``step``; the energy there (inf if it ended first)."""
    for it, energy in stage:
        if it >= step:
            return energy
    return np.inf


def _finish(stage) -> FitState:
    """Run ``stage`` to its end; its state."""
    while True:
        try:
            next(stage)
        except StopIteration as done:
            return done.value


def _fit(scan_vertices, scan_faces, body, units, up, facing, landmarks, progress, seed, keypoints) -> FitResult:
    report = progress or (lambda f, m: None)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    report(0.0, "checking the scan")
    scan: PreparedScan = prepare(scan_vertices, scan_faces, units, up, seed=seed)
    timings["prepare"] = time.perf_counter() - t0
    tb = diff_body(body)
    t = time.perf_counter()
    report(0.02, "finding landmarks on the scan")
    lm, lm_w, face_lm, lm_record = _detected_landmarks(body, scan, keypoints)
    timings["landmarks"] = time.perf_counter() - t
    user = _landmark_targets(body, landmarks, scan.frame) or {}
    lm.update(user)
    lm_w.update({j: 1.0 for j in user})  # the user's own landmarks weigh most (detections: confidence <= 1)
    obj = Objective(tb, scan.points, scan.normals, partial=scan.partial, landmarks=lm or None, seed=seed,
                    landmark_weights=lm_w, tree=scan.point_tree, vertex_landmarks=face_lm)
    b2s_w = 0.25 if scan.partial else 0.5

    # 1. hypotheses: every facing x arm start scouted by a short rigid alignment; the best per facing aligned fully
    t = time.perf_counter()
    report(0.05, "trying start poses")
    starts = _scout_starts(obj, body, scan, facing, b2s_w)
    timings["hypotheses"] = time.perf_counter() - t

    # 2. torso + limb roots + shape on the contenders (those not clearly worse than the best start)
    t = time.perf_counter()
    report(0.35, "coarse fit")
    coarse = []
    for s in starts:
        for sigma, gate in ((8.0, 12.0), (4.0, 6.0)):
            s = obj.run(s, StageSettings(iters=30, n_points=3000, sigma_cm=sigma, bones=0, shape=True,
                                         b2s_weight=0.0, b2s_gate_cm=gate, n_body=3000, stop=STAGE_STOP))
        s.energy = obj.evaluate(s, sigma_cm=3.0, n_points=3000)
        coarse.append(s)
    coarse.sort(key=lambda s: s.energy)
    best = coarse[0]
    timings["coarse"] = time.perf_counter() - t

    # 3. all body bones + shape, shrinking robust scale
    t = time.perf_counter()
    report(0.6, "fine fit")
    for k, (sigma, iters, n) in enumerate(FINE_STAGES):
        best = obj.run(best, fine_stage(sigma, iters, n, b2s_w, carry=k > 0))
    timings["fine"] = time.perf_counter() - t

    t = time.perf_counter()
    report(0.85, "checking the forearms")
    best, forearms, limb_notes = _check_limbs(obj, body, scan, best, b2s_w)
    timings["limbs"] = time.perf_counter() - t

    t = time.perf_counter()
    report(0.9, "checking the fit")
    params = state_to_params(body, best)
    hand_turns: dict = {}
    hand_placed: dict = {}
    params = place_hands(body, params, scan.vertices, scan.faces, seed=seed, record=hand_placed)
    params, closure = fit_hand_closure(body, params, scan.vertices, scan.faces, seed=seed, record=hand_turns)
    timings["hands"] = time.perf_counter() - t
    t = time.perf_counter()
    score, warnings, details = assess(body, params, scan, best, coarse)
    details["hand_closure"] = closure
    details["hand_placed"] = hand_placed  # per hand moved onto the scan's: its move (cm), gain (mm), by, on-scan
    details["hand_turns"] = hand_turns  # per hand turned: closure, forearm and wrist turn (deg), gain (mm)
    details["forearms"] = forearms
    timings["assess"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    details["start"] = best.name
    details["landmarks"] = lm_record
    details["garment"] = scan.garment  # the skirt detected here (SkirtBand or None), for the registration
    report(1.0, f"fitted (score {score:.2f})")
    return FitResult(params, scan.frame, score, scan.notes + lm_record["notes"] + limb_notes + warnings, timings,
                     details)


def _check_limbs(obj: Objective, body, scan: PreparedScan, best: FitState, b2s_w: float
                 ) -> tuple[FitState, dict, list[str]]:
    """``limbs.check_forearms`` on the fitted state: a forearm the scan shows elsewhere is turned
    there, its wrist keypoint dropped where it disagrees (``KEYPOINT_DISAGREE_M``), and the last
    fine stage run again with those forearms held. Returns the state, {side: turn, gain} and notes."""
    params, turned = check_forearms(body, state_to_params(body, best), scan.points)
    if not turned:
        return best, {}, []
    notes, info = [], {}
    for side, t in turned.items():
        name = ("left" if side == ".L" else "right") + " forearm"
        at = np.flatnonzero(obj.lm_idx == body.bone_index(arm_bones(body, side)["wrist"]))
        dropped = bool(len(at) and np.linalg.norm(obj.lm_pts[at[0]] - t["wrist"]) > KEYPOINT_DISAGREE_M)
        if dropped:
            obj.lm_w[at[0]] = 0.0
        info[side] = {"turn_deg": t["turn_deg"], "gain_cm": t["gain_cm"], "keypoint_dropped": dropped}
        notes.append(f"forearm check: the {name} turned {t['turn_deg']:.0f} deg to where the scan shows it"
                     + (" (its wrist keypoint disagreed and was dropped)" if dropped else ""))
    # the turned forearms are held: the fit's own terms are what left them on the chest (dressed 100001)
    held = tuple(body.bone_index(b) for side in turned for b in arm_bones(body, side)["held"])
    state = params_to_state(body, params, best.name)
    state = obj.run(state, fine_stage(*FINE_STAGES[-1], b2s_w, held=held))
    return state, info, notes


CARRY_STOP = STAGE_STOP  # a carried fine stage's stop fraction (0.005 raised dressed 100000-100003's
# joint errors by -0.03..+0.12 cm, median +0.08: the 0.2 % of the other stages kept)
FINE_N_BODY = 7000  # body vertices posed in a fine stage (5,000 raised dressed 100000-100003 by -0.02..+0.13 cm)
FINE_STAGES = ((3.0, 50, 6000), (1.5, 60, 10000), (1.0, 40, 12000))  # (robust scale cm, steps, scan points)


def fine_stage(sigma: float, iters: int, n_points: int, b2s_w: float, held: tuple[int, ...] = (),
               carry: bool = False) -> StageSettings:
    """A fine stage: every body bone and the shape free, at robust scale ``sigma`` (cm)."""
    return StageSettings(iters=iters, n_points=n_points, sigma_cm=sigma, bones=1, shape=True,
                         lr=0.6 if sigma < 2 else 1.0, b2s_weight=b2s_w, b2s_gate_cm=max(2.0 * sigma, 2.5),
                         n_body=FINE_N_BODY, stop=CARRY_STOP if carry else STAGE_STOP, held=held, carry=carry)


__all__ = ["EDITED_WEIGHT", "FitError", "FitResult", "diff_body", "fit_body", "params_to_state", "refit_body",
           "state_to_params"]
