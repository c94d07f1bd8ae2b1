"""The occlusion mask and the SBHM dataset D on a hand-made probability array (SPEC section 3)."""

from __future__ import annotations

import numpy as np
import pytest

from bro_console.perception.observations import observations

NA, AT, OC = [0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]


def hand_made():
    # 3 members x 4 query points:
    #   q0: every member "not attached"                      -> kept, labels 0, 0, 0
    #   q1: attached, attached, occluded (mean p_occ 0.33)   -> kept, labels 1, 1 (the class-2 vote gives none)
    #   q2: every member occluded (mean p_occ 0.8)           -> occluded, no labels
    #   q3: p_occ 0.6, 0.6, 0.4 (mean 0.533 > 0.5) although members 0, 1 argmax "occluded" only barely
    probs = np.array(
        [
            [NA, AT, OC, [0.3, 0.1, 0.6]],
            [NA, AT, OC, [0.1, 0.3, 0.6]],
            [NA, OC, OC, [0.1, 0.5, 0.4]],
        ]
    )
    queries = np.column_stack([np.arange(4) * 0.005, np.zeros(4), np.zeros(4)])
    return probs, queries


def test_mask_and_dataset_follow_the_spec():
    probs, queries = hand_made()
    obs = observations(probs, queries)
    np.testing.assert_array_equal(obs.occluded, [False, False, True, True])
    np.testing.assert_array_equal(obs.query_index, [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(obs.member, [0, 1, 2, 0, 1])
    np.testing.assert_array_equal(obs.labels, [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(obs.points, queries[[0, 0, 0, 1, 1]])
    np.testing.assert_array_equal(obs.votes, [3, 2, 0, 0])
    np.testing.assert_array_equal(obs.attached_votes, [0, 2, 0, 0])
    np.testing.assert_allclose(obs.mean_proba[3], [0.5 / 3, 0.9 / 3, 1.6 / 3])
    np.testing.assert_array_equal(obs.visible, [True, True, False, False])


def test_exactly_half_occluded_is_kept():
    probs = np.array([[[0.5, 0.0, 0.5]], [[0.5, 0.0, 0.5]]])
    obs = observations(probs, np.zeros((1, 3)))
    assert not obs.occluded[0]
    np.testing.assert_array_equal(obs.labels, [0, 0])  # argmax ties go to the lower class


def test_everything_occluded_gives_an_empty_dataset():
    probs = np.tile(np.array(OC), (2, 5, 1))
    obs = observations(probs, np.zeros((5, 3)))
    assert obs.occluded.all() and obs.labels.size == 0 and obs.points.shape == (0, 3)


@pytest.mark.parametrize(
    "probs, queries, match",
    [
        (np.zeros((2, 3)), np.zeros((2, 3)), "probs must have shape"),
        (np.zeros((2, 4, 2)), np.zeros((4, 3)), "probs must have shape"),
        (np.full((2, 4, 3), 1 / 3), np.zeros((5, 3)), "query_points must have shape"),
        (np.full((2, 4, 3), np.nan), np.zeros((4, 3)), "finite"),
    ],
)
def test_bad_input_is_named(probs, queries, match):
    with pytest.raises(ValueError, match=match):
        observations(probs, queries)
