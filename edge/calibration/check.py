"""``edge calibrate check``: a quick field check of a configured robot. Hold the chessboard
upright, facing the robot, at a measured distance; the board's corner box (the rectangle through
its outer inner corners) is ranged as a flat plate of known size with every ranging method the
config names, and each method's error against the measured distance is printed.

The box given to the rangers is the tight box of the corner rectangle's outline as the lens
draws it (its straight edges sampled in undistorted coordinates and distorted back), so a
perfect calibration gives a perfect box. A solvePnP range of the same corners is printed beside
it: when it disagrees with the tape measure too, suspect the measurement, not the methods.
``ground_plane`` and ``row_curve`` take the box's bottom edge as the floor contact, so they are
only meaningful with the lowest corner row at floor level.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Optional, Sequence

import numpy as np

from edge.calibration.chessboard import Board, BoardView, RejectedView, detect_board
from edge.camera_model import CameraModel, MountPose
from edge.errors import CalibrationError, ConfigError, EdgeError
from edge.lazy import cv2 as _cv2
from edge.ranging.registry import METHODS

log = logging.getLogger(__name__)

_ENTRY_KEYS = ("method", "shape", "width_m", "height_m", "depth_m", "row_curve", "curve_file", "sigma_px", "facing",
               "size_sigma_rel", "pitch_sigma_deg", "height_sigma_m", "max_range_m")


def corner_box_xyxy(view: BoardView, board: Board, camera: CameraModel, samples_per_edge: int = 64) -> np.ndarray:
    """Tight box of the corner rectangle's outline through the distorted lens."""
    g = view.corners_px.reshape(board.rows, board.cols, 2)
    quad = np.array([g[0, 0], g[0, -1], g[-1, -1], g[-1, 0]])
    xy = camera.undistort_normalized(quad)
    s = np.linspace(0.0, 1.0, samples_per_edge)[:, None]
    pts = np.concatenate([xy[i] * (1 - s) + xy[(i + 1) % 4] * s for i in range(4)])
    uv = camera.distort_normalized(pts)
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


def pnp_range_m(view: BoardView, board: Board, camera: CameraModel) -> float:
    """Distance from the optical centre to the corner box's centre by solvePnP."""
    cv2 = _cv2()
    obj = board.object_points().astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, view.corners_px.astype(np.float64), camera.K, camera.dist)
    if not ok:
        raise CalibrationError("check: solvePnP found no pose for the board")
    R, _ = cv2.Rodrigues(rvec)
    w, h = board.corner_box_m
    centre = R @ np.array([w / 2, h / 2, 0.0]) + tvec.ravel()
    return float(np.linalg.norm(centre))


@dataclass(frozen=True)
class CheckRow:
    """One method's answer for one ranging entry: range and error, or why it could not."""

    entry: str
    method: str
    range_m: Optional[float]
    sigma_m: Optional[float]
    error_m: Optional[float]
    status: str

    def line(self, distance_m: float) -> str:
        if self.range_m is None:
            return f"  {self.entry:<12} {self.method:<24} -- ({self.status})"
        pct = 100.0 * self.error_m / distance_m  # type: ignore[operator]
        sig = f" +- {self.sigma_m:.3f}" if self.sigma_m is not None else ""
        return f"  {self.entry:<12} {self.method:<24} {self.range_m:7.3f} m{sig}  error {self.error_m:+.3f} m ({pct:+.1f} %)"


def _plate_entry(entry, methods: Sequence[str], board: Board) -> SimpleNamespace:
    attrs = {k: getattr(entry, k, None) for k in _ENTRY_KEYS}
    w, h = board.corner_box_m
    attrs.update(method=tuple(methods), shape="plate", width_m=w, height_m=h, depth_m=None)
    return SimpleNamespace(**attrs)


# methods that range from more than the one photo check takes
_NEEDS_MORE_THAN_ONE_IMAGE = {"stereo": "a left/right pair", "depth_map": "a depth image"}


def check_board(
    ranging: dict,
    camera: CameraModel,
    mount: MountPose,
    image: np.ndarray,
    board: Board,
    distance_m: float,
    class_name: Optional[str] = None,
) -> tuple[list[CheckRow], float, np.ndarray]:
    """Range the board with each configured method (``ranging``: name -> entry with ``method``
    and the entry's other settings). Returns the rows, the solvePnP range and the box used."""
    from edge.ranging import build_ranger
    from edge.types import Frame

    view = detect_board(image, board, name="--image")
    if isinstance(view, RejectedView):
        raise CalibrationError(f"check: {view.reason}")
    cam = camera.scaled_to(*view.image_size_wh)
    names = [class_name] if class_name else list(ranging)
    if class_name and class_name not in ranging:
        raise ConfigError(f"--class: {class_name!r} is not in the config's ranging section ({', '.join(ranging) or 'empty'})")
    if not names:
        raise ConfigError("check: the config's ranging section is empty: nothing to check")
    box = corner_box_xyxy(view, board, cam)
    frame = Frame(image=image if image.ndim == 3 else _cv2().cvtColor(image, _cv2().COLOR_GRAY2BGR), t_mono_ns=0, seq=0)
    rows: list[CheckRow] = []
    for name in names:
        entry = ranging[name]
        methods = (entry.method,) if isinstance(entry.method, str) else tuple(entry.method)
        variants = [(m,) for m in methods] + ([methods] if len(methods) > 1 else [])
        for ms in variants:
            label = "+".join(ms) if len(ms) > 1 else ms[0]
            paired = [m for m in ms if m in _NEEDS_MORE_THAN_ONE_IMAGE]
            if paired:
                rows.append(CheckRow(name, label, None, None, None,
                                     f"not checked: {paired[0]} needs {_NEEDS_MORE_THAN_ONE_IMAGE[paired[0]]}, "
                                     "check ranges one image"))
                continue
            try:
                res = build_ranger(_plate_entry(entry, ms, board), cam, mount).estimate(box, frame)
            except EdgeError as exc:
                rows.append(CheckRow(name, label, None, None, None, str(exc)))
                continue
            if not res.ok:
                rows.append(CheckRow(name, label, None, None, None, res.status))
                continue
            r = float(res.range_m)  # type: ignore[arg-type]
            rows.append(CheckRow(name, label, r, res.sigma_m, r - distance_m, "ok"))
    return rows, pnp_range_m(view, board, cam), box


def check_main(args) -> int:
    """The ``edge calibrate check`` handler."""
    from edge.calibration.chessboard import load_gray
    from edge.config import load_config

    cfg = load_config(args.config)
    if cfg.camera.intrinsics is None:
        raise ConfigError(f"{args.config}: camera.intrinsics: check needs the camera's calibration file")
    camera = CameraModel.from_yaml(cfg.camera.intrinsics)
    mount = cfg.camera.mount.to_pose()
    board = Board.parse(args.board, args.square)
    image = _cv2().imread(str(args.image), _cv2().IMREAD_COLOR)
    if image is None:
        load_gray(args.image)  # raises with the reason
    rows, pnp, box = check_board(dict(cfg.ranging.items()), camera, mount, image, board, args.distance_m, args.class_name)
    w, h = board.corner_box_m
    print(
        f"board corner box {w:g} x {h:g} at {args.distance_m:g} m (measured); box "
        f"[{', '.join(f'{v:.1f}' for v in box)}]; solvePnP says {pnp:.3f} m ({100 * (pnp - args.distance_m) / args.distance_m:+.1f} %)"
    )
    for row in rows:
        print(row.line(args.distance_m))
    floor = [m.name for m in METHODS.values() if m.floor_contact]
    if any(m in row.method for row in rows for m in floor):
        print(f"  note: {' and '.join(floor)} take the box's bottom edge as the floor contact; "
              "they are only meaningful with the board's lowest corner row at floor level")
    return 0
