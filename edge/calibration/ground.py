"""The camera's mount above the floor from one photo of a chessboard lying flat on the floor.

solvePnP (refined with Levenberg-Marquardt) gives the board's pose in the camera frame; the
board's normal is the floor's "up" direction in the camera frame, from which the camera's height
and its pitch and roll follow in :class:`edge.camera_model.MountPose`'s convention (pitch > 0 tilts
the camera down, roll > 0 turns the image clockwise as seen from behind). Height, pitch and roll
are what the ``ground_plane`` ranging method needs; x, y and yaw cannot be seen from the floor
and are kept from the caller (0 by default). The board's yaw relative to the camera's heading is
reported for information.

A mount beyond :data:`MAX_ROLL_DEG`, :data:`MAX_PITCH_DEG` or :data:`MAX_HEIGHT_M` is still
returned, with the reason it is most likely wrong in :attr:`GroundResult.doubts`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from edge.calibration.chessboard import DEFAULT_MIN_SHARPNESS, Board, BoardView, ImageLike, RejectedView, detect_board
from edge.camera_model import CameraModel, MountPose
from edge.errors import CalibrationError
from edge.lazy import cv2 as _cv2

log = logging.getLogger(__name__)

# Robot axes of a level, forward-looking camera (rows: level-camera-in-robot), the same as
# MountPose's base rotation: cam z -> robot x, cam x -> robot -y, cam y -> robot -z.
_LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

#: Beyond these a mount is most likely wrong: a camera this far over on its side, looking this
#: steeply down or up, or this high above the floor is rare on a robot, and a board that was not
#: lying flat on the floor (held up, leaning on a wall) gives such figures.
MAX_ROLL_DEG = 45.0
MAX_PITCH_DEG = 60.0
MAX_HEIGHT_M = 5.0

_NOT_FLAT = ("most likely the board was not lying flat on the floor (held up, or leaning on something): "
             "lay it flat and take the photo again")


def tilt_from_up(up_cam: np.ndarray) -> tuple[float, float]:
    """Pitch and roll (degrees) of a camera whose floor-up direction, in its own frame, is
    ``up_cam``. For MountPose, up_cam = R_robot_cam^T e_z = L^T Rx(-roll) Ry(-pitch) e_z, so
    v = L·up_cam = (-sin p, sin r·cos p, cos r·cos p)."""
    u = np.asarray(up_cam, dtype=np.float64).ravel()
    u = u / np.linalg.norm(u)
    v = _LEVEL @ u
    pitch = math.atan2(-v[0], math.hypot(v[1], v[2]))
    roll = math.atan2(v[1], v[2])
    return math.degrees(pitch), math.degrees(roll)


@dataclass(frozen=True, eq=False)
class GroundResult:
    """The mount found from a floor board, and the evidence for it."""

    mount: MountPose
    board_yaw_deg: float
    board_distance_m: float
    rms_px: float
    rvec: np.ndarray
    tvec: np.ndarray
    view: BoardView
    board: Board
    warnings: tuple[str, ...]
    #: why the mount is most likely wrong (:func:`doubts_about`); empty when it is plausible
    doubts: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        m = self.mount
        return {
            "camera": {
                "mount": {
                    "x_m": float(m.x_m),
                    "y_m": float(m.y_m),
                    "z_m": round(float(m.z_m), 5),
                    "roll_deg": round(float(m.roll_deg), 4),
                    "pitch_deg": round(float(m.pitch_deg), 4),
                    "yaw_deg": float(m.yaw_deg),
                }
            },
            "source": "chessboard_on_floor",
            "board": self.board.to_dict(),
            "image": self.view.name,
            "board_yaw_deg": round(float(self.board_yaw_deg), 3),
            "board_distance_m": round(float(self.board_distance_m), 5),
            "reprojection_rms_px": round(float(self.rms_px), 4),
            "warnings": list(self.doubts + self.warnings),
        }

    def summary(self) -> str:
        """The mount and the advisory warnings (the :attr:`doubts` are the caller's to show)."""
        m = self.mount
        lines = [
            f"camera above the floor: height {m.z_m:.4f}  pitch {m.pitch_deg:+.3f} deg (down > 0)  "
            f"roll {m.roll_deg:+.3f} deg",
            f"  board {self.board_distance_m:.3f} away, yaw {self.board_yaw_deg:+.2f} deg relative to the "
            f"camera's heading (informative); reprojection RMS {self.rms_px:.3f} px",
            f"  camera.mount: x_m {m.x_m} y_m {m.y_m} z_m {m.z_m:.4f} roll_deg {m.roll_deg:.3f} "
            f"pitch_deg {m.pitch_deg:.3f} yaw_deg {m.yaw_deg}",
        ]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def doubts_about(mount: MountPose) -> list[str]:
    """Why ``mount`` (height, pitch and roll in :class:`MountPose`'s convention) is most likely
    not a camera above a floor board: the figures beyond their limits, and the likely cause."""
    roll, pitch, height = float(mount.roll_deg), float(mount.pitch_deg), float(mount.z_m)
    tilt = []
    if abs(roll) > MAX_ROLL_DEG:
        tilt.append(f"roll {roll:+.1f} deg is beyond +-{MAX_ROLL_DEG:g} deg (> 0 turns the image clockwise; "
                    "90 is a camera on its side, 180 upside down)")
    if pitch > MAX_PITCH_DEG:
        tilt.append(f"pitch {pitch:+.1f} deg is beyond +{MAX_PITCH_DEG:g} deg (> 0 is down: the camera would look "
                    "almost straight down)")
    elif pitch < -MAX_PITCH_DEG:
        tilt.append(f"pitch {pitch:+.1f} deg is beyond -{MAX_PITCH_DEG:g} deg (< 0 is up: the camera would look "
                    "steeply up, away from the floor)")
    doubts = [f"{'; '.join(tilt)}: {_NOT_FLAT}"] if tilt else []
    if height > MAX_HEIGHT_M:
        doubts.append(f"height {height:.2f} m is above {MAX_HEIGHT_M:g} m: is --square the side of one square in "
                      "metres (25 mm is 0.025), and are the intrinsics this camera's?")
    return doubts


def mount_from_board_pose(
    rvec: np.ndarray,
    tvec: np.ndarray,
    x_m: float = 0.0,
    y_m: float = 0.0,
    yaw_deg: float = 0.0,
    board_thickness_m: float = 0.0,
) -> tuple[MountPose, float]:
    """MountPose (height, pitch, roll; x, y, yaw as given) and the board's yaw (deg) from the
    pose of a floor board in the camera frame (x_cam = R(rvec)·x_board + tvec)."""
    cv2 = _cv2()
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    t = np.asarray(tvec, dtype=np.float64).ravel()
    n = R[:, 2]
    # Up is the normal pointing from the board towards the camera (at the origin).
    up = n if float(n @ (-t)) > 0 else -n
    height = float(up @ (-t)) + float(board_thickness_m)
    if height <= 0:
        raise CalibrationError("ground: the board is not in front of the camera (height <= 0)")
    pitch, roll = tilt_from_up(up)
    level = MountPose(0.0, 0.0, height, roll, pitch, 0.0)
    x_axis_robot = level.R_robot_cam @ R[:, 0]
    board_yaw = math.degrees(math.atan2(x_axis_robot[1], x_axis_robot[0]))
    return MountPose(float(x_m), float(y_m), height, roll, pitch, float(yaw_deg)), board_yaw


def calibrate_ground(
    image: ImageLike,
    board: Board,
    camera: CameraModel,
    x_m: float = 0.0,
    y_m: float = 0.0,
    yaw_deg: float = 0.0,
    board_thickness_m: float = 0.0,
    name: str = "",
    min_sharpness: float = DEFAULT_MIN_SHARPNESS,
) -> GroundResult:
    """Find the floor board in ``image`` and turn its pose into ``camera.mount`` values.

    ``camera`` is scaled to the image's resolution when it was calibrated at another one of the
    same aspect. ``board_thickness_m`` adds the board's own thickness to the height."""
    cv2 = _cv2()
    view = detect_board(image, board, name=name, min_sharpness=min_sharpness)
    if isinstance(view, RejectedView):
        raise CalibrationError(f"ground: {view.name}: {view.reason}")
    cam = camera.scaled_to(*view.image_size_wh)
    obj = board.object_points().astype(np.float64)
    img = view.corners_px.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, cam.K, cam.dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError(f"ground: {view.name}: solvePnP found no pose for the board")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, cam.K, cam.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, cam.K, cam.dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    mount, board_yaw = mount_from_board_pose(rvec, tvec, x_m, y_m, yaw_deg, board_thickness_m)
    dist_m = float(np.linalg.norm(tvec))
    warnings = []
    if rms > 1.0:
        warnings.append(f"reprojection RMS {rms:.2f} px is high: is the board flat and are the intrinsics for this camera?")
    if abs(mount.pitch_deg) < 5.0:
        warnings.append("the camera looks almost level: the floor board is seen at a grazing angle, so pitch is poorly determined")
    w_m, h_m = board.corner_box_m
    if dist_m > 15.0 * max(w_m, h_m):
        warnings.append("the board is small for its distance: put it closer or use a bigger board for a better pitch")
    return GroundResult(
        mount=mount,
        board_yaw_deg=board_yaw,
        board_distance_m=dist_m,
        rms_px=rms,
        rvec=np.asarray(rvec, dtype=np.float64).ravel(),
        tvec=np.asarray(tvec, dtype=np.float64).ravel(),
        view=view,
        board=board,
        warnings=tuple(warnings),
        doubts=tuple(doubts_about(mount)),
    )
