"""The fit's fifth pass (issue 26): what it reuses or runs beside something else must give
what the plain path gives: subset posing, the rest memo, the vertex subset, correspondence
queries on several workers, the pose models pipelined over the views."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from shert_addon.core.fitting import diff_body as make_diff_body
from shert_addon.core.fitting import keypoints as kp
from shert_addon.core.fitting import optimise
from shert_addon.core.fitting.diff_body import DiffBody
from shert_addon.core.fitting.optimise import Objective
from shert_addon.core.fitting.pose import model_files
from shert_addon.core.registration.targets import MeshTarget
from shert_addon.devkit.subjects import make_subject


@pytest.fixture(scope="module")
def subject(anny_body):
    return make_subject(anny_body, seed=7, scan_triangles=20_000)


def _shape_pose(body, seed=2):
    rng = np.random.default_rng(seed)
    return body.default_shape() + rng.uniform(-0.3, 0.3, len(body.shape_names)), \
        rng.normal(scale=0.3, size=(body.n_bones, 3))


def test_subset_posing_and_its_gradients_equal_the_whole_body_at_those_vertices(anny_body, monkeypatch):
    """The fit poses only its vertex subset: vertices and heads equal the whole body's at those
    vertices, and a loss on them has the same shape and rotation gradients either way (float64
    basis: the float32 one's sums differ in their last bits, ``test_fit_sixth``)."""
    monkeypatch.setattr(sys.modules[DiffBody.__module__], "BASIS_FLOAT32", False)
    shape, rot = _shape_pose(anny_body)
    db = DiffBody(anny_body)
    sub = np.sort(np.random.default_rng(3).choice(anny_body.n_vertices, 3000, replace=False))
    part, whole = db.pose(shape, rot, sub=sub), db.pose(shape, rot)
    assert np.abs(part.vertices - whole.vertices[sub]).max() < 1e-12
    assert np.array_equal(part.world_heads, whole.world_heads)
    g = np.random.default_rng(4).normal(size=(len(sub), 3))
    g_whole = np.zeros_like(whole.vertices)
    g_whole[sub] = g
    for a, b in zip(db.backward(part, g), db.backward(whole, g_whole)):
        assert np.abs(a - b).max() < 1e-9 * (1 + np.abs(b).max())


def test_the_rest_memo_keeps_the_last_two_and_recomputes_a_new_shape(anny_body, monkeypatch):
    """A stage asks for the whole rest mesh and then its subset's, start after start: the two are
    computed once each and equal fresh ones; another shape is computed again."""
    db = DiffBody(anny_body)
    shape, _ = _shape_pose(anny_body)
    sub = np.arange(0, anny_body.n_vertices, 5)
    calls = []
    plain = db._rest
    monkeypatch.setattr(db, "_rest", lambda s, sb: calls.append(sb is None) or plain(s, sb))
    for _ in range(3):
        whole, part = db.rest(shape), db.rest(shape, sub)
    assert calls == [True, False]
    assert np.array_equal(whole[0], plain(shape, None)[0]) and np.array_equal(part[0], plain(shape, sub)[0])
    other = db.rest(shape + 0.01, sub)
    assert calls == [True, False, False]
    assert not np.array_equal(other[0], part[0])


def test_the_vertex_subset_thins_head_and_hands_as_the_per_vertex_rule(anny_body, subject):
    """The subset's weights per part (then per vertex) are the per-vertex rule's: the same draw."""
    obj = Objective(make_diff_body(anny_body), subject.scan.vertices[:2000], np.tile([0.0, 0.0, 1.0], (2000, 1)))
    labels = [anny_body.part_labels[k] for k in anny_body.vertex_part]
    thin = np.array([l.startswith(("head", "face", "hand")) for l in labels])
    w = np.where(thin, 1.0, 3.0)
    rng = np.random.default_rng(0)
    rng.permutation(2000)  # the objective's first draw (its scan points' order)
    want = np.union1d(rng.choice(anny_body.n_vertices, size=1500, replace=False, p=w / w.sum()), obj.vlm_idx)
    assert np.array_equal(obj.vertex_subset(1500), want)


def test_correspondences_on_two_workers_are_the_pairs_of_one(anny_body, subject, monkeypatch):
    """``QUERY_WORKERS`` splits the k-d tree queries: the same pairs as one worker."""
    from shert_addon.core.mesh_ops import vertex_normals

    v, f = subject.scan.vertices, subject.scan.faces
    pts = v[::3]
    obj = Objective(make_diff_body(anny_body), pts, vertex_normals(v, f)[::3])
    p = subject.params
    x = anny_body.pose(p.shape, p.pose).vertices
    nb = vertex_normals(x, anny_body.faces)
    out = {}
    for workers in (1, 2):
        monkeypatch.setattr(optimise, "QUERY_WORKERS", workers)
        out[workers] = obj.correspond(x, nb, pts[:4000], obj.normals[:4000], 4.0)
    (s1, b1), (s2, b2) = out[1], out[2]
    for a, b in zip((*s1, *b1), (*s2, *b2)):
        assert np.array_equal(a, b)
    assert len(s1[0]) > 3000 and len(b1[0]) > 3000  # pairs were found, on the true body


@pytest.mark.skipif(model_files.find_model_files() is None, reason="MediaPipe Pose model files not found")
def test_pipelined_detection_gives_the_detections_one_after_the_other(subject, monkeypatch):
    """The renders, the person detector and the landmark model in three threads: the same
    keypoints as the detector called on each render in turn."""
    v, f = subject.scan.vertices, subject.scan.faces
    target = MeshTarget(v, f)
    views = kp.ring_views(v, 3, 256)
    pose = kp.keypoint_detector()
    serial = [pose(kp.render_view(target, view)) for view in views]
    piped = kp.detect_views(target, views, pose)
    monkeypatch.setattr(kp, "PIPELINED", False)
    unpiped = kp.detect_views(target, views, pose)
    assert any(d is not None for d in serial)
    for a, b, c in zip(serial, piped, unpiped):
        assert (a is None) == (b is None) == (c is None)
        if a is not None:
            assert np.array_equal(a, b) and np.array_equal(a, c)
