"""Track IDs: the same object keeps the same ``track_id`` from frame to frame.

:class:`Tracker` associates each frame's targets with the live tracks of the same class, greedily
by the IoU of their ``box_xyxy`` (highest first, at least ``iou_min``, each track and each target
used once). A target left over starts a new track; a track left without a target for more than
``max_missed`` consecutive frames is dropped.

What it deliberately does not do: it never predicts or coasts (a track without a detection in
this frame sends nothing, so nothing predicted is ever sent as if measured; ``FLAG_PREDICTED``
stays unused), and it never smooths ranges (an average lags and sends values no frame measured).
It only sets ``track_id``; every other field of a target passes through as it came.

Ids are 1..65535 (the wire's uint16, 0 meaning untracked); they count up, wrap past 65535 back
to 1, and skip any id that is still alive.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from edge.errors import ConfigError
from edge.metrics import box_iou_xyxy, greedy_match
from edge.types import Target

log = logging.getLogger(__name__)

TRACK_ID_MIN = 1
TRACK_ID_MAX = 0xFFFF


@dataclass
class _Track:
    track_id: int
    class_id: int
    box_xyxy: tuple[float, float, float, float]
    missed: int = 0  # consecutive frames without a detection


class Tracker:
    """Gives targets stable track ids by class-gated greedy IoU association.

    ``iou_min`` in (0, 1]: the least IoU between a track's last box and a new box to be the same
    object. ``max_missed`` >= 0: how many consecutive frames a track may go undetected and keep
    its id. ``first_track_id`` is the first id handed out (1 unless a test wants to start near
    the wrap).
    """

    def __init__(self, iou_min: float = 0.3, max_missed: int = 3, *, first_track_id: int = TRACK_ID_MIN) -> None:
        if isinstance(iou_min, bool) or not isinstance(iou_min, (int, float)) or not 0.0 < float(iou_min) <= 1.0:
            raise ConfigError(f"tracking.iou_min: {iou_min!r} is not in (0, 1]")
        if isinstance(max_missed, bool) or not isinstance(max_missed, int) or max_missed < 0:
            raise ConfigError(f"tracking.max_missed: {max_missed!r} is not an integer >= 0")
        if isinstance(first_track_id, bool) or not isinstance(first_track_id, int) \
                or not TRACK_ID_MIN <= first_track_id <= TRACK_ID_MAX:
            raise ConfigError(
                f"Tracker first_track_id: {first_track_id!r} is not in {TRACK_ID_MIN}..{TRACK_ID_MAX}")
        self.iou_min = float(iou_min)
        self.max_missed = max_missed
        self._next_id = first_track_id
        self._tracks: dict[int, _Track] = {}  # by track id, oldest first
        self._last_t_ns: Optional[int] = None

    @property
    def live_track_ids(self) -> frozenset[int]:
        """Ids of the tracks alive now (matched this frame or missed at most ``max_missed``)."""
        return frozenset(self._tracks)

    def reset(self) -> None:
        """Forget every track. The id counter goes on, so a receiver never sees a new object
        under an id it saw a moment ago."""
        self._tracks = {}
        self._last_t_ns = None

    def _new_id(self) -> int:
        if len(self._tracks) >= TRACK_ID_MAX:
            raise OverflowError(f"Tracker: all {TRACK_ID_MAX} track ids are alive")
        tid = self._next_id
        while tid in self._tracks:
            tid = TRACK_ID_MIN if tid >= TRACK_ID_MAX else tid + 1
        self._next_id = TRACK_ID_MIN if tid >= TRACK_ID_MAX else tid + 1
        return tid

    def update(self, targets: Sequence[Target], t_mono_ns: int) -> list[Target]:
        """Associate this frame's targets with the live tracks; return new Targets (same order,
        every field but ``track_id`` untouched). A frame older than the last one starts a new
        timeline: the tracks are forgotten first."""
        if self._last_t_ns is not None and t_mono_ns < self._last_t_ns:
            log.info("tracker: frame time went back (%d < %d ns), tracks reset", t_mono_ns, self._last_t_ns)
            self.reset()
        self._last_t_ns = int(t_mono_ns)

        ids: list[int] = [0] * len(targets)
        tracks_by_class: dict[int, list[_Track]] = {}
        for trk in self._tracks.values():
            tracks_by_class.setdefault(trk.class_id, []).append(trk)
        targets_by_class: dict[int, list[int]] = {}
        for i, t in enumerate(targets):
            targets_by_class.setdefault(int(t.class_id), []).append(i)

        matched: set[int] = set()  # track ids
        for cid, tgt_idx in targets_by_class.items():
            tracks = tracks_by_class.get(cid)
            if not tracks:
                continue
            iou = box_iou_xyxy(
                np.array([trk.box_xyxy for trk in tracks], dtype=np.float64),
                np.array([targets[i].box_xyxy for i in tgt_idx], dtype=np.float64),
            )
            for r, c in greedy_match(iou, self.iou_min):
                trk, i = tracks[r], tgt_idx[c]
                trk.box_xyxy = _box_tuple(targets[i].box_xyxy)
                trk.missed = 0
                matched.add(trk.track_id)
                ids[i] = trk.track_id

        for tid in list(self._tracks):
            if tid not in matched:
                trk = self._tracks[tid]
                trk.missed += 1
                if trk.missed > self.max_missed:
                    del self._tracks[tid]

        for i, t in enumerate(targets):
            if ids[i] == 0:
                tid = self._new_id()
                self._tracks[tid] = _Track(tid, int(t.class_id), _box_tuple(t.box_xyxy))
                ids[i] = tid
        return [dataclasses.replace(t, track_id=tid) for t, tid in zip(targets, ids)]


def _box_tuple(box_xyxy) -> tuple[float, float, float, float]:
    x1, y1, x2, y2 = (float(v) for v in box_xyxy)
    return (x1, y1, x2, y2)
