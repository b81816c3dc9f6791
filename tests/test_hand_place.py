"""The hand placement (issue 23, fifth pass): a hand the fit left a few cm beside the scan's is
moved onto it by turning the upper arm and the forearm (a two-bone IK), and a hand on the scan
already is left where it is."""
from __future__ import annotations

import numpy as np
import pytest

from shert_addon.core.fitting import hand_place, hands
from shert_addon.core.inputs.params import BodyParams, Pose


@pytest.fixture(scope="module")
def case(anny_body):
    """A scan (the body itself, posed) and a start whose left arm is bent off it: the wrist 3-8 cm away."""
    from shert_addon.devkit.subjects import random_params

    b = anny_body
    true = random_params(b, 3)
    rot = np.asarray(true.pose.rotations, dtype=np.float64).copy()
    rot[b.bone_index("upperarm01.L")] += [0.07, 0.0, 0.05]
    rot[b.bone_index("lowerarm01.L")] += [0.0, 0.0, 0.12]
    start = BodyParams(true.body_model, true.shape, Pose(rot, true.pose.translation))
    scan = b.pose(true.shape, true.pose)
    return b, true, start, scan


def _wrist_off_m(b, params, scan) -> float:
    w = b.bone_index("wrist.L")
    return float(np.linalg.norm(b.pose(params.shape, params.pose).joints[w] - scan.joints[w]))


def test_the_start_is_off_and_the_hand_search_alone_does_not_bring_it_back(case):
    b, _, start, scan = case
    assert 0.03 < _wrist_off_m(b, start, scan) < 0.08
    turned, _ = hands.fit_hand_closure(b, start, scan.vertices, b.faces)
    assert _wrist_off_m(b, turned, scan) > 0.015


def test_the_placement_brings_the_wrist_within_1_cm(case):
    b, _, start, scan = case
    record = {}
    placed = hand_place.place_hands(b, start, scan.vertices, b.faces, record=record)
    assert _wrist_off_m(b, placed, scan) < 0.01
    assert "hand.L" in record and "hand.R" not in record  # the right hand lies on the scan: kept
    right = [b.bone_index(n) for n in ("upperarm01.R", "lowerarm01.R", "wrist.R")]
    assert np.allclose(np.asarray(placed.pose.rotations)[right], np.asarray(start.pose.rotations)[right])
    # the whole fit's order: placed, then the hand search from there, still within 1 cm
    searched, _ = hands.fit_hand_closure(b, placed, scan.vertices, b.faces)
    assert _wrist_off_m(b, searched, scan) < 0.01


def test_a_hand_on_the_scan_is_not_moved(case):
    b, true, _, scan = case
    record = {}
    kept = hand_place.place_hands(b, true, scan.vertices, b.faces, record=record)
    assert record == {}
    assert np.array_equal(np.asarray(kept.pose.rotations), np.asarray(true.pose.rotations))


def test_two_bone_ik_reaches_the_target_and_keeps_the_lengths():
    s, e, w = np.zeros(3), np.array([0.3, 0.0, 0.0]), np.array([0.3, 0.25, 0.0])
    targets = np.array([[0.35, 0.2, 0.05], [0.2, 0.3, -0.1], [2.0, 0.0, 0.0]])
    upper, fore, reached = hand_place.two_bone_ik(s, e, w, targets)
    new_e = np.einsum("cij,j->ci", upper, e - s) + s
    new_w = new_e + np.einsum("cij,cjk,k->ci", fore, upper, w - e)
    assert np.allclose(new_w, reached, atol=1e-9)
    assert np.allclose(reached[:2], targets[:2], atol=1e-9)  # within reach: reached
    assert np.allclose(np.linalg.norm(new_e - s, axis=1), 0.3) and np.allclose(np.linalg.norm(new_w - new_e, axis=1), 0.25)
    assert np.linalg.norm(reached[2]) < 0.55  # out of reach: pulled into the arm's length, same direction
    assert np.allclose(reached[2] / np.linalg.norm(reached[2]), [1.0, 0.0, 0.0])
