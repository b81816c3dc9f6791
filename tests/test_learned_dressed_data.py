"""Training data from the dressed family (issue 24, item 1): development subjects only, so no
held-out subject or garment can reach the completion network's training set."""
import pytest

from shert_addon.devkit import completion_data
from shert_addon.devkit.dressed import SPLIT_SEEDS


def test_held_out_dressed_subjects_are_refused(anny_body):
    with pytest.raises(ValueError, match="held-out"):
        completion_data.subject_sample(anny_body, None, SPLIT_SEEDS["heldout"][0], family="dressed")
    with pytest.raises(ValueError, match="unknown training family"):
        completion_data.subject_sample(anny_body, None, 0, family="people")


def test_dressed_samples_are_cached_apart_from_the_mixed_ones(tmp_path):
    mixed = completion_data._sample_file(tmp_path, 3, 128, 60_000)
    dressed = completion_data._sample_file(tmp_path, 3, 128, 60_000, "dressed")
    assert mixed != dressed and mixed.name == "subject3_r128_t60000_v1.npz"
