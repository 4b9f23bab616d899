"""Scale from motion (``tracking.scale_from_motion``): a still object's own scale error, told by
how far its track moves against how far its class moves.

In the robot frame whatever stands still moves with the robot, alike. A ranger whose error stays
with the object as a scale about the camera (``known_size``: the object's real size against the
size configured for its class, R·s for the true range R) makes the track of a still object move
s times as far as the robot does. Per class, :class:`MotionScale` integrates the median filtered
velocity of the class's established tracks (the common motion, D(t)); per track it keeps an
anchor, the filter's position when it has fused ``min_fused`` measurements, and the integral then.
The track's displacement since, against the common one,

    k = (dp · u) / |dD|,  u = dD / |dD|   (horizontal components: the vertical ones carry the
                                          chassis' pitching)

measures s / s_median. Its variance is the filters' position variance at both ends along u over
|dD|², plus (``COMMON_REL`` k)² for the common motion's own error. It is combined by inverse
variance with its prior, 1 with the relative 1-sigma of the ranger's persistent error (what the
ranger says stays with the object); until the robot has moved ``MIN_TRAVEL_M`` since the anchor
the prior stands. The sent position is the camera's plus (p - camera) / k, its range r / k; the
sigma's persistent part becomes r·sigma_k / k. What is left is the median scale of the class,
the configured size against the real objects' median.

Only for classes of still objects whose ranger's error is a scale (known_size with a size
spread; tomatoes on a plant, parcels on a shelf); ``ground_plane``'s persistent error (the floor's
slope under an object) changes as the object comes nearer and is not a scale, and a class whose
objects move on their own has no common motion.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Iterable, Optional

import numpy as np

from edge.camera_model import MountPose
from edge.types import Target

#: established tracks of a class whose median velocity is the common motion
MIN_TRACKS = 3
#: the robot's travel since a track's anchor below which nothing is measured (m)
MIN_TRAVEL_M = 0.05
#: the common motion's relative 1-sigma (a median of the class's filtered velocities, integrated)
COMMON_REL = 0.02
#: a measured scale below this is no still object of the class (it moves against the others)
MIN_SCALE = 0.2


@dataclasses.dataclass
class _Anchor:
    p_m: np.ndarray  # the filter's position (robot frame)
    var_xy: np.ndarray  # its covariance, horizontal block (2, 2)
    common_m: np.ndarray  # the class's integrated common motion then


class MotionScale:
    """The per-class common motion and per-track anchors of a tracker (module docstring)."""

    def __init__(self, mount: MountPose, min_fused: int) -> None:
        self.mount = mount
        self._camera_m = mount.t_robot_m
        self.min_fused = int(min_fused)
        self._common: dict[int, np.ndarray] = {}  # class id -> integrated common motion (m)
        self._anchors: dict[int, _Anchor] = {}  # track id -> anchor
        self._t_ns: Optional[int] = None

    def step(self, tracks: Iterable, t_ns: int, max_missed: int) -> None:
        """Integrate each class's common motion up to ``t_ns`` from the tracks' filters (before
        this frame's updates: their velocities over the interval), and forget the anchors of
        tracks that ended."""
        tracks = list(tracks)
        alive = {trk.track_id for trk in tracks}
        self._anchors = {tid: a for tid, a in self._anchors.items() if tid in alive}
        dt = None if self._t_ns is None else (int(t_ns) - self._t_ns) * 1e-9
        self._t_ns = int(t_ns)
        if dt is None or dt <= 0:
            return
        by_class: dict[int, list[np.ndarray]] = {}
        for trk in tracks:
            if trk.kf is not None and trk.kf.n_fused >= self.min_fused and trk.missed <= max_missed:
                by_class.setdefault(trk.class_id, []).append(trk.kf.x[3:6])
        for cid, vs in by_class.items():
            if len(vs) >= MIN_TRACKS:
                self._common[cid] = self._common.get(cid, np.zeros(3)) + np.median(np.asarray(vs), axis=0) * dt

    def apply(self, t: Target, trk, persistent_sigma_m: float) -> Target:
        """``t`` (the track's filtered target) with its scale from motion applied, where one is
        measured; anchors the track when it first can be."""
        kf = trk.kf
        common = self._common.get(trk.class_id)
        if t.xyz_robot_m is None or t.range_m is None or not persistent_sigma_m > 0 or kf is None \
                or kf.n_fused < self.min_fused or common is None:
            return t
        anchor = self._anchors.get(trk.track_id)
        if anchor is None:
            self._anchors[trk.track_id] = _Anchor(kf.x[:3].copy(), kf.P[:2, :2].copy(), common.copy())
            return t
        got = self.scale(kf.x[:3], kf.P[:2, :2], common, anchor, persistent_sigma_m / t.range_m)
        if got is None:
            return t
        k, sk = got
        p = self._camera_m + (np.asarray(t.xyz_robot_m, dtype=np.float64) - self._camera_m) / k
        r = t.range_m / k
        frame_m = math.sqrt(max(t.sigma_m ** 2 - persistent_sigma_m ** 2, 0.0)) / k
        sigma = math.hypot(frame_m, r * sk / k)
        cam = self.mount.robot_to_cam(p)
        return dataclasses.replace(t, xyz_robot_m=tuple(float(v) for v in p), xyz_cam_m=tuple(float(v) for v in cam),
                                   range_m=r, sigma_m=sigma)

    @staticmethod
    def scale(p_m: np.ndarray, var_xy: np.ndarray, common_m: np.ndarray, anchor: _Anchor,
              prior_rel: float) -> Optional[tuple[float, float]]:
        """(k, sigma_k) for a track at ``p_m`` (covariance ``var_xy``, horizontal) with the class's
        common motion ``common_m`` now; None while the robot has moved too little."""
        d = (np.asarray(common_m) - anchor.common_m)[:2]
        travel = float(np.linalg.norm(d))
        if not travel >= MIN_TRAVEL_M:
            return None
        u = d / travel
        k_m = float((np.asarray(p_m)[:2] - anchor.p_m[:2]) @ u) / travel
        var_m = float(u @ (np.asarray(var_xy) + anchor.var_xy) @ u) / travel ** 2 + (COMMON_REL * k_m) ** 2
        if not (var_m > 0 and math.isfinite(var_m) and math.isfinite(k_m)):
            return None
        w_m, w_p = 1.0 / var_m, 1.0 / prior_rel ** 2
        k = (k_m * w_m + w_p) / (w_m + w_p)
        if not k > MIN_SCALE:
            return None
        return k, math.sqrt(1.0 / (w_m + w_p))
