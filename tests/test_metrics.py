"""Occupancy and trajectory metrics against hand-worked cases."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from occsim.model import metrics

# Six anchors: three occupied occlusion anchors, two free ones, and an observed agent's anchor
# (which neither accuracy counts).
P_OCC = np.array([0.9, 0.4, 0.5, 0.2, 0.7, 0.1])
OCCUPIED = np.array([True, True, True, False, False, True])
IS_OCCLUSION = np.array([True, True, True, True, True, False])


def test_acc_occ_counts_occupied_occlusion_anchors_at_or_above_one_half():
    assert metrics.acc_occ(P_OCC, OCCUPIED, IS_OCCLUSION) == pytest.approx(2 / 3)


def test_acc_free_counts_free_occlusion_anchors_below_one_half():
    assert metrics.acc_free(P_OCC, OCCUPIED, IS_OCCLUSION) == pytest.approx(1 / 2)


def test_accuracies_are_nan_without_anchors_of_their_class():
    assert math.isnan(metrics.acc_occ(P_OCC[3:5], OCCUPIED[3:5], IS_OCCLUSION[3:5]))
    assert math.isnan(metrics.acc_free(P_OCC[:3], OCCUPIED[:3], IS_OCCLUSION[:3]))


# Two agents, two modes, three steps. The truth runs along x at 1 m a step. Mode 0 is off by
# (3, 4) m everywhere (5 m); mode 1 is exact except for 1 m in y at the last step. Agent 1's last
# step is not valid, so its final step is step 1.
TARGET = np.array([[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]] * 2)
TRAJECTORIES = np.stack([TARGET + [3.0, 4.0], TARGET + [[0.0, 0.0], [0.0, 0.0], [0.0, 1.0]]], axis=1)
MASK = np.array([[True, True, True], [True, True, False]])


def test_min_ade_takes_the_best_mode_over_valid_steps():
    # Agent 0: mode 1 averages (0 + 0 + 1) / 3; agent 1: mode 1 is exact on its two valid steps.
    np.testing.assert_allclose(metrics.min_ade(TRAJECTORIES, TARGET, MASK), [1 / 3, 0.0])


def test_min_fde_is_measured_at_the_last_valid_step():
    np.testing.assert_allclose(metrics.min_fde(TRAJECTORIES, TARGET, MASK), [1.0, 0.0])


def test_metrics_read_only_x_y_of_gaussian_steps():
    gaussian = np.concatenate([TRAJECTORIES, np.ones((2, 2, 3, 3))], axis=-1)
    np.testing.assert_allclose(metrics.min_ade(gaussian, TARGET, MASK), [1 / 3, 0.0])


def test_an_agent_without_valid_steps_gives_nan():
    mask = MASK.copy()
    mask[1] = False
    assert np.isnan(metrics.min_ade(TRAJECTORIES, TARGET, mask)).tolist() == [False, True]
    assert np.isnan(metrics.min_fde(TRAJECTORIES, TARGET, mask)).tolist() == [False, True]
    assert metrics.miss_rate(TRAJECTORIES, TARGET, mask, threshold=0.5) == 1.0


def test_miss_rate_counts_min_fde_strictly_above_the_threshold():
    # minFDE of 0.5, 2.0 and 3.0 m: only the last misses at 2 m.
    target = np.zeros((3, 1, 2))
    trajectories = np.array([[[[0.5, 0.0]]], [[[0.0, 2.0]]], [[[3.0, 0.0]]]])
    assert metrics.miss_rate(trajectories, target, np.ones((3, 1), bool)) == pytest.approx(1 / 3)
    assert metrics.miss_rate(trajectories, target, np.ones((3, 1), bool), threshold=0.4) == 1.0


def test_brier_min_fde_adds_the_chosen_modes_squared_miss_probability():
    probs = np.array([[0.7, 0.3], [0.2, 0.8]])
    # The chosen mode is 1 for both: 1.0 + 0.7^2 and 0.0 + 0.2^2.
    np.testing.assert_allclose(metrics.brier_min_fde(TRAJECTORIES, probs, TARGET, MASK), [1.49, 0.04])


def test_auroc_of_a_textbook_case():
    # Of the four (positive, negative) pairs, 0.35 < 0.4 is the only one ranked wrongly.
    assert metrics.auroc([0.1, 0.4, 0.35, 0.8], [False, False, True, True]) == pytest.approx(0.75)


def test_auroc_counts_ties_as_one_half_like_pair_counting():
    rng = np.random.default_rng(4)
    scores = rng.integers(0, 4, 40).astype(float)
    labels = rng.random(40) < 0.4
    pairs = [(s, t) for (s, a), (t, b) in itertools.product(zip(scores, labels), repeat=2) if a and not b]
    expected = np.mean([1.0 if s > t else 0.5 if s == t else 0.0 for s, t in pairs])
    assert metrics.auroc(scores, labels) == pytest.approx(expected)
    assert metrics.auroc([0.5, 0.5], [True, False]) == 0.5
    assert math.isnan(metrics.auroc([0.1, 0.2], [True, True]))


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: metrics.acc_occ(P_OCC, OCCUPIED[:3], IS_OCCLUSION), "disagree"),
        (lambda: metrics.acc_free(P_OCC[None], OCCUPIED, IS_OCCLUSION), "p_occ must have 1"),
        (lambda: metrics.min_ade(TRAJECTORIES[0], TARGET, MASK), "trajectories must have 4"),
        (lambda: metrics.min_fde(TRAJECTORIES, TARGET[:, :2], MASK), "steps"),
        (lambda: metrics.min_ade(TRAJECTORIES[..., :1], TARGET, MASK), r"\(N, K, T, >=2\)"),
        (lambda: metrics.brier_min_fde(TRAJECTORIES, np.ones((2, 3)), TARGET, MASK), "mode_probs"),
        (lambda: metrics.auroc([0.1, np.nan], [True, False]), "NaN"),
        (lambda: metrics.auroc([0.1, 0.2, 0.3], [True, False]), "disagree"),
    ],
)
def test_bad_shapes_are_refused_with_the_reason(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_mcc_of_a_hand_worked_confusion():
    # occlusion anchors only: tp 2 (0.9, 0.5), fn 1 (0.4), fp 1 (0.7), tn 1 (0.2)
    p, labels = P_OCC[:5], OCCUPIED[:5]
    expected = (2 * 1 - 1 * 1) / math.sqrt((2 + 1) * (2 + 1) * (1 + 1) * (1 + 1))
    assert metrics.mcc(p, labels) == pytest.approx(expected)
    assert metrics.mcc(labels.astype(float), labels) == pytest.approx(1.0)
    assert metrics.mcc(1.0 - labels, labels) == pytest.approx(-1.0)


def test_mcc_of_all_free_is_nan_not_a_high_accuracy():
    labels = np.zeros(500, bool)
    labels[0] = True
    assert math.isnan(metrics.mcc(np.zeros(500), labels))


def test_duplicates_count_the_detections_beyond_the_first_near_each_hidden_agent():
    anchors = np.array([[0.0, 0.0], [1.5, 0.0], [0.0, 1.5], [10.0, 0.0], [30.0, 0.0]])
    p_occ = np.array([0.9, 0.8, 0.6, 0.9, 0.1])
    hidden = np.array([[0.2, 0.2], [10.5, 0.0], [30.0, 0.0], [50.0, 0.0]])
    np.testing.assert_array_equal(metrics.duplicate_detections(anchors, p_occ, hidden), [2, 0, 0, 0])
    with pytest.raises(ValueError, match="radius"):
        metrics.duplicate_detections(anchors, p_occ, hidden, radius=0.0)
