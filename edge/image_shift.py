"""The common image shift between two frames (camera shake), voted by track/detection boxes.

:func:`image_shift_px` is what :class:`edge.tracking.Tracker` moves its tracks' last boxes by
before it compares them with a frame's boxes. Its cost is bounded: each track votes with at most
``SHIFT_MAX_VOTES`` detections, so a frame crowded with large, overlapping boxes (a model at a
low confidence, up to ``detector.max_detections`` of them) costs what a few votes per track
cost, not every pair of every pair.
"""

from __future__ import annotations

import numpy as np

# Voters: track/detection pairs of one class whose centres are at most SHIFT_RADIUS box sizes
# (of the track's box, at least SHIFT_RADIUS_MIN_PX) apart, each track's SHIFT_MAX_VOTES nearest;
# a shift is taken when at least SHIFT_MIN_TRACKS tracks vote for it within SHIFT_TOL_PX.
SHIFT_RADIUS, SHIFT_RADIUS_MIN_PX = 1.5, 20.0
SHIFT_TOL_PX = 5.0
SHIFT_MIN_TRACKS = 2
SHIFT_MAX_VOTES = 8


def image_shift_px(track_boxes: np.ndarray, track_classes: np.ndarray, det_boxes: np.ndarray,
                   det_classes: np.ndarray) -> tuple[np.ndarray, bool]:
    """The common shift (dx, dy) in pixels from the tracks' last boxes to this frame's boxes:
    each track votes for the displacement of its centre to the centres of the detections of its
    class within ``SHIFT_RADIUS`` times its box's larger side (at least ``SHIFT_RADIUS_MIN_PX``),
    the ``SHIFT_MAX_VOTES`` nearest of them (a shake moves the track's own object less than the
    gap to most neighbours); the displacement with the most tracks voting within
    ``SHIFT_TOL_PX`` wins (ties: the smaller one), refined as the median of those votes (one per
    track, its nearest). ((0, 0), False) when fewer than ``SHIFT_MIN_TRACKS`` tracks agree: too
    little to tell a shake from objects moving on their own; else (the shift, True)."""
    if len(track_boxes) < SHIFT_MIN_TRACKS or len(det_boxes) == 0:
        return np.zeros(2), False
    tc = (track_boxes[:, :2] + track_boxes[:, 2:]) / 2
    dc = (det_boxes[:, :2] + det_boxes[:, 2:]) / 2
    d = dc[None, :, :] - tc[:, None, :]  # (tracks, detections, 2)
    dist = np.hypot(d[..., 0], d[..., 1])
    size = np.max(track_boxes[:, 2:] - track_boxes[:, :2], axis=1)
    radius = np.maximum(SHIFT_RADIUS * size, SHIFT_RADIUS_MIN_PX)
    ok = (track_classes[:, None] == det_classes[None, :]) & (dist <= radius[:, None])
    if ok.shape[1] > SHIFT_MAX_VOTES:  # keep each track's nearest candidates only
        dist = np.where(ok, dist, np.inf)
        nearest = np.argpartition(dist, SHIFT_MAX_VOTES - 1, axis=1)[:, :SHIFT_MAX_VOTES]
        keep = np.zeros_like(ok)
        np.put_along_axis(keep, nearest, True, axis=1)
        ok &= keep
    rows, cols = np.nonzero(ok)  # row-major: the votes of one track are adjacent
    if len(np.unique(rows)) < SHIFT_MIN_TRACKS:
        return np.zeros(2), False
    votes, voter = d[rows, cols], rows
    # For each candidate shift (each vote), how many tracks have a vote within the tolerance.
    dx = votes[:, 0, None] - votes[None, :, 0]
    dy = votes[:, 1, None] - votes[None, :, 1]
    near = dx * dx + dy * dy <= SHIFT_TOL_PX * SHIFT_TOL_PX
    starts = np.flatnonzero(np.r_[True, voter[1:] != voter[:-1]])
    support = np.logical_or.reduceat(near, starts, axis=1).sum(axis=1)
    best = support.max()
    if best < SHIFT_MIN_TRACKS:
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
