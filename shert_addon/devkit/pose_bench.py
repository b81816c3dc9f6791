"""The keypoint detector's runtime (core/pose) against real mediapipe 0.10.14 on the same
renders, in the same process: ``python -m shert_addon.devkit.pose_bench [--reps 3]``.

Renders 8 views (512 x 512, ``keypoints.render_views``) of each of three synthetic scans
(tight clothes, arms out at shoulder height, a realistic clothed one), then per view runs
mediapipe and the numpy runtime alternately and prints JSON: per-view wall and CPU
milliseconds (median, min) of each and their ratios, the landmark agreement (pixel error,
visibility difference, person found in the same views), and the conditions (BLAS threads,
CPUs, load). Needs mediapipe installed (``bash scripts/setup.sh``).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from ..core.fitting import keypoints as kp
from ..core.body import load_body_model
from ..core.body.base import BodyModel
from ..core.inputs.params import BodyParams
from ..core.registration.targets import MeshTarget
from .realistic import make_realistic_subject
from .subjects import make_subject, random_params


def arms_out(body: BodyModel, params: BodyParams) -> BodyParams:
    """``params`` with both upper arms (anny rig) swung about the body's forward axis to
    horizontal and the elbows straight: arms out at shoulder height."""
    from scipy.spatial.transform import Rotation

    frames = body.rest_frames(params.shape)
    rot = params.pose.rotations.copy()
    for side, sign in ((".L", 1.0), (".R", -1.0)):  # the left arm is at +X
        arm, elbow = body.bone_index("upperarm01" + side), body.bone_index("lowerarm01" + side)
        d = frames[elbow, :3, 3] - frames[arm, :3, 3]
        world = Rotation.from_rotvec([0.0, sign * np.arctan2(d[2], sign * d[0]), 0.0]).as_matrix()
        rot[arm] = Rotation.from_matrix(frames[arm, :3, :3].T @ world @ frames[arm, :3, :3]).as_rotvec()
        rot[elbow] = 0.0
    return BodyParams(params.body_model, params.shape, type(params.pose)(rot, params.pose.translation))


def subject_renders(body: BodyModel, size: int = 512, n_views: int = 8) -> dict[str, tuple[list, list]]:
    """{subject: (views, (S, S, 3) uint8 renders)} of three synthetic scans: tight clothes
    (seed 1), arms out at shoulder height (seed 2), realistic with fists and a hood (3001)."""
    scans = {"tight": make_subject(body, seed=1, scan_triangles=30_000).scan,
             "arms out": make_subject(body, seed=2, scan_triangles=30_000,
                                      params=arms_out(body, random_params(body, 2))).scan,
             "realistic": make_realistic_subject(body, 3001, scan_triangles=30_000).scan}
    out = {}
    for name, scan in scans.items():
        views = kp.ring_views(scan.vertices, n_views, size)
        out[name] = (views, kp.render_views(MeshTarget(scan.vertices, scan.faces), views))
    return out


def mediapipe_detector():
    """Real mediapipe's Pose(static_image_mode=True, model_complexity=1) as image -> (33, 3)
    (column px, row px, visibility) or None. ImportError when mediapipe is not installed."""
    from mediapipe.python.solutions import pose

    solution = pose.Pose(static_image_mode=True, model_complexity=1)

    def detect(image: np.ndarray) -> np.ndarray | None:
        res = solution.process(image)
        if res.pose_landmarks is None:
            return None
        h, w = image.shape[:2]
        return np.array([[p.x * w, p.y * h, p.visibility] for p in res.pose_landmarks.landmark])
    return detect


def _clock(fn, image):
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn(image)
    return out, (time.perf_counter() - wall) * 1e3, (time.process_time() - cpu) * 1e3


def bench(reps: int = 3) -> dict:
    images = [im for _, renders in subject_renders(load_body_model("anny")).values() for im in renders]
    reference, ours = mediapipe_detector(), kp.keypoint_detector()
    reference(images[0]), ours(images[0])  # warm both
    times = {"mediapipe": [], "numpy": []}
    errors, visibility, same_found = [], [], 0
    for rep in range(reps):
        for image in images:
            ref, t_ref, c_ref = _clock(reference, image)
            got, t_got, c_got = _clock(ours, image)
            times["mediapipe"].append((t_ref, c_ref))
            times["numpy"].append((t_got, c_got))
            if rep == 0:
                same_found += (ref is None) == (got is None)
                if ref is not None and got is not None:
                    errors.append(np.linalg.norm(got[:, :2] - ref[:, :2], axis=1))
                    visibility.append(np.abs(got[:, 2] - ref[:, 2]))
    stats = {}
    for name, rows in times.items():
        rows = np.array(rows)
        stats[name] = {"wall_ms_median": round(float(np.median(rows[:, 0])), 1), "wall_ms_min": round(float(rows[:, 0].min()), 1),
                       "cpu_ms_median": round(float(np.median(rows[:, 1])), 1), "cpu_ms_min": round(float(rows[:, 1].min()), 1)}
    errors, visibility = np.concatenate(errors), np.concatenate(visibility)
    return {
        "views": len(images), "reps": reps, **stats,
        "ratio_wall_median": round(stats["numpy"]["wall_ms_median"] / stats["mediapipe"]["wall_ms_median"], 2),
        "ratio_cpu_median": round(stats["numpy"]["cpu_ms_median"] / stats["mediapipe"]["cpu_ms_median"], 2),
        "person_found_in_same_views": f"{same_found}/{len(images)}",
        "landmark_px_median": round(float(np.median(errors)), 4), "landmark_px_max": round(float(errors.max()), 4),
        "visibility_diff_max": float(f"{visibility.max():.2e}"),
        "conditions": {"OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
                       "cpus": os.cpu_count(), "load_average": [round(x, 2) for x in os.getloadavg()]},
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3, help="passes over the 24 views (default 3)")
    print(json.dumps(bench(ap.parse_args(argv).reps), indent=1))


if __name__ == "__main__":
    main()
