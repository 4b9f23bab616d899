"""edge.metrics against hand-computed values: IoU, NMS, ranked precision-recall and both APs."""

from __future__ import annotations

import numpy as np
import pytest

from edge.metrics import (average_precision_101, average_precision_voc, box_iou_xyxy, nms_xyxy,
                          precision_envelope, ranked_pr)

# Two boxes sharing a 9 x 10 strip: IoU = 90 / (100 + 100 - 90).
A = [0.0, 0.0, 10.0, 10.0]
B = [1.0, 0.0, 11.0, 10.0]


def test_iou_of_two_known_boxes() -> None:
    iou = box_iou_xyxy([A, [20, 20, 30, 30]], [B])
    assert iou.shape == (2, 1)
    assert iou[0, 0] == pytest.approx(90 / 110)
    assert iou[1, 0] == 0.0


def test_iou_rejects_boxes_of_another_shape() -> None:
    with pytest.raises(ValueError, match="expected shape"):
        box_iou_xyxy([[0, 0, 1]], [A])


# A hand-made set: index 1 overlaps index 0 (same class, IoU 0.818), index 2 is the same box as 1
# in another class, index 3 stands alone with the best score.
XYXY = np.array([A, B, B, [20, 20, 30, 30]], np.float32)
SCORE = np.array([0.9, 0.8, 0.7, 0.95], np.float32)
CLS = np.array([0, 0, 1, 0], np.int32)


@pytest.mark.parametrize("iou, expected", [
    (0.5, [3, 0, 2]),     # 1 suppressed by 0; 2 is another class
    (0.85, [3, 0, 1, 2]),  # 0.818 is not above 0.85: nothing suppressed
])
def test_nms_hand_made_set(iou: float, expected: list[int]) -> None:
    before = XYXY.copy()
    assert nms_xyxy(XYXY, SCORE, CLS, iou).tolist() == expected
    assert np.array_equal(XYXY, before)  # the boxes are not modified


def test_nms_caps_and_empty() -> None:
    assert nms_xyxy(XYXY, SCORE, CLS, 0.5, max_detections=2).tolist() == [3, 0]
    assert nms_xyxy(XYXY, SCORE, CLS, 0.5, max_detections=0).size == 0
    assert nms_xyxy(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32), 0.5).size == 0


# A ranked list TP, FP, TP with 4 ground-truth boxes.
HITS = np.array([True, False, True])


def test_ranked_precision_recall() -> None:
    recall, precision = ranked_pr(HITS, 4)
    assert recall.tolist() == [0.25, 0.25, 0.5]
    assert precision == pytest.approx([1.0, 0.5, 2 / 3])
    assert precision_envelope(precision) == pytest.approx([1.0, 2 / 3, 2 / 3])


def test_ap_of_a_hand_made_pr_curve() -> None:
    recall, precision = ranked_pr(HITS, 4)
    # 101 points: recall levels 0..0.25 (26 of them) see precision 1, 0.26..0.50 (25) see the
    # envelope's 2/3, the 50 levels above the highest recall count 0.
    assert average_precision_101(recall, precision) == pytest.approx((26 * 1.0 + 25 * 2 / 3) / 101)
    # VOC all-point: recall rises by 0.25 at rank 1 (envelope 1) and by 0.25 at rank 3 (2/3).
    assert average_precision_voc(recall, precision) == pytest.approx(0.25 + 0.25 * 2 / 3)
    assert average_precision_101(np.zeros(0), np.zeros(0)) == 0.0
