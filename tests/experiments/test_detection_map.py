"""mAP on hand-made detections whose AP is known by hand."""

import math

import numpy as np
import pytest

from dualtwin.experiments.detection_map import (
    ScoredBox,
    TruthBox,
    average_precision,
    class_average_precision,
    mean_average_precision,
)

BOX = np.array([0.0, 0.0, 10.0, 10.0])


def det(image, cls, conf, box=BOX):
    return ScoredBox(image, cls, conf, np.asarray(box, float))


def gt(image, cls, box=BOX):
    return TruthBox(image, cls, np.asarray(box, float))


def test_all_point_interpolation_takes_the_envelope():
    # precision 1, 0.5, 2/3 at recall 0.5, 0.5, 1: the envelope is 1 to recall 0.5, then 2/3.
    assert average_precision([0.5, 0.5, 1.0], [1.0, 0.5, 2 / 3]) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert average_precision([], []) == 0.0


def test_a_false_positive_between_two_hits_costs_what_the_curve_says():
    truths = [gt(0, 0), gt(1, 0)]
    detections = [det(0, 0, 0.9), det(1, 0, 0.8, [50, 50, 60, 60]), det(1, 0, 0.7)]
    assert class_average_precision(detections, truths, 0, 0.5) == pytest.approx(5 / 6)


def test_a_perfect_detector_scores_one_and_a_duplicate_is_a_false_positive():
    truths = [gt(0, 0), gt(0, 1, [20, 20, 40, 40])]
    perfect = [det(0, 0, 0.9), det(0, 1, 0.8, [20, 20, 40, 40])]
    result = mean_average_precision(perfect, truths, num_classes=2)
    assert (result.map50, result.map50_95) == (1.0, 1.0)
    # A duplicate after the hit is a false positive past full recall: AP stays 1.
    doubled = [det(0, 0, 0.95), det(0, 0, 0.9)]
    assert class_average_precision(doubled, [gt(0, 0)], 0, 0.5) == pytest.approx(1.0)
    # A miss ranked above the hit: precision 0.5 at recall 1 → AP 0.5.
    doubled_first = [det(0, 0, 0.95, [30, 30, 40, 40]), det(0, 0, 0.9)]
    assert class_average_precision(doubled_first, [gt(0, 0)], 0, 0.5) == pytest.approx(0.5)


def test_map50_95_counts_the_thresholds_a_loose_box_still_passes():
    # IoU 0.6: 60/100 of a 10×10 box shifted by 2.5 along x: inter 75, union 125.
    loose = [det(0, 0, 0.9, [2.5, 0, 12.5, 10])]
    result = mean_average_precision(loose, [gt(0, 0)], num_classes=1)
    assert result.map50 == 1.0
    assert result.map50_95 == pytest.approx(0.3)  # passes at 0.50, 0.55 and 0.60 of the ten


def test_classes_without_truth_are_left_out_and_missed_ones_score_zero():
    truths = [gt(0, 0), gt(0, 2)]
    result = mean_average_precision([det(0, 0, 0.9), det(0, 1, 0.9)], truths, num_classes=3)
    assert result.ap50_per_class[0] == 1.0
    assert math.isnan(result.ap50_per_class[1])  # no truth: no AP (its detection costs nothing here)
    assert result.ap50_per_class[2] == 0.0
    assert result.map50 == pytest.approx(0.5)
    empty = mean_average_precision([], [], num_classes=2)
    assert math.isnan(empty.map50)


def test_a_detection_in_another_image_or_class_matches_nothing():
    truths = [gt(0, 0)]
    assert class_average_precision([det(1, 0, 0.9), det(0, 0, 0.5)], truths, 0, 0.5) == pytest.approx(0.5)
    assert class_average_precision([det(0, 1, 0.9)], truths, 0, 0.5) == 0.0
