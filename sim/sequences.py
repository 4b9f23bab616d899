"""Sequences with ground truth: a robot moving through a scene, frame by frame.

Two motions (:data:`MOTIONS`): ``agv``, a forklift-like AGV driving at 0.5-1.5 m/s down a
warehouse aisle lined with crates of one size (labels on their fronts, pillars between the aisle
and the crates), its camera looking ahead; ``harvester``, a robot moving at 0.2-0.4 m/s along a
tomato row, its camera looking sideways at the plants. A :class:`Sequence` lays out its scene
along the whole path (deterministic per seed) and gives every frame's robot pose and the truth of
the objects in view (``edge.types.TruthObject``, numbered by ``object_id``), and the image when
asked for.

The robot's path is straight along world +x; the speed varies smoothly inside the motion's range
(a sinusoid about a mean drawn per seed). Disturbances, each a seeded smooth random process:

- vibration: the chassis' pitch and roll, each a sum of sinusoids at random frequencies in
  ``vibration_hz`` and random phases, of standard deviation ``vibration_deg`` (the sum is bounded
  by ``sqrt(2·K)`` standard deviations, K = :data:`N_WAVES`);
- floor slope: the floor under the robot undulates (a sum of sinusoids in the distance driven,
  wavelengths in ``slope_wavelength_m``, slope standard deviation ``slope_deg``; the cross slope
  half of it), so the robot's height above the reference floor the objects stand on and its pitch
  and roll relative to it change as it drives;
- occlusion: objects pass in front of others as the robot moves (pillars, stacked crates, leaves
  and stems), and objects leave the image at its border, so seen boxes are cut back
  (``TruthObject.seen_box_xyxy``). Detector effects (box jitter, cuts, drop-outs) are the
  benchmark's oracle detector's (``benchmarks/tracking_accuracy.py``), applied to these boxes.

The camera is rigid on the chassis, so ``TruthObject.centre_robot_m`` (the mount applied to the
camera-frame position) is the position in the robot's own, disturbed, frame; the range (the norm
of ``centre_cam_m``) does not depend on the frame. The body attitude is applied about the robot
origin (on the floor below its reference point) as yaw·pitch·roll; ``pitch_deg > 0`` puts the
nose down (like ``MountPose``), ``roll_deg > 0`` lifts the left side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterator, Optional, Union

import numpy as np

from edge.camera_model import CameraModel, MountPose, rot_z, ypr_rotation
from edge.types import TruthObject
from sim.codes import code_texture
from sim.primitives import Cuboid, Plate, front_face
from sim.rays import cross3
from sim.render import SimScene
from sim.scenes import _add_plant, _box_colour, _Builder, scene_of
from sim.textures import Lazy, box_atlas, foliage_texture, sticker_texture, wall_texture

__all__ = ["CRATE_SIZE_M", "LABEL_CODE_SIZE_M", "MOTIONS", "N_WAVES", "Motion", "RobotPose", "Sequence",
           "SequenceFrame"]

#: Sinusoids in each smooth random process (vibration pitch and roll, floor slope).
N_WAVES = 8
#: The aisle's crates: width x height of the front face, depth (metres); each varies by
#: ``CRATE_SIZE_SPREAD_REL`` (1-sigma, relative).
CRATE_SIZE_M = (0.60, 0.32, 0.40)
CRATE_SIZE_SPREAD_REL = 0.02
#: The printed code region of a crate's label, width x height (metres).
LABEL_CODE_SIZE_M = (0.10, 0.05)


@dataclass(frozen=True)
class Motion:
    """How a robot moves and shakes: the scene it moves through, the camera's mount, the speed
    range (m/s), the frame rate, the vibration's pitch and roll standard deviation (deg) and its
    frequency band (Hz), the floor's slope standard deviation (deg) and its wavelengths (m)."""

    name: str
    scene: str
    mount: MountPose
    speed_mps: tuple[float, float]
    fps: float = 15.0
    vibration_deg: float = 0.5
    vibration_hz: tuple[float, float] = (0.5, 3.0)
    slope_deg: float = 0.5
    slope_wavelength_m: tuple[float, float] = (2.0, 12.0)


MOTIONS: dict[str, Motion] = {
    "agv": Motion("agv", "warehouse", MountPose(z_m=0.6, pitch_deg=8.0), (0.5, 1.5)),
    "harvester": Motion("harvester", "greenhouse", MountPose(z_m=0.9, pitch_deg=5.0, yaw_deg=90.0), (0.2, 0.4),
                        vibration_deg=0.4, slope_deg=0.3),
}


@dataclass(frozen=True)
class RobotPose:
    """The robot at time ``t_s``: position of its origin in the world (``z_m``: its height above
    the reference floor the objects stand on), its attitude (deg; ``pitch_deg`` and ``roll_deg``
    are the sums of the vibration's and the floor slope's parts, given apart too), its speed."""

    t_s: float
    x_m: float
    y_m: float
    z_m: float
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    speed_mps: float
    vibration_pitch_deg: float
    vibration_roll_deg: float
    slope_pitch_deg: float
    slope_roll_deg: float

    @property
    def R_world_robot(self) -> np.ndarray:
        """Rotation taking robot-frame vectors into the world frame (yaw·pitch·roll)."""
        return ypr_rotation(self.yaw_deg, self.pitch_deg, self.roll_deg)

    @property
    def t_world_m(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.z_m])


@dataclass(frozen=True, eq=False)
class SequenceFrame:
    """One frame of a sequence: its index, time, the robot's pose, the truth of the objects in
    view, and the BGR image when it was rendered (None otherwise)."""

    index: int
    t_s: float
    pose: RobotPose
    truths: tuple[TruthObject, ...]
    image: Optional[np.ndarray] = None


class _Waves:
    """A smooth random process: ``sum_i a·sin(w_i·x + phi_i)``, standard deviation ``sigma``
    (a = sigma·sqrt(2/K)), angular rates ``w_i`` drawn in ``[w_lo, w_hi]``."""

    def __init__(self, rng: np.random.Generator, sigma: float, w_lo: float, w_hi: float, k: int = N_WAVES) -> None:
        self.w = rng.uniform(w_lo, w_hi, k)
        self.phi = rng.uniform(0.0, 2 * math.pi, k)
        self.a = float(sigma) * math.sqrt(2.0 / k)

    def __call__(self, x: float) -> float:
        return float(self.a * np.sin(self.w * x + self.phi).sum())

    def integral(self, x: float) -> float:
        """The process integrated from 0 to ``x``."""
        return float((self.a / self.w * (np.cos(self.phi) - np.cos(self.w * x + self.phi))).sum())


class Sequence:
    """``n_frames`` frames of ``motion`` (a name of :data:`MOTIONS` or a :class:`Motion`) seen by
    ``camera``, deterministic per ``seed``. ``mount``, ``vibration_deg``, ``slope_deg`` and
    ``speed_mps`` (a (min, max) pair) override the motion's; ``noise`` is the renderer's sensor
    noise. The sequence's scene (``scene``) renders any time on the path (``SimScene.pose_at``)."""

    def __init__(self, motion: Union[str, Motion], seed: int, n_frames: int, camera: CameraModel, *,
                 mount: Optional[MountPose] = None, vibration_deg: Optional[float] = None, slope_deg: Optional[float] = None,
                 speed_mps: Optional[tuple[float, float]] = None, noise: bool = True) -> None:
        m = MOTIONS[motion] if isinstance(motion, str) else motion
        if mount is not None:
            m = replace(m, mount=mount)
        if vibration_deg is not None:
            m = replace(m, vibration_deg=float(vibration_deg))
        if slope_deg is not None:
            m = replace(m, slope_deg=float(slope_deg))
        if speed_mps is not None:
            m = replace(m, speed_mps=(float(speed_mps[0]), float(speed_mps[1])))
        if not 0 < m.speed_mps[0] <= m.speed_mps[1] or n_frames < 1 or m.fps <= 0:
            raise ValueError(f"Sequence: speed {m.speed_mps}, {n_frames} frames, {m.fps} fps")
        self.motion, self.seed, self.n_frames, self.camera, self.noise = m, int(seed), int(n_frames), camera, noise
        self.mount = m.mount
        motion_key = list(MOTIONS).index(m.name) if m.name in MOTIONS else 99
        rng = np.random.default_rng([self.seed, 23, motion_key])
        lo, hi = m.speed_mps
        self._v0 = float(rng.uniform(lo, hi))
        self._dv = min(self._v0 - lo, hi - self._v0, 0.25 * (hi - lo))
        self._v_w = 2 * math.pi * float(rng.uniform(0.05, 0.2))
        self._v_phi = float(rng.uniform(0, 2 * math.pi))
        two_pi = 2 * math.pi
        self._pitch = _Waves(rng, m.vibration_deg, two_pi * m.vibration_hz[0], two_pi * m.vibration_hz[1])
        self._roll = _Waves(rng, m.vibration_deg, two_pi * m.vibration_hz[0], two_pi * m.vibration_hz[1])
        k_lo, k_hi = two_pi / m.slope_wavelength_m[1], two_pi / m.slope_wavelength_m[0]
        self._slope = _Waves(rng, math.radians(m.slope_deg), k_lo, k_hi)  # dh/ds, the floor height's slope
        self._cross = _Waves(rng, math.radians(m.slope_deg) / 2, k_lo, k_hi)
        self.path_m = self._distance(self.t_of(self.n_frames - 1))
        layout_rng = np.random.default_rng([self.seed, 23, 1000 + motion_key])
        b = _Builder(layout_rng, camera, self.mount)
        env = _lay_aisle(b, self.path_m) if m.scene == "warehouse" else _lay_row(b, self.path_m)
        self.scene: SimScene = scene_of(m.scene, self.seed, b, env, {})
        self.scene.pose_at = self.world_to_cam

    # ----- motion ---------------------------------------------------------------------------------
    def t_of(self, index: int) -> float:
        """Time of frame ``index`` (s)."""
        return index / self.motion.fps

    def speed_at(self, t_s: float) -> float:
        return self._v0 + self._dv * math.sin(self._v_w * t_s + self._v_phi)

    def _distance(self, t_s: float) -> float:
        """Distance driven from time 0 to ``t_s`` (the speed integrated)."""
        return self._v0 * t_s + self._dv / self._v_w * (math.cos(self._v_phi) - math.cos(self._v_w * t_s + self._v_phi))

    def pose(self, t_s: float) -> RobotPose:
        s = self._distance(t_s)
        vib_p, vib_r = self._pitch(t_s), self._roll(t_s)
        slope_p = -math.degrees(math.atan(self._slope(s)))  # uphill lifts the nose: pitch < 0
        slope_r = math.degrees(math.atan(self._cross(s)))
        return RobotPose(t_s, s, 0.0, self._slope.integral(s), 0.0, vib_p + slope_p, vib_r + slope_r,
                         self.speed_at(t_s), vib_p, vib_r, slope_p, slope_r)

    def world_to_cam(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(R_cw, t_cw)``: world point p -> camera point R_cw·p + t_cw at time ``t_s``."""
        p = self.pose(t_s)
        R_wr = p.R_world_robot
        R_wc = R_wr @ self.mount.R_robot_cam
        t_wc = R_wr @ self.mount.t_robot_m + p.t_world_m
        R_cw = R_wc.T
        return R_cw, -R_cw @ t_wc

    # ----- frames ---------------------------------------------------------------------------------
    def frame(self, index: int, image: bool = False) -> SequenceFrame:
        """Frame ``index``: pose and truth, and the rendered image when ``image``."""
        if not 0 <= index < self.n_frames:
            raise IndexError(f"Sequence: frame {index} of {self.n_frames}")
        t_s = self.t_of(index)
        if image:
            img, truths = self.scene.render(t_s, self.noise)
        else:
            img, truths = None, self.scene.truths_at(t_s)
        return SequenceFrame(index, t_s, self.pose(t_s), truths, img)

    def frames(self, image: bool = False) -> Iterator[SequenceFrame]:
        for i in range(self.n_frames):
            yield self.frame(i, image)

    def __len__(self) -> int:
        return self.n_frames


# ----- layouts --------------------------------------------------------------------------------------
_LOOK_AHEAD_M = 10.0  # how far beyond the path's end the camera sees objects worth laying out


def _add_crate(b: _Builder, centre: np.ndarray, yaw: float, on_floor: bool, label: bool) -> None:
    """A crate of ``CRATE_SIZE_M`` (varied), its front face across the aisle (toward -x), with a
    label of ``LABEL_CODE_SIZE_M`` on the front when ``label``."""
    rng = b.rng
    w, h, d = (s * (1 + CRATE_SIZE_SPREAD_REL * float(rng.standard_normal())) for s in CRATE_SIZE_M)
    size = np.array([w, d, h])  # local x across the aisle, y along it, z up
    R = rot_z(yaw)
    atlas = Lazy(box_atlas, np.random.default_rng(int(rng.integers(2**31))), _box_colour(rng), size, True)
    cub = Cuboid(-1, centre + np.array([0, 0, h / 2]), R, size / 2, np.ones(3, np.float32), atlas)
    b.add_object("box", "cuboid", cub, on_floor)
    if not label:
        return
    fc, n, fsize = front_face(cub, cub.c - 6.0 * np.array([1.0, 0, 0]))
    n = np.array(n)
    v = np.array([0, 0, -1.0])
    u = cross3(v, n)
    cw, ch = LABEL_CODE_SIZE_M
    sw, sh = cw + 0.04, ch + 0.03
    off = u * rng.uniform(-1, 1) * (fsize[0] - sw) / 2 + v * rng.uniform(-1, 1) * (fsize[1] - sh) / 2
    c = fc + n * 0.002 + off
    b.prims.append(Plate(-1, c, u, v, sw / 2, sh / 2, "rect", np.ones(3, np.float32),
                         Lazy(sticker_texture, np.random.default_rng(int(rng.integers(2**31))), sw / sh), 0.0))
    b.add_object("label", "plate", Plate(-1, c + n * 0.0008, u, v, cw / 2, ch / 2, "rect", np.ones(3, np.float32),
                                         Lazy(code_texture, np.random.default_rng(int(rng.integers(2**31))), 0.0), 0.0))


def _lay_aisle(b: _Builder, path_m: float) -> dict:
    """A warehouse aisle along +x: crates (some stacked two high) beside it on both sides,
    pillars between them and the aisle, a wall at the far end."""
    rng = b.rng
    end = path_m + _LOOK_AHEAD_M
    for side in (-1.0, 1.0):
        x = rng.uniform(1.0, 2.5)
        while x < end:
            y = side * rng.uniform(1.9, 2.6)
            yaw = math.pi / 2 + rng.uniform(-0.15, 0.15)
            _add_crate(b, np.array([x, y, 0.0]), yaw, True, bool(rng.random() < 0.7))
            if rng.random() < 0.35:
                _add_crate(b, np.array([x + rng.normal(0, 0.03), y + rng.normal(0, 0.03), CRATE_SIZE_M[1]]),
                           yaw + rng.normal(0, 0.05), False, bool(rng.random() < 0.5))
            x += rng.uniform(1.0, 2.5)
        x = rng.uniform(2.0, 5.0)
        while x < end:
            grey = np.array([0.6, 0.6, 0.62], np.float32) * rng.uniform(0.6, 1.1)
            b.prims.append(Cuboid(-1, np.array([x, side * 1.75, 2.0]), np.eye(3), np.array([0.08, 0.08, 2.0]), grey))
            x += rng.uniform(3.0, 6.0)
    wall_c = np.array([end + 4.0, 0.0, 4.0])
    b.prims.append(Plate(-1, wall_c, np.array([0, -1.0, 0]), np.array([0, 0, -1.0]), 40.0, 4.0, "rect",
                         np.ones(3, np.float32) * rng.uniform(0.7, 1.1), wall_texture(), 40.0))
    return {"floor_kind": "warehouse", "sky": (0.55, 0.55, 0.55), "rail_x": 0.0}


def _lay_row(b: _Builder, path_m: float) -> dict:
    """A tomato row along +x, to the robot's left (where the camera looks), a second row behind
    it, a foliage backdrop beyond."""
    rng = b.rng
    fwd = np.array([0.0, 1.0, 0.0])  # from the robot to the row
    side = np.array([-1.0, 0.0, 0.0])
    d = rng.uniform(0.55, 0.8)
    for row in range(2):
        z_band = b.visible_z_band(d)
        x = -2.0 + rng.uniform(0, 0.3)
        while x < path_m + 2.0:
            base = np.array([x, d + rng.uniform(-0.08, 0.08), 0.0])
            _add_plant(b, base, fwd, side, z_band, dense=(row == 0), fruit=(d < 1.5))
            x += rng.uniform(0.35, 0.6)
        d += rng.uniform(0.7, 1.0)
    c = np.array([path_m / 2, d + rng.uniform(0.3, 1.0), 1.6])
    b.prims.append(Plate(-1, c, -side, np.array([0, 0, -1.0]), 40.0, 1.6, "rect",
                         np.ones(3, np.float32), foliage_texture(), 60.0))
    return {"floor_kind": "greenhouse", "sky": (0.95, 0.93, 0.88), "rail_x": 1e4}
