"""Landmarks from the scan itself: views, triangulation with left/right resolved, and the
path without a detector."""
import numpy as np
import pytest

from shert_addon.core.fitting import keypoints as kp
from shert_addon.core.registration.targets import MeshTarget


def _joints():
    """A person-like set of 3D joints (metres, Z up) facing -Y: the left side is +X."""
    j = {"shoulder": (0.18, 1.45), "elbow": (0.35, 1.2), "wrist": (0.45, 0.95), "hip": (0.1, 0.95),
         "knee": (0.11, 0.5), "ankle": (0.12, 0.08)}
    pts = np.zeros((33, 3))
    for name, (left, right) in kp.MP_JOINTS.items():
        x, z = j[name]
        pts[left] = [x, 0.02, z]
        pts[right] = [-x, -0.01, z]
    pts[kp.MP_NOSE] = [0.0, -0.1, 1.65]
    pts[kp.MP_FACE["ear"][0]], pts[kp.MP_FACE["ear"][1]] = [0.075, 0.0, 1.66], [-0.075, 0.0, 1.66]
    return pts


def _detections(views, pts, swap_views=(), mirror=False, hide=()):
    dets = []
    for k, view in enumerate(views):
        px = view.project(pts)
        det = np.concatenate([px, np.ones((33, 1))], 1)
        if (k in swap_views) != mirror:  # the detector mixed up left and right in this view
            for left, right in (*kp.MP_JOINTS.values(), *kp.MP_FACE.values()):
                det[[left, right]] = det[[right, left]]
        for j in hide:
            det[j, 2] = 0.1
        dets.append(det)
    return dets


@pytest.fixture(scope="module")
def views():
    box = np.array([[-0.5, -0.3, 0.0], [0.5, 0.3, 1.8]])
    return kp.ring_views(box, 8, 256)


def test_views_project_and_cast_back(views):
    p = np.array([[0.1, 0.05, 0.9], [-0.3, 0.2, 1.5]])
    for v in views:
        origins, direction = v.ray(v.project(p))
        off = (p - origins) - ((p - origins) @ direction)[:, None] * direction
        assert np.abs(off).max() < 1e-9  # the pixel's ray passes through the point


def test_triangulation_recovers_known_joints_with_swapped_views(views):
    pts = _joints()
    # back views (3, 4, 5) labelled as if seen from the front: left and right swapped there
    lm = kp.landmarks_from_detections(views, _detections(views, pts, swap_views=(3, 4, 5)))
    assert lm.method == "mediapipe" and len(lm.points) == 15  # 12 joints, the nose and the ears
    for name, (left, right) in {**kp.MP_JOINTS, **kp.MP_FACE}.items():
        assert np.linalg.norm(lm.points[name + ".L"] - pts[left]) < 1e-6
        assert np.linalg.norm(lm.points[name + ".R"] - pts[right]) < 1e-6
        assert lm.confidence[name + ".L"] > 0.9


def test_whole_mirror_is_resolved_by_the_facing(views):
    """Every view swapped: the views agree with each other, so only the nose in front of
    the shoulders tells the person's left from their right."""
    pts = _joints()
    lm = kp.landmarks_from_detections(views, _detections(views, pts, mirror=True))
    assert np.linalg.norm(lm.points["wrist.L"] - pts[15]) < 1e-6
    assert any("facing" in n for n in lm.notes)


def test_outlier_view_is_dropped(views):
    pts = _joints()
    dets = _detections(views, pts)
    dets[2][15, :2] += 40  # one view puts the left wrist 40 px (about 30 cm) off
    lm = kp.landmarks_from_detections(views, dets)
    assert np.linalg.norm(lm.points["wrist.L"] - pts[15]) < 1e-6


def test_too_few_views_give_no_landmarks(views):
    dets = [None] * len(views)
    dets[0] = _detections(views, _joints())[0]
    lm = kp.landmarks_from_detections(views, dets)
    assert not lm.points and "1 of 8 views" in lm.notes[0]


def test_render_shows_the_surface(views):
    from shert_addon.devkit.sns_bench import uv_sphere

    v, f = uv_sphere(20, 40, 0.3)
    image = kp.render_views(MeshTarget(v + [0, 0, 0.9], f), views[:1])[0]
    assert image.shape == (256, 256, 3) and image.dtype == np.uint8
    centre, corner = image[128, 128, 0], image[2, 2, 0]
    assert corner == 255 and 150 < centre < 255  # lit sphere in the middle, background outside


def test_without_a_detector_the_geometric_path_is_said(monkeypatch):
    from shert_addon.core.fitting.pose import model_files

    monkeypatch.setattr(model_files, "asset_folders", lambda: [])  # no model files anywhere
    monkeypatch.setattr(model_files, "mediapipe_folder", lambda: None)
    assert not kp.detector_available()
    lm = kp.find_landmarks(np.zeros((3, 3)), np.array([[0, 1, 2]]), "auto")
    assert lm.method == "geometric" and not lm.points and "no detector" in lm.notes[0]
    with pytest.raises(FileNotFoundError, match="reinstall the add-on .*pip install --no-deps mediapipe"):
        kp.find_landmarks(np.zeros((3, 3)), np.array([[0, 1, 2]]), "mediapipe")


def test_render_casts_only_inside_the_scan_but_gives_every_pixel(views):
    """The renders cast rays inside the scan's projected bounding box only: the image is the
    same, pixel for pixel, as casting all of them (white where nothing is hit)."""
    from shert_addon.devkit.sns_bench import uv_sphere

    v, f = uv_sphere(12, 24, 0.25)
    target = MeshTarget(v + [0.2, -0.1, 1.1], f)
    for view in views[:3]:
        rows, cols = np.mgrid[0:view.size, 0:view.size]
        origins, direction = view.ray(np.stack([cols.ravel(), rows.ravel()], 1).astype(np.float64))
        _, face, normal = target.cast(origins, np.broadcast_to(direction, origins.shape))
        shade = np.where(face >= 0, 0.25 + 0.7 * np.abs(normal @ direction), 1.0)
        every = (255 * shade.reshape(view.size, view.size)).astype(np.uint8)
        image = kp.render_view(target, view)
        assert (every < 255).sum() > 1000  # the sphere is in the picture
        np.testing.assert_array_equal(image[..., 0], every)
        np.testing.assert_array_equal(image[..., 2], every)
