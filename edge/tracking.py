"""Tracks: the same object keeps the same ``track_id`` from frame to frame, and its position is
filtered over time.

:class:`Tracker` associates each frame's targets with the live tracks in two stages, in the
manner of ByteTrack (Zhang et al., "ByteTrack: Multi-Object Tracking by Associating Every
Detection Box"): first the detections of at least ``high_confidence`` against every live track,
then the weaker ones (``low_confidence`` up to ``high_confidence``) against the tracks left. A
weak detection continues a track but never starts one, and one that continues none is dropped
(ByteTrack's background); below ``low_confidence`` a detection is not used at all. Only strong
detections start tracks.

Camera shake moves every box of a frame alike (1 deg of pitch is ~10 px at a 600 px focal
length), often by more than a small or distant box's height, so that a stacked neighbour's box
overlaps a track's last box better than its own object's. Before associating, the tracker
estimates that common image shift from the boxes themselves (camera-motion compensation in the
manner of BoT-SORT: Aharon, Orfaig and Bobrovsky, "BoT-SORT: Robust Associations Multi-Pedestrian
Tracking", who register whole images; here the votes are box displacements): every pair of a
track and a detection of its class close by votes for the displacement between their centres,
and the displacement that most tracks agree on is taken, refined as the median of its voters
(:func:`edge.image_shift.image_shift_px`). Overlaps are computed with the
tracks' boxes moved by it. Where too few tracks are in view to measure the shake, a track and a
detection of its class left over by every stage below, whose centres lie within
``_LONE_RADIUS_PX`` and each of which is the other's only candidate there, are paired (a lone
small label shaken off its last box, its range too noisy to gate).

A pair is possible when the class is the same and the boxes overlap by at least ``iou_min``, or
when the smaller of the two boxes lies within the larger (at least ``_CONTAIN_MIN`` of its area
inside): an occluder that cuts one side of a box leaves a smaller box inside the track's last one
(and the whole box, when the occluder has gone, holds the cut one), which overlaps it by less
than ``iou_min`` but is the same object (a cut box's range is then gated, below).
Possible pairs are taken greedily best first, by IoU plus a bonus for 3D agreement (the track's
predicted position and the measured one: ``0.5 * (1 - d2 / gate_chi2)`` for a squared Mahalanobis
distance d2 within the gate). Overlap leads: in a stack of like boxes at one range, or a cluster
of tomatoes, a neighbour's detection agrees in 3D about as well as the track's own one, and
ranking 3D agreement first hands tracks their neighbours' detections. The bonus decides between
boxes that overlap a track alike (two objects crossing). A box cut by an occluder still continues
its track (the track counts as seen), but its range is gated and not fused. After both stages
the strong detections left are paired with the filtered tracks left by 3D agreement alone,
nearest first, whatever the overlap: camera shake moves a small box (a shelf label) by more
than its size from one frame to the next, while its position stays where the track predicts it.

A track missed for more than ``max_missed`` frames is lost: not sent, but kept for
``keep_lost_frames`` frames in all (ByteTrack's track buffer; off by default: on the simulated
sequences a lost track's grown prediction takes a neighbour as often as its own object back), so
that an object that was hidden or undetected for a while gets its own id back. Only a filtered
track can be found again (any other ends once it is lost), and only by 3D agreement: after both
stages and the 3D stage above, the strong detections still left are paired with the lost tracks
whose predicted position gates them (the filter has fused ``gate_after`` measurements), nearest
first. Its last box says nothing after several frames of robot motion, and a lost track never
takes a detection an active track can use.

A missed track is a duplicate, and ends at once, when a detection of its class that went to
another track overlaps its box by ``iou_min``, or agrees with its predicted position where its
filter gates (has fused ``gate_after`` measurements; a younger one's prediction is too wide to
tell neighbours apart): its object is continued by that track. Coasted, it would be sent as a
second target for one object and take the object back (a new id for the receiver) as soon as
the other track missed a frame. Only a track never seen apart from the missed one counts:
two tracks are seen apart, as two objects, when both are continued or started in one frame and
their filters (both gating) put them farther apart than the gate, or, without that, their boxes
are no possible pair (below). A detector's double box of one object is never seen apart (both
tracks fuse the same object), nor is a track that took the object over while it was missed; in
a cluster of tomatoes, one hidden behind its neighbour lies within the neighbour's gate along
the line of sight, but the two were seen apart, and it keeps its track through the occlusion.

Every track with a position has a constant-velocity Kalman filter in the robot frame
(:mod:`edge.filter3d`), fed with each measurement's own covariance: the target's ``sigma_m``
along the line of sight from the camera (the mount pose's optical centre) and
``range * tan(bearing_sigma)`` across it. Only the per-frame part of the sigma
(``sigma_frame_m`` where the ranger splits it) is fused; the persistent rest (an object's size
against its class's, say) is added back to the sent sigma, since no average over frames removes
it. A new filter's velocity prior (``velocity_prior``): ``tracks`` starts it at the median
velocity of its class's other active tracks (:meth:`Tracker._shared_velocity`), since in the
robot frame whatever stands still moves with the robot, alike; ``zero`` (also where too few such
tracks are in view, and on a restart after gating) at zero with ``speed_sigma_mps``. With
``send: filtered`` the filter's position, its range from the camera and the range's 1-sigma are sent; a target without a position this frame is sent as measured (unknown), its
track goes on by box. A track whose measurements were gated for more than ``max_missed`` frames
in a row (at least one) restarts its filter from the measurement, its velocity at zero with
``speed_sigma_mps``: the prediction had lost the object; but a measurement far less sure than the
track's own (:meth:`CVFilter3D.could_replace`: a half-hidden box) does so only after three times
as many. A missed track with a filter is coasted: sent as predicted (``FLAG_PREDICTED``, status
``predicted``, with its last detection's box, class, confidence and method) for up to
``max_missed`` frames, then it ends; but only once its filter has fused ``_COAST_AFTER``
measurements (before that its velocity rests on a few noisy differences and its prediction is
worse than nothing; such a track is kept, unsent, for the same frames). With
``predict_to_send`` the sent position is predicted to the time of sending (the tracker's clock
when it returns) instead of the capture time.

Ids are 1..65535 (the wire's uint16, 0 meaning untracked); they count up, wrap past 65535 back
to 1, and skip any id that is still alive.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from edge.camera_model import MountPose
from edge.errors import ConfigError
from edge.filter3d import CHI2_3DOF_99, CVFilter3D, as_point, measurement_covariance, range_sigma_m
from edge.image_shift import image_shift_px
from edge.metrics import box_overlap_xyxy, greedy_match, iou_of_overlap
from edge.results import sort_nearest_first
from edge.types import FLAG_CLAMPED, FLAG_PREDICTED, Target

log = logging.getLogger(__name__)

TRACK_ID_MIN = 1
TRACK_ID_MAX = 0xFFFF
SEND_MODES = ("filtered", "raw")
VELOCITY_PRIORS = ("tracks", "zero")
# shared velocity prior: tracks it needs, measurements each has fused, least 1-sigma (m/s)
_SHARED_MIN_TRACKS, _SHARED_MIN_FUSED, _SHARED_FLOOR_MPS = 2, 5, 0.3

# Pair scores for the greedy matcher: tier + a value in [0, 1] (higher is better).
_TIER_NO_3D, _W_3D = 2.0, 0.5
# Measurements a track's filter must have fused before a miss is coasted: its velocity rests on
# the differences of noisy positions, and after a few of them (or a wrong pairing among them) a
# prediction a few frames on is further off than nothing at all.
_COAST_AFTER = 6
# A detection box with at least this share of its area inside a track's box, or the other way
# round, may continue it (a box cut back by an occluder, or whole again); it ranks below any pair
# that overlaps by iou_min.
_CONTAIN_MIN = 0.8
# A track and a detection of its class whose centres are this close, each the other's only
# candidate, are paired when nothing else paired them and the frame's shake could not be measured:
# about what 1-2 deg of camera shake moves a box at a 600 px focal length.
_LONE_RADIUS_PX = 20.0
_NO_PAIR = -1.0


def _iou_and_inside(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, M) IoU of the boxes ``a`` (N, 4) and ``b`` (M, 4), and the share of the smaller box
    of each pair that lies inside the larger (0 where one has no area)."""
    inter, area_a, area_b = box_overlap_xyxy(a_xyxy, b_xyxy)
    smaller = np.minimum(area_a[:, None], area_b[None, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        inside = np.where(smaller > 0, inter / smaller, 0.0)
    return iou_of_overlap(inter, area_a, area_b), inside


@dataclass
class _Track:
    track_id: int
    class_id: int
    last: Target  # the last detection's target, as measured
    missed: int = 0  # consecutive frames without a detection (lost above the tracker's max_missed)
    gated: int = 0  # consecutive measurements outside the gate
    kf: Optional[CVFilter3D] = None
    persistent_sigma_m: float = 0.0  # of the last measurement fused: what no filter averages away
    apart: set = dataclasses.field(default_factory=set)  # ids of the tracks seen apart from it: other objects


def _check_fraction(name: str, v, lo_open: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
            (0.0 < float(v) if lo_open else 0.0 <= float(v)) and float(v) <= 1.0):
        raise ConfigError(f"tracking.{name}: {v!r} is not in {'(0' if lo_open else '[0'}, 1]")
    return float(v)


def _check_positive(name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
        raise ConfigError(f"tracking.{name}: {v!r} is not a finite number > 0")
    return float(v)


class Tracker:
    """Two-stage association, stable ids and a per-track 3D filter (see the module docstring).

    ``iou_min`` in (0, 1]: the least IoU between a track's last box and a new box to be the same
    object. ``max_missed`` >= 0: how many consecutive frames a track may go undetected (coasting)
    and stay active. ``keep_lost_frames`` >= ``max_missed`` (None: ``max_missed``, nothing kept
    after coasting): how many it is kept in all, unsent, to be found again by its predicted
    position. ``mount``: the camera's pose on the robot (its optical centre is where the
    lines of sight start). ``filter`` False: ids only, every field passed through as measured and
    nothing coasted. ``send`` ``raw``: the filter runs (for association) but what was measured is
    sent, and nothing is coasted. ``first_track_id`` is the first id handed out (1 unless a test
    wants to start near the wrap); ``clock_ns`` is the send-time clock of ``predict_to_send``.
    """

    def __init__(self, iou_min: float = 0.2, max_missed: int = 3, *, keep_lost_frames: Optional[int] = None,
                 mount: Optional[MountPose] = None,
                 filter: bool = True, send: str = "filtered", high_confidence: float = 0.25,
                 low_confidence: float = 0.1, accel_sigma_mps2: float = 1.0, speed_sigma_mps: float = 2.0,
                 bearing_sigma_deg: float = 1.0, gate_chi2: float = CHI2_3DOF_99, predict_to_send: bool = False,
                 velocity_prior: str = "tracks", first_track_id: int = TRACK_ID_MIN, clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.iou_min = _check_fraction("iou_min", iou_min, lo_open=True)
        if isinstance(max_missed, bool) or not isinstance(max_missed, int) or max_missed < 0:
            raise ConfigError(f"tracking.max_missed: {max_missed!r} is not an integer >= 0")
        keep_lost_frames = max_missed if keep_lost_frames is None else keep_lost_frames
        if isinstance(keep_lost_frames, bool) or not isinstance(keep_lost_frames, int) or keep_lost_frames < max_missed:
            raise ConfigError(f"tracking.keep_lost_frames: {keep_lost_frames!r} is not an integer >= max_missed "
                              f"({max_missed})")
        if isinstance(first_track_id, bool) or not isinstance(first_track_id, int) \
                or not TRACK_ID_MIN <= first_track_id <= TRACK_ID_MAX:
            raise ConfigError(f"Tracker first_track_id: {first_track_id!r} is not in {TRACK_ID_MIN}..{TRACK_ID_MAX}")
        if send not in SEND_MODES:
            raise ConfigError(f"tracking.send: {send!r} is not one of {', '.join(SEND_MODES)}")
        if velocity_prior not in VELOCITY_PRIORS:
            raise ConfigError(f"tracking.velocity_prior: {velocity_prior!r} is not one of {', '.join(VELOCITY_PRIORS)}")
        self.velocity_prior = velocity_prior
        self.high_confidence = _check_fraction("high_confidence", high_confidence)
        self.low_confidence = _check_fraction("low_confidence", low_confidence)
        if self.low_confidence > self.high_confidence:
            raise ConfigError(f"tracking.low_confidence: {low_confidence!r} is above high_confidence "
                              f"{high_confidence!r}")
        self.accel_sigma_mps2 = _check_positive("accel_sigma_mps2", accel_sigma_mps2)
        self.speed_sigma_mps = _check_positive("speed_sigma_mps", speed_sigma_mps)
        self.bearing_sigma_rad = math.radians(_check_positive("bearing_sigma_deg", bearing_sigma_deg))
        if not self.bearing_sigma_rad < math.pi / 4:
            raise ConfigError(f"tracking.bearing_sigma_deg: {bearing_sigma_deg!r} is not below 45")
        self.gate_chi2 = _check_positive("gate_chi2", gate_chi2)
        self.max_missed = max_missed
        self.keep_lost_frames = keep_lost_frames
        self.filter, self.send, self.predict_to_send = bool(filter), send, bool(predict_to_send)
        self.mount = mount if mount is not None else MountPose()
        self._camera_m = self.mount.t_robot_m
        self._clock_ns = clock_ns
        self._next_id = first_track_id
        self._tracks: dict[int, _Track] = {}  # by track id, oldest first
        self._last_t_ns: Optional[int] = None
        self._shift_px = np.zeros(2)  # this frame's common image shift of the tracks' boxes
        self._shift_measured = False  # whether enough tracks agreed on it
        self.gated_total = 0  # measurements not fused because they fell outside the gate

    @property
    def live_track_ids(self) -> frozenset[int]:
        """Ids of the tracks alive now: matched this frame, missed (coasted) or lost (kept to be
        found again); none of them is handed out to a new track."""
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

    # ----- the measurement model ------------------------------------------------------------
    def _measurement(self, t: Target) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """A target's robot-frame position and the covariance of its per-frame error (range
        sigma ``sigma_frame_m``, else ``sigma_m``); None without a position, or without a finite
        sigma (nothing to weigh it by)."""
        z = as_point(t.xyz_robot_m)
        if z is None or t.sigma_m is None or not math.isfinite(t.sigma_m) or t.sigma_m < 0:
            return None
        if not np.linalg.norm(z - self._camera_m) > 0:
            return None
        sigma = float(t.sigma_m) if t.sigma_frame_m is None else min(float(t.sigma_frame_m), float(t.sigma_m))
        sigma = max(sigma, 1e-4)  # a zero sigma would make the covariance singular
        return z, measurement_covariance(z, self._camera_m, sigma, self.bearing_sigma_rad)

    @staticmethod
    def _persistent_sigma_m(t: Target) -> float:
        """The part of a measurement's range sigma that stays with the object from frame to
        frame: ``sqrt(sigma_m^2 - sigma_frame_m^2)`` (0 when not split)."""
        if t.sigma_frame_m is None or t.sigma_m is None:
            return 0.0
        return math.sqrt(max(0.0, float(t.sigma_m) ** 2 - float(t.sigma_frame_m) ** 2))

    # ----- association ----------------------------------------------------------------------
    def _scores(self, tracks: list[_Track], targets: Sequence[Target], idx: list[int],
                meas: list[Optional[tuple[np.ndarray, np.ndarray]]], t_ns: int, by_3d: bool = False) -> np.ndarray:
        """Pair scores of one class's tracks (rows) and detections (columns); ``_NO_PAIR`` where
        the boxes overlap less than ``iou_min``. With ``by_3d`` the boxes need not overlap: only
        the pairs whose 3D positions agree are possible, scored by how well."""
        trk_boxes = np.array([trk.last.box_xyxy for trk in tracks], dtype=np.float64).reshape(-1, 4) \
            + np.tile(self._shift_px, 2)
        det_boxes = np.array([targets[i].box_xyxy for i in idx], dtype=np.float64).reshape(-1, 4)
        # the smaller box's share inside the larger: cut back by an occluder, or whole again
        iou, inside = _iou_and_inside(trk_boxes, det_boxes)
        score = np.full(iou.shape, _NO_PAIR)
        preds: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        if by_3d:
            candidates = np.ones(iou.shape, dtype=bool)
        else:
            candidates = (iou >= self.iou_min) | (inside >= _CONTAIN_MIN)
            iou = np.where(iou >= self.iou_min, iou, iou - 1.0)  # a contained box ranks below every overlap
        for r, c in zip(*np.nonzero(candidates)):
            trk, m = tracks[r], meas[idx[c]]
            if trk.kf is None or m is None:
                if not by_3d:
                    score[r, c] = _TIER_NO_3D + iou[r, c]
                continue
            if r not in preds:
                preds[r] = trk.kf.predicted(t_ns)
            x, P = preds[r]
            z, R = m
            y = z - x[:3]
            d2 = float(y @ np.linalg.solve(P[:3, :3] + R, y))
            if by_3d:
                if d2 <= self.gate_chi2:
                    score[r, c] = 1.0 - d2 / self.gate_chi2
            else:
                score[r, c] = _TIER_NO_3D + iou[r, c] + _W_3D * max(0.0, 1.0 - d2 / self.gate_chi2)
        return score

    def _associate(self, tracks: list[_Track], targets: Sequence[Target], idx: list[int],
                   meas, t_ns: int, by_3d: bool = False) -> list[tuple[_Track, int]]:
        """Greedy best-first pairs of ``tracks`` and the detections ``idx``, class by class."""
        by_class: dict[int, list[_Track]] = {}
        for trk in tracks:
            by_class.setdefault(trk.class_id, []).append(trk)
        dets_by_class: dict[int, list[int]] = {}
        for i in idx:
            dets_by_class.setdefault(int(targets[i].class_id), []).append(i)
        pairs = []
        for cid, det_idx in dets_by_class.items():
            cls_tracks = by_class.get(cid)
            if not cls_tracks:
                continue
            score = self._scores(cls_tracks, targets, det_idx, meas, t_ns, by_3d)
            pairs += [(cls_tracks[r], det_idx[c]) for r, c in greedy_match(score, 0.0)]
        return pairs

    # ----- one frame ------------------------------------------------------------------------
    def update(self, targets: Sequence[Target], t_mono_ns: int) -> list[Target]:
        """Associate this frame's targets with the live tracks; return the targets to send,
        nearest first: the detections used (with ids, filtered values where filtering), then
        the coasted tracks. A frame older than the last one starts a new timeline: the tracks
        are forgotten first."""
        t_ns = int(t_mono_ns)
        if self._last_t_ns is not None and t_ns < self._last_t_ns:
            log.info("tracker: frame time went back (%d < %d ns), tracks reset", t_ns, self._last_t_ns)
            self.reset()
        self._last_t_ns = t_ns

        meas = [self._measurement(t) if self.filter else None for t in targets]
        high = [i for i, t in enumerate(targets) if t.confidence >= self.high_confidence]
        low = [i for i, t in enumerate(targets) if self.low_confidence <= t.confidence < self.high_confidence]
        live = [trk for trk in self._tracks.values() if trk.missed <= self.max_missed]
        lost = [trk for trk in self._tracks.values() if trk.missed > self.max_missed]
        seen = [trk for trk in live if trk.missed == 0]  # boxes of the last frame: one shake apart
        self._shift_px, self._shift_measured = image_shift_px(
            np.array([trk.last.box_xyxy for trk in seen], dtype=np.float64).reshape(-1, 4),
            np.array([trk.class_id for trk in seen], dtype=np.int64),
            np.array([targets[i].box_xyxy for i in high + low], dtype=np.float64).reshape(-1, 4),
            np.array([int(targets[i].class_id) for i in high + low], dtype=np.int64))
        pairs = self._associate(live, targets, high, meas, t_ns)
        taken = {id(trk) for trk, _ in pairs}
        pairs += self._associate([trk for trk in live if id(trk) not in taken], targets, low, meas, t_ns)
        # Last, the strong detections left against the filtered tracks left, by 3D position alone:
        # camera shake moves a small box by more than its size between frames, so the boxes no
        # longer overlap although the object is where its track predicts it.
        taken = {id(trk) for trk, _ in pairs}
        used = {i for _, i in pairs}
        pairs += self._associate([trk for trk in live if id(trk) not in taken and trk.kf is not None], targets,
                                 [i for i in high if i not in used], meas, t_ns, by_3d=True)
        # Then a track and a detection left alone near each other: each the other's only candidate
        # of its class within the shake radius (a small box shaken off its last box, where too few
        # tracks are in view to measure the shake and its range is too noisy to gate).
        taken = {id(trk) for trk, _ in pairs}
        used = {i for _, i in pairs}
        if not self._shift_measured:
            pairs += self._lone_pairs([trk for trk in live if id(trk) not in taken and trk.missed == 0], targets,
                                      [i for i in high if i not in used])
        # Then the lost tracks, by 3D position alone, where their filters gate.
        used = {i for _, i in pairs}
        pairs += self._associate([trk for trk in lost if self._findable(trk)], targets,
                                 [i for i in high if i not in used], meas, t_ns, by_3d=True)

        out: dict[int, Target] = {}  # by input index
        matched: set[int] = set()
        for trk, i in pairs:
            matched.add(trk.track_id)
            trk.missed = 0
            out[i] = self._continue(trk, targets[i], meas[i], t_ns)
        coasted = []
        for tid in list(self._tracks):
            if tid in matched:
                continue
            trk = self._tracks[tid]
            trk.missed += 1
            if trk.missed > self.keep_lost_frames or (trk.missed > self.max_missed and not self._findable(trk)) \
                    or self._duplicate(trk, targets, pairs, meas, t_ns):
                self._end(tid)
            elif trk.missed > self.max_missed:
                continue  # lost: kept, unsent, to be found again by its predicted position
            elif trk.kf is not None and self.send == "filtered" and trk.kf.n_fused >= _COAST_AFTER:
                coasted.append(self._coasted(trk, t_ns))
        used = {i for _, i in pairs}
        for i in high:
            if i not in used:
                tid = self._new_id()
                trk = _Track(tid, int(targets[i].class_id), targets[i])
                self._tracks[tid] = trk
                out[i] = self._continue(trk, targets[i], meas[i], t_ns)
                matched.add(tid)
        self._mark_apart([self._tracks[tid] for tid in matched])
        return sort_nearest_first([out[i] for i in sorted(out)] + coasted)

    def _lone_pairs(self, tracks: list[_Track], targets: Sequence[Target], idx: list[int]) -> list[tuple[_Track, int]]:
        """Pairs of a track and a detection of its class whose centres lie within
        ``_LONE_RADIUS_PX`` of each other, where each is the other's only candidate."""
        if not tracks or not idx:
            return []
        tb = np.array([trk.last.box_xyxy for trk in tracks], dtype=np.float64).reshape(-1, 4)
        db = np.array([targets[i].box_xyxy for i in idx], dtype=np.float64).reshape(-1, 4)
        dxy = ((db[None, :, :2] + db[None, :, 2:]) - (tb[:, None, :2] + tb[:, None, 2:])) / 2
        d = np.hypot(dxy[..., 0], dxy[..., 1])
        same = np.array([trk.class_id for trk in tracks])[:, None] == np.array([int(targets[i].class_id)
                                                                                 for i in idx])[None, :]
        near = same & (d <= _LONE_RADIUS_PX)
        # each must be alone: no other track of the class near the detection, no other detection near the track
        alone = near & (near.sum(axis=1, keepdims=True) == 1) & (near.sum(axis=0, keepdims=True) == 1)
        return [(tracks[r], idx[c]) for r, c in zip(*np.nonzero(alone))]

    def _end(self, tid: int) -> None:
        """Forget track ``tid`` (and that others were seen apart from it: its id may return)."""
        del self._tracks[tid]
        for trk in self._tracks.values():
            trk.apart.discard(tid)

    def _mark_apart(self, tracks: list[_Track]) -> None:
        """Note which of this frame's continued or new tracks of a class are other objects: two
        whose filters both gate with positions farther apart than the gate (squared Mahalanobis
        distance of the difference over the sum of both covariances above ``gate_chi2``), or,
        without that, whose boxes are no possible pair (IoU below ``iou_min``, neither box inside
        the other). A detector's double box of one object is neither: its tracks' filters fuse
        the same object and agree."""
        by_class: dict[int, list[_Track]] = {}
        for trk in tracks:
            by_class.setdefault(trk.class_id, []).append(trk)
        for group in by_class.values():
            if len(group) < 2:
                continue
            boxes = np.array([trk.last.box_xyxy for trk in group], dtype=np.float64)
            iou, inside = _iou_and_inside(boxes, boxes)
            apart = (iou < self.iou_min) & (inside < _CONTAIN_MIN)
            gating = np.array([self._findable(trk) for trk in group])
            if gating.sum() >= 2:
                g = np.nonzero(gating)[0]
                x = np.array([group[k].kf.position_m for k in g])
                P = np.array([group[k].kf.position_cov for k in g])
                d = x[:, None, :] - x[None, :, :]
                S = P[:, None] + P[None, :] + np.eye(3) * 1e-12
                d2 = np.einsum("ijk,ijk->ij", d, np.linalg.solve(S, d[..., None])[..., 0])
                apart[np.ix_(g, g)] = d2 > self.gate_chi2
            for a, b in zip(*np.nonzero(np.triu(apart, 1))):
                group[a].apart.add(group[b].track_id)
                group[b].apart.add(group[a].track_id)

    @staticmethod
    def _findable(trk: _Track) -> bool:
        """Whether a lost track can be found again: only by its predicted position, so only
        with a filter that gates."""
        return trk.kf is not None and trk.kf.n_fused >= trk.kf.gate_after

    def _duplicate(self, trk: _Track, targets: Sequence[Target], pairs, meas, t_ns: int) -> bool:
        """Whether a missed track's object is continued by another track this frame: a detection
        of its class given to another track overlaps its box by ``iou_min`` or agrees with its
        predicted position (where its filter gates). Such a track would be coasted as a second
        target for one object, and take it back as soon as the other track misses a frame; it
        ends instead. Only other tracks never seen apart from it count (``_mark_apart``)."""
        idx = [i for other, i in pairs if int(targets[i].class_id) == trk.class_id
               and other.track_id not in trk.apart]
        if not idx:
            return False
        overlaps = self._scores([trk], targets, idx, meas, t_ns)[0] >= 0.0
        if not self._findable(trk):
            return bool(np.any(overlaps))
        # A track whose filter gates is a duplicate only where the detection is where it predicts
        # its object: in a cluster of like objects (tomatoes) a neighbour's box overlaps a briefly
        # hidden object's, but its position is the neighbour's.
        agrees = self._scores([trk], targets, idx, meas, t_ns, by_3d=True)[0] >= 0.0
        unplaced = np.array([meas[i] is None for i in idx])
        return bool(np.any(agrees | (overlaps & unplaced)))

    def _continue(self, trk: _Track, t: Target, m, t_ns: int) -> Target:
        """Fuse the track's new detection and make the target to send."""
        trk.last = t
        if m is not None:
            z, R = m
            fused = True
            if trk.kf is None:
                trk.kf = self._new_filter(z, R, t_ns, trk)
            elif trk.kf.update(z, R, t_ns):
                trk.gated = 0
            else:
                fused = False
                trk.gated += 1
                self.gated_total += 1
                n = max(1, self.max_missed)
                if trk.gated > n and (trk.kf.could_replace(z, R, self._camera_m) or trk.gated > 3 * n):
                    trk.kf, trk.gated, fused = self._new_filter(z, R, t_ns, trk, shared=False), 0, True
            if fused:
                trk.persistent_sigma_m = self._persistent_sigma_m(t)
        elif trk.kf is not None:
            trk.kf.predict(t_ns)
        if self.send == "filtered" and trk.kf is not None and m is not None:
            return self._filtered(dataclasses.replace(t, track_id=trk.track_id), trk, t_ns)
        return dataclasses.replace(t, track_id=trk.track_id)

    def _new_filter(self, z: np.ndarray, R: np.ndarray, t_ns: int, trk: _Track, shared: bool = True) -> CVFilter3D:
        v, var = (self._shared_velocity(t_ns, trk) if shared and self.velocity_prior == "tracks"
                  else (None, None))
        return CVFilter3D(z, R, t_ns, accel_sigma_mps2=self.accel_sigma_mps2,
                          speed_sigma_mps=self.speed_sigma_mps, gate_chi2=self.gate_chi2,
                          velocity_mps=v, velocity_var=var)

    def _shared_velocity(self, t_ns: int, trk: _Track) -> tuple[Optional[np.ndarray], Optional[np.ndarray]]:
        """``trk``'s velocity prior: the per-axis median velocity at ``t_ns`` of its class's other
        active tracks (seen or coasting, ``_SHARED_MIN_FUSED`` fused); variance: their spread
        (1.4826 MAD; a turn's spread too) squared + their median own variance + the floor squared
        (a walker stays in the gate). ``(None, None)`` under ``_SHARED_MIN_TRACKS`` of them."""
        vs, vars_ = [], []
        for other in self._tracks.values():
            kf = other.kf
            if other is trk or other.class_id != trk.class_id or kf is None or kf.n_fused < _SHARED_MIN_FUSED \
                    or other.missed > self.max_missed:
                continue
            x, P = kf.predicted(t_ns)
            vs.append(x[3:])
            vars_.append(np.diag(P)[3:])
        if len(vs) < _SHARED_MIN_TRACKS:
            return None, None
        vs_a, var_a = np.asarray(vs), np.asarray(vars_)
        v = np.median(vs_a, axis=0)
        spread = 1.4826 * np.median(np.abs(vs_a - v), axis=0)
        return v, spread ** 2 + np.median(var_a, axis=0) + _SHARED_FLOOR_MPS ** 2

    def _filtered(self, t: Target, trk: _Track, t_ns: int) -> Target:
        """``t`` with the filter's position, range and range sigma (at the send time with
        ``predict_to_send``). The sigma is the filter's along the line of sight with the
        measurements' persistent part added: averaging over frames does not remove that."""
        kf = trk.kf
        x, P = kf.predicted(max(t_ns, self._clock_ns())) if self.predict_to_send else (kf.x, kf.P)
        p = x[:3]
        try:
            r, sigma_filter = range_sigma_m(p, P[:3, :3], self._camera_m)
        except ValueError:  # the estimate is at the camera itself: no line of sight, no range
            return dataclasses.replace(t, xyz_robot_m=None, xyz_cam_m=None, range_m=None, sigma_m=None,
                                       sigma_frame_m=None)
        sigma = math.hypot(sigma_filter, trk.persistent_sigma_m)
        cam = self.mount.robot_to_cam(p)
        return dataclasses.replace(t, xyz_robot_m=tuple(float(v) for v in p), xyz_cam_m=tuple(float(v) for v in cam),
                                   range_m=r, sigma_m=sigma, sigma_frame_m=None)

    def _coasted(self, trk: _Track, t_ns: int) -> Target:
        """The target of a missed track: its filter predicted to this frame, flagged."""
        trk.kf.predict(t_ns)
        t = dataclasses.replace(trk.last, track_id=trk.track_id, status="predicted",
                                flags=(int(trk.last.flags) & ~FLAG_CLAMPED) | FLAG_PREDICTED)
        return self._filtered(t, trk, t_ns)
