"""3D body landmarks from the scan itself: render it from views around the up axis (Embree,
orthographic, grey shading), detect 2D body keypoints in each view with MediaPipe Pose's
models (Google, Apache-2.0) run by the add-on's own numpy TFLite runtime (``core.pose``:
no mediapipe, opencv or protobuf at run time; the extension zip carries the two model
files), and triangulate them with left/right resolved across views and a confidence per
landmark.

Without the model files the fit keeps its geometric start (torso axis x facings x arm
poses); ``find_landmarks`` says which path ran. Pure numpy / scipy / embreex; never imports bpy.
"""
from __future__ import annotations

import itertools
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .pose.blas_threads import single_blas_thread
from .pose.model_files import MEDIAPIPE_PIN, find_model_files, require_model_files
from ..registration.targets import MeshTarget

# MediaPipe Pose landmark indices of the body joints we use (the person's left / right)
MP_JOINTS = {"shoulder": (11, 12), "elbow": (13, 14), "wrist": (15, 16), "hip": (23, 24), "knee": (25, 26),
             "ankle": (27, 28)}
MP_NOSE = 0
MP_FACE = {"ear": (7, 8)}  # with the nose, they give the head's orientation (core/fitting: face_vertices)
PIPELINED = True  # the detector of view k + 1 beside the landmark model of view k (False: one after the other)
RENDER_PX = 512  # 256 or 384 px moved the landmarks enough to pick a wrong start (dressed 100000)
INSTALL_HINT = (f"reinstall the add-on (its zip carries MediaPipe Pose's two model files), or in a checkout "
                f"`pip install --no-deps {MEDIAPIPE_PIN}` (only the model files in its wheel are used; see the README)")


@dataclass
class View:
    """An orthographic camera around the up axis: rays leave ``origin + x * right + y * up``
    (x, y metres from the image centre) along ``direction``; ``pixel`` metres per pixel,
    ``size`` pixels per side."""

    origin: np.ndarray
    right: np.ndarray
    up: np.ndarray
    direction: np.ndarray
    pixel: float
    size: int

    def ray(self, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins (K, 3) for pixel coordinates px (K, 2) = (column, row), and the direction."""
        x = (px[:, 0] + 0.5 - self.size / 2) * self.pixel
        y = (self.size / 2 - px[:, 1] - 0.5) * self.pixel
        return self.origin + x[:, None] * self.right + y[:, None] * self.up, self.direction

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates (K, 2) of 3D points (K, 3)."""
        rel = points - self.origin
        return np.stack([rel @ self.right / self.pixel + self.size / 2 - 0.5,
                         self.size / 2 - rel @ self.up / self.pixel - 0.5], 1)


def ring_views(vertices: np.ndarray, n_views: int = 8, size: int = 512) -> list[View]:
    """``n_views`` cameras at equal yaw steps around the up (Z) axis; view 0 looks along +Y
    (it sees a body facing -Y from the front)."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    centre = 0.5 * (lo + hi)
    extent = 1.1 * float(max(hi[2] - lo[2], np.linalg.norm(hi[:2] - lo[:2])))
    views = []
    for k in range(n_views):
        phi = 2 * np.pi * k / n_views
        back = np.array([np.sin(phi), -np.cos(phi), 0.0])  # from the centre toward the camera
        right = np.array([np.cos(phi), np.sin(phi), 0.0])
        views.append(View(centre + 2 * extent * back, right, np.array([0.0, 0.0, 1.0]), -back, extent / size, size))
    return views


def render_views(target: MeshTarget, views: list[View]) -> list[np.ndarray]:
    """(S, S, 3) uint8 grey renders of the target (headlight shading |n . view|, white background)."""
    return [render_view(target, view) for view in views]


def render_view(target: MeshTarget, view: View, margin_px: int = 2) -> np.ndarray:
    """One (S, S, 3) uint8 render of ``render_views``. Rays are cast only inside the target's
    vertices' projected bounding box (plus ``margin_px``): an orthographic ray outside it meets
    no triangle, so the image is the same as casting every pixel (white there)."""
    grey = np.full((view.size, view.size), 255, np.uint8)
    uv = view.project(np.asarray(target.vertices, dtype=np.float64))
    lo = np.clip(np.floor(uv.min(axis=0)).astype(int) - margin_px, 0, view.size)
    hi = np.clip(np.ceil(uv.max(axis=0)).astype(int) + margin_px + 1, 0, view.size)
    if (hi <= lo).any():
        return np.repeat(grey[..., None], 3, axis=2)
    rows, cols = np.mgrid[lo[1]:hi[1], lo[0]:hi[0]]
    px = np.stack([cols.ravel(), rows.ravel()], 1).astype(np.float64)
    origins, direction = view.ray(px)
    t, face, normal = target.cast(origins, np.broadcast_to(direction, origins.shape))
    shade = np.where(face >= 0, 0.25 + 0.7 * np.abs(normal @ direction), 1.0)
    grey[lo[1]:hi[1], lo[0]:hi[0]] = (255 * shade.reshape(rows.shape)).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


def detector_available() -> bool:
    """Whether the keypoint detector can run: MediaPipe Pose's model files are found."""
    return find_model_files() is not None


def keypoint_detector():
    """The detector (``core.pose.BlazePose``): ``detector(image (H, W, 3) uint8)`` ->
    (33, 3) (column px, row px, visibility) of one person, or None, as MediaPipe's
    Pose(static_image_mode=True, model_complexity=1). ModelFilesMissing (a
    FileNotFoundError) says what to install."""
    from .pose.blazepose import BlazePose

    return BlazePose(require_model_files())


@dataclass
class Landmarks:
    """Triangulated landmarks: points {joint: (3,)} (metres, the scan's frame; joints like
    "shoulder.L", "knee.R", "nose"), confidence {joint: 0..1}, the path that made them
    ("mediapipe" or "geometric") and notes."""

    points: dict[str, np.ndarray] = field(default_factory=dict)
    confidence: dict[str, float] = field(default_factory=dict)
    method: str = "geometric"
    notes: list[str] = field(default_factory=list)


def _solve_lines(anchors: np.ndarray, dirs: np.ndarray, w: np.ndarray) -> np.ndarray | None:
    """Weighted least-squares point (3,) nearest to lines (anchors, unit dirs (V, 3)), or
    None when they do not fix one (all parallel)."""
    proj = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]
    a = np.einsum("v,vij->ij", w, proj)
    if np.linalg.matrix_rank(a, tol=1e-9) < 3:
        return None
    return np.linalg.solve(a, np.einsum("v,vij,vj->i", w, proj, anchors))


def _line_distances(point: np.ndarray, anchors: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    rel = point - anchors
    return np.linalg.norm(rel - np.einsum("vd,vd->v", rel, dirs)[:, None] * dirs, axis=1)


def triangulate(views: list[View], pixels: np.ndarray, weights: np.ndarray, inlier_m: float = 0.04
                ) -> tuple[np.ndarray, np.ndarray, float]:
    """3D point from its pixel positions (V, 2) in ``views`` with weights (V,) (0 = not
    seen): every pair of non-parallel views proposes a point, the one most views agree with
    (line distance < ``inlier_m``) wins, then a weighted least-squares fit on those inliers.
    Returns the point (3,) (NaN when none), the inlier mask (V,) and their RMS line distance."""
    seen = np.flatnonzero(weights > 0)
    none = (np.full(3, np.nan), np.zeros(len(views), bool), np.inf)
    if len(seen) < 2:
        return none
    anchors = np.array([v.ray(p[None])[0][0] for v, p in zip(views, pixels)])
    dirs = np.array([v.direction for v in views])
    best, best_score = None, -np.inf
    for i, j in itertools.combinations(seen, 2):
        if np.linalg.norm(np.cross(dirs[i], dirs[j])) < 0.3:
            continue
        point = _solve_lines(anchors[[i, j]], dirs[[i, j]], np.ones(2))
        dist = _line_distances(point, anchors[seen], dirs[seen])
        inliers = dist < inlier_m
        score = weights[seen][inliers].sum() - float(np.mean(np.minimum(dist, inlier_m))) / inlier_m
        if score > best_score:
            best, best_score = seen[inliers], score
    if best is None or len(best) < 2:
        return none
    point = _solve_lines(anchors[best], dirs[best], weights[best])
    if point is None:
        return none
    use = np.zeros(len(views), bool)
    use[best] = True
    dist = _line_distances(point, anchors, dirs)
    return point, use, float(np.sqrt(np.mean(dist[use] ** 2)))


def resolve_sides(views: list[View], detections: list[np.ndarray | None], min_visibility: float = 0.5
                  ) -> list[bool]:
    """Per view, whether its left / right labels are swapped (a detector cannot tell a back
    view from a front view): the assignment (view 0 fixed, the others brute-forced) whose
    paired joints' lines meet best (truncated least-squares residual)."""
    used = [k for k, d in enumerate(detections) if d is not None]
    best = [False] * len(views)
    if len(used) < 2:
        return best
    dirs = np.array([views[k].direction for k in used])
    joints = [j for pair in MP_JOINTS.values() for j in pair]
    partner = {l: r for l, r in MP_JOINTS.values()} | {r: l for l, r in MP_JOINTS.values()}
    # anchors (J, 2, U, 3) and weights (J, 2, U) of each joint as labelled / as its partner
    anchors = np.zeros((len(joints), 2, len(used), 3))
    weights = np.zeros((len(joints), 2, len(used)))
    for u, k in enumerate(used):
        det = detections[k]
        for a_, j in enumerate(joints):
            for flip, src in enumerate((j, partner[j])):
                anchors[a_, flip, u] = views[k].ray(det[src, None, :2])[0][0]
                weights[a_, flip, u] = det[src, 2] if det[src, 2] >= min_visibility else 0.0
    flips = np.array([(0,) + f for f in itertools.product((0, 1), repeat=len(used) - 1)])  # (F, U)
    u = np.arange(len(used))
    anc = np.swapaxes(anchors[:, flips, u], 0, 1)  # (F, J, U, 3): every assignment at once
    w = np.swapaxes(weights[:, flips, u], 0, 1)  # (F, J, U)
    cost = _assignment_costs(anc, w, dirs)
    best = [False] * len(views)
    for k, f in zip(used, flips[int(np.argmin(cost))]):
        best[k] = bool(f)
    return best


def _assignment_costs(anc: np.ndarray, w: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Per assignment (F,): the sum over joints of the weighted mean truncated (0.1 m) distance
    of their lines (anchors (F, J, U, 3), weights (F, J, U), directions (U, 3)) to the point
    nearest them all; 0.1 for a joint seen in fewer than two views or on parallel lines only."""
    proj = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]  # (U, 3, 3)
    a = np.einsum("fju,uab->fjab", w, proj)
    b = np.einsum("fju,uab,fjub->fja", w, proj, anc)
    fixed = ((w > 0).sum(axis=2) >= 2) & (np.linalg.matrix_rank(a, tol=1e-9) == 3)
    point = np.zeros(b.shape)
    point[fixed] = np.linalg.solve(a[fixed], b[fixed][..., None])[..., 0]
    rel = point[:, :, None, :] - anc
    along = np.einsum("fjud,ud->fju", rel, dirs)
    d = np.minimum(np.linalg.norm(rel - along[..., None] * dirs, axis=3), 0.1)
    joint_cost = (w * d).sum(axis=2) / np.maximum(w.sum(axis=2), 1e-9)
    return np.where(fixed, joint_cost, 0.1).sum(axis=1)


def _observations(views, detections, swap, joint, left, right, min_visibility):
    """(V, 2) pixels and (V,) weights of one joint across views, with per-view L/R swaps."""
    px = np.zeros((len(views), 2))
    w = np.zeros(len(views))
    for k, det in enumerate(detections):
        if det is None:
            continue
        j = (right if joint == left else left) if swap.get(k, False) else joint
        if det[j, 2] >= min_visibility:
            px[k], w[k] = det[j, :2], det[j, 2]
    return px, w


def landmarks_from_detections(views: list[View], detections: list[np.ndarray | None],
                              min_visibility: float = 0.5) -> Landmarks:
    """Triangulate the body joints from per-view detections (33, 3) (or None), resolve the
    person's left / right from the facing (nose in front of the shoulders), and give each
    a confidence (share of views agreeing x mean visibility)."""
    out = Landmarks(method="mediapipe")
    seen = sum(d is not None for d in detections)
    if seen < 2:
        out.notes.append(f"keypoints: a person was found in {seen} of {len(views)} views: not used")
        return out
    swap = dict(enumerate(resolve_sides(views, detections, min_visibility)))
    for name, (left, right) in {**MP_JOINTS, **MP_FACE}.items():
        for side, joint in ((".L", left), (".R", right)):
            px, w = _observations(views, detections, swap, joint, left, right, min_visibility)
            point, inliers, rms = triangulate(views, px, w)
            if np.isfinite(point).all() and inliers.sum() >= 2:
                out.points[name + side] = point
                out.confidence[name + side] = float(inliers.sum() / max(seen, 1) * w[inliers].mean())
    nose_px, nose_w = _observations(views, detections, {}, MP_NOSE, -1, -1, min_visibility)
    nose, inl, _ = triangulate(views, nose_px, nose_w)
    if "shoulder.L" in out.points and "shoulder.R" in out.points and np.isfinite(nose).all():
        mid = 0.5 * (out.points["shoulder.L"] + out.points["shoulder.R"])
        forward = (nose - mid) * [1.0, 1.0, 0.0]
        body_left = np.cross([0.0, 0.0, 1.0], forward)  # a person facing f has their left at up x f
        if (out.points["shoulder.L"] - out.points["shoulder.R"]) @ body_left < 0:  # mirrored: swap all
            out.points, out.confidence = _swap_sides(out.points), _swap_sides(out.confidence)
            out.notes.append("keypoints: left / right taken from the facing (nose in front of the shoulders)")
        out.points["nose"], out.confidence["nose"] = nose, float(inl.sum() / seen)
    else:
        out.notes.append("keypoints: facing not seen (no nose): left / right as the detector said")
    out.notes.append(f"keypoints: {len(out.points)} landmarks from a person found in {seen} of {len(views)} views")
    return out


def _swap_sides(d: dict) -> dict:
    """``d`` with the ".L" and ".R" joints exchanged."""
    other = {".L": ".R", ".R": ".L"}
    return {k[:-2] + other[k[-2:]] if k[-2:] in other else k: v for k, v in d.items()}


def find_landmarks(vertices: np.ndarray, faces: np.ndarray, detector: str = "auto", n_views: int = 8,
                   size: int = RENDER_PX, target: MeshTarget | None = None) -> Landmarks:
    """Landmarks of an upright scan (vertices (S, 3) metres, Z up; faces (T, 3)).

    detector: "auto" (MediaPipe Pose when its model files are found, else the geometric
    path), "mediapipe" (ModelFilesMissing, a FileNotFoundError saying what to install, when
    they are not) or "none" (the geometric path: no landmarks; the fit starts from the
    torso axis and its arm hypotheses)."""
    if detector == "none" or (detector == "auto" and not detector_available()):
        note = "keypoints: no detector installed (MediaPipe Pose model files not found), geometric start " \
               "(torso axis, facings x arm poses)" if detector == "auto" else "keypoints: off, geometric start"
        return Landmarks(method="geometric", notes=[note])
    target = target or MeshTarget(vertices, faces)
    views = ring_views(np.asarray(vertices), n_views, size)
    return landmarks_from_detections(views, detect_views(target, views))


def detect_views(target: MeshTarget, views: list[View], pose=None) -> list[np.ndarray | None]:
    """The detector's keypoints (33, 3) (or None) in each view's render, in three threads
    (Embree and numpy's BLAS and copies release the GIL): the renders, the person detector of
    view k + 1, and here the landmark model of view k, while the models load first (``pose``:
    a loaded detector). The same images and detections as one after the other (separate
    interpreters, each used by one thread); BLAS on one thread meanwhile (``pose.blas_threads``)."""
    with single_blas_thread(), ThreadPoolExecutor(1, thread_name_prefix="shert-render") as render, \
            ThreadPoolExecutor(1, thread_name_prefix="shert-detect") as detect:
        renders = [render.submit(render_view, target, view) for view in views]
        pose = pose or keypoint_detector()
        if not PIPELINED:
            return [pose(done.result()) for done in renders]
        found = [detect.submit(lambda done: pose.detect(done.result()), done) for done in renders]
        return [pose.keypoints(done.result(), people.result()) for done, people in zip(renders, found)]
