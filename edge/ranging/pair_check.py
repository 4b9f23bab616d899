"""Whether a stereo pair is the right way round: in a rectified pair a point at a finite distance
lies further left in the right view than in the left one (disparity ``x_left - x_right > 0``), on
the same row. Swapped cables or views give negative disparities, which the matcher (searching
``[0, max_disparity_px)`` only) turns into confident wrong matches, or, through a calibration's
rectification made for the other order, rows that do not line up; one image given as both
views gives zero shift everywhere.

ORB features of both views, matched both ways (Hamming distance, cross-checked); a match counts
where both ends lie on the same row within ``ROW_TOL_PX`` and the left end lies right of the
right end. The pair is counted as given and with its views exchanged (each rectified, when a
rectifier is given): a pair that holds far more such matches exchanged than as given is
swapped, one with far more as given is right. Too few matches either way (a blank wall, a dark
frame, a repeating pattern) decide nothing. One image given as both views is told by its pixels.

Pure OpenCV and numpy; a few tens of milliseconds for a 640x480 pair.
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

ROW_TOL_PX = 1.5
MIN_MATCHES = 10  # row-consistent matches of positive shift needed to call a pair swapped
EXCHANGED_RATIO = 3.0  # times as many with the views exchanged as given: swapped
NEG_PX = 0.5  # a shift beyond this counts as positive
SAME_MAX_DIFF = 0.5  # mean absolute difference (grey levels) under which two views are one image
SAME_MIN_STD = 4.0  # ... of a view with something in it (two dark frames are alike, not one image)


def _grey(image: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def _features(image: np.ndarray, n_features: int):
    import cv2

    return cv2.ORB_create(nfeatures=n_features).detectAndCompute(_grey(image), None)


def _matched(fl, fr) -> tuple[np.ndarray, np.ndarray]:
    """Cross-checked matches of two feature sets: (left points, right points), (N, 2) each."""
    import cv2

    (kl, dl), (kr, dr) = fl, fr
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr)
    return (np.array([kl[m.queryIdx].pt for m in matches]).reshape(-1, 2),
            np.array([kr[m.trainIdx].pt for m in matches]).reshape(-1, 2))


def pair_shifts_px(left: np.ndarray, right: np.ndarray, n_features: int = 1000) -> np.ndarray:
    """Horizontal shifts ``x_left - x_right`` (px) of the cross-checked ORB matches of a
    rectified pair that lie on the same row within :data:`ROW_TOL_PX`."""
    pl, pr = _matched(_features(left, n_features), _features(right, n_features))
    same_row = np.abs(pl[:, 1] - pr[:, 1]) <= ROW_TOL_PX
    return pl[same_row, 0] - pr[same_row, 0]


def pair_order_problem(left: np.ndarray, right: np.ndarray,
                       rectify: Optional[Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]] = None,
                       ) -> Optional[str]:
    """``"swapped"`` when the views are the wrong way round, ``"same_image"`` when both are one
    image, ``"ok"`` when the pair is clearly right, None when too few matches tell (a dark or
    blank view, a repeating pattern). ``rectify(left, right)`` turns a raw pair into a rectified
    one (None: the pair comes rectified). One image twice is told by its pixels: two cameras never
    give the same ones (sensor noise), however far the scene."""
    if left.shape == right.shape and float(np.std(_grey(left))) > SAME_MIN_STD and \
            float(np.mean(np.abs(left.astype(np.int16) - right.astype(np.int16)))) < SAME_MAX_DIFF:
        return "same_image"
    if rectify is None:  # cross-checked matches are mutual: exchanged, the same ones mirrored
        shifts = pair_shifts_px(left, right)
        n_given, n_exchanged = int(np.sum(shifts > NEG_PX)), int(np.sum(-shifts > NEG_PX))
    else:  # each order through its own rectification
        n_given = int(np.sum(pair_shifts_px(*rectify(left, right)) > NEG_PX))
        n_exchanged = int(np.sum(pair_shifts_px(*rectify(right, left)) > NEG_PX))
    if n_exchanged >= MIN_MATCHES and n_exchanged >= EXCHANGED_RATIO * max(n_given, 1):
        return "swapped"
    if n_given >= MIN_MATCHES and n_given >= EXCHANGED_RATIO * max(n_exchanged, 1):
        return "ok"
    return None
