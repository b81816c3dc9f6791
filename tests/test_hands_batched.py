"""The hand search scores its candidates together (issue 26, fourth pass): every candidate's
scan term in one query, the whole cost only where that term can still win. The costs and the
choice are the one-at-a-time ones."""
from __future__ import annotations

import numpy as np
import pytest

from shert_addon.core.fitting import hands
from shert_addon.core.fitting.limbs import fibonacci_directions, shortest_turns


@pytest.fixture(scope="module")
def scene(anny_body):
    """The left hand of a start beside a scan whose fist is turned at the wrist and carried off."""
    from shert_addon.devkit.realistic import fist_pose
    from shert_addon.devkit.subjects import random_params

    b = anny_body
    start = random_params(b, 3)
    rot = np.asarray(fist_pose(b, start).pose.rotations, dtype=np.float64).copy()
    rot[b.bone_index("wrist.L")] += [0.5, 0.0, 0.3]
    rot[b.bone_index("lowerarm01.L")] += [0.0, 0.0, 0.25]
    scan = b.pose(start.shape, type(start.pose)(rot, start.pose.translation)).vertices
    labels = np.array(b.part_labels)[np.asarray(b.vertex_part)]
    s = hands._HandScene(b, start, np.asarray(start.pose.rotations, dtype=np.float64).copy(), ".L", scan,
                         b.faces, scan[b.faces].mean(axis=1), labels, 0)
    assert s.ok
    return s


def _candidates(scene):
    d0 = (scene.wrist - scene.elbow) / np.linalg.norm(scene.wrist - scene.elbow)
    dirs = fibonacci_directions(hands.FOREARM_DIRECTIONS)
    arms = shortest_turns(d0, np.vstack([d0, dirs[dirs @ d0 > np.cos(np.radians(hands.FOREARM_TURN_DEG))]]))
    wrists = hands._wrist_grid(hands.WRIST_STEP_RAD)
    return [(a, w, k) for a in arms[:6] for w in wrists[::4] for k in range(len(hands.CLOSURES))]


def test_batched_scan_term_and_costs_equal_one_at_a_time(scene):
    cands = _candidates(scene)
    one = np.array([scene.cost(*c) for c in cands])
    moved = np.stack([scene.moved(*c) for c in cands])
    first = hands._to_scan(moved.reshape(-1, 3), scene.tree, scene.owned).reshape(len(cands), -1).mean(axis=1)
    whole = np.array([hands._with_near(f, m, scene.near, scene.near_rest) for f, m in zip(first, moved)])
    np.testing.assert_array_equal(whole, one)  # the same bits
    assert np.all(first <= one) and np.ptp(one) > 0.005  # the scan term bounds the cost; the candidates differ


def test_best_is_the_one_at_a_time_minimum_first_of_equals(scene):
    cands = _candidates(scene)
    expect = min((scene.cost(*c), i) for i, c in enumerate(cands))
    assert scene.best(cands) == expect
    # a repeated candidate: the first of the equal costs wins, as min over (cost, index) does
    twice = [cands[expect[1]]] + cands
    assert scene.best(twice) == (expect[0], 0)
    assert scene.best(cands[::-1]) == min((scene.cost(*c), i) for i, c in enumerate(cands[::-1]))


def test_the_search_evaluates_few_whole_costs(scene, monkeypatch):
    """Candidates whose scan term alone exceeds the best cost found get no near-sample query."""
    calls = []
    real = hands._with_near
    monkeypatch.setattr(hands, "_with_near", lambda *a: calls.append(1) or real(*a))
    cands = _candidates(scene)
    scene.best(cands)
    assert 0 < len(calls) < len(cands) // 2
