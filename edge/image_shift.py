"""The common image shift between a tracker's last boxes and a frame's detections (camera shake):
:func:`image_shift_px`, used by :mod:`edge.tracking` to compare boxes across a shaken frame."""

from __future__ import annotations

import numpy as np

# The common image shift (camera shake): voted by track/detection pairs of one class whose
# centres are at most _SHIFT_RADIUS box sizes (of the track's box, at least _SHIFT_RADIUS_MIN_PX)
# apart; taken when at least _SHIFT_MIN_TRACKS tracks vote for it within _SHIFT_TOL_PX.
_SHIFT_RADIUS, _SHIFT_RADIUS_MIN_PX = 1.5, 20.0
_SHIFT_TOL_PX = 5.0
_SHIFT_MIN_TRACKS = 2


def image_shift_px(track_boxes: np.ndarray, track_classes: np.ndarray, det_boxes: np.ndarray,
                   det_classes: np.ndarray) -> tuple[np.ndarray, bool]:
    """The common shift (dx, dy) in pixels from the tracks' last boxes to this frame's boxes:
    every track/detection pair of one class whose centres lie within ``_SHIFT_RADIUS`` times the
    track box's larger side (at least ``_SHIFT_RADIUS_MIN_PX``) votes for the displacement of
    their centres; the displacement with the most tracks voting within ``_SHIFT_TOL_PX`` wins
    (ties: the smaller one), refined as the median of those votes (one per track, its nearest).
    ((0, 0), False) when fewer than ``_SHIFT_MIN_TRACKS`` tracks agree: too little to tell a
    shake from objects moving on their own; else (the shift, True)."""
    if len(track_boxes) < _SHIFT_MIN_TRACKS or len(det_boxes) == 0:
        return np.zeros(2), False
    tc = (track_boxes[:, :2] + track_boxes[:, 2:]) / 2
    dc = (det_boxes[:, :2] + det_boxes[:, 2:]) / 2
    d = dc[None, :, :] - tc[:, None, :]  # (tracks, detections, 2)
    size = np.max(track_boxes[:, 2:] - track_boxes[:, :2], axis=1)
    radius = np.maximum(_SHIFT_RADIUS * size, _SHIFT_RADIUS_MIN_PX)
    ok = (track_classes[:, None] == det_classes[None, :]) & (np.hypot(d[..., 0], d[..., 1]) <= radius[:, None])
    rows, cols = np.nonzero(ok)
    if len(np.unique(rows)) < _SHIFT_MIN_TRACKS:
        return np.zeros(2), False
    votes, voter = d[rows, cols], rows
    # For each candidate shift (each vote), how many tracks have a vote within the tolerance.
    near = np.hypot(*(votes[:, None, :] - votes[None, :, :]).transpose(2, 0, 1)) <= _SHIFT_TOL_PX
    support = ((near.astype(np.int64) @ (voter[:, None] == np.arange(len(track_boxes)))) > 0).sum(axis=1)
    best = support.max()
    if best < _SHIFT_MIN_TRACKS:
        return np.zeros(2), False
    cands = np.nonzero(support == best)[0]
    k = cands[np.argmin(np.hypot(votes[cands, 0], votes[cands, 1]))]
    inliers = np.nonzero(near[k])[0]
    chosen = {}
    for j in inliers:  # one vote per track: the one nearest the candidate
        e = float(np.hypot(*(votes[j] - votes[k])))
        if voter[j] not in chosen or e < chosen[voter[j]][0]:
            chosen[voter[j]] = (e, j)
    return np.median(votes[[j for _, j in chosen.values()]], axis=0), True
