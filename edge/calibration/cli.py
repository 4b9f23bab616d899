"""`edge calibrate intrinsics | stereo | focal | ground | row-curve | check`.

``add_calibrate_parser(subparsers)`` adds the ``calibrate`` command to the ``edge`` parser; each
sub-command's handler takes the parsed arguments, prints a summary to stdout, writes its YAML
(and a PNG report with ``--report``) and returns 0. Bad input raises ConfigError or
CalibrationError, which the ``edge`` entry point turns into exit code 2 with the reason.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import Optional

from edge.errors import ConfigError

log = logging.getLogger(__name__)


def write_yaml(path: str | Path, data: dict, header: str = "") -> Path:
    """Write ``data`` as block YAML with matrices as flow lists (one row a line)."""
    import yaml

    class _Dumper(yaml.SafeDumper):
        def ignore_aliases(self, data) -> bool:  # no &id001 anchors: files are read by people
            return True

    def _list(dumper, value):
        flat = all(not isinstance(v, (dict, list, tuple)) for v in value)
        return dumper.represent_sequence("tag:yaml.org,2002:seq", value, flow_style=flat)

    _Dumper.add_representer(list, _list)
    text = yaml.dump(data, Dumper=_Dumper, sort_keys=False, width=200)
    p = Path(path)
    if not p.parent.is_dir():
        raise ConfigError(f"--out {p}: the folder {p.parent} does not exist (create it first)")
    body = "".join(f"# {line}\n" for line in header.splitlines()) + text
    try:
        p.write_text(body)
    except OSError as exc:
        raise ConfigError(f"--out: cannot write {p}: {exc}") from exc
    return p


def check_out(path: Optional[str | Path], name: str, flag: str = "--out") -> None:
    """``--out`` (or ``--report``) before any work: a file name, in a folder that exists."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{flag} {p}: is a folder; give a file name, e.g. {p / name}")
    folder = p.parent
    if not folder.exists():
        raise ConfigError(f"{flag} {p}: the folder {folder} does not exist (create it first)")
    if not folder.is_dir():
        raise ConfigError(f"{flag} {p}: cannot write there: {folder} is not a folder")


def _check_outputs(args, name: str, report: str) -> None:
    check_out(args.out, name)
    check_out(args.report, report, "--report")


def _board(args):
    """The chessboard of ``--board``, or the ChArUco board of ``--charuco`` (intrinsics, stereo)."""
    from edge.calibration.chessboard import Board

    charuco = getattr(args, "charuco", None)
    if not charuco:
        for flag, value in (("--marker", getattr(args, "marker", None)), ("--dict", getattr(args, "dict", None))):
            if value is not None:
                raise ConfigError(f"{flag}: only for a ChArUco board; give its squares with --charuco SQUARES_XxSQUARES_Y")
        return Board.parse(args.board or "9x6", args.square)
    from edge.calibration.charuco import DEFAULT_DICTIONARY, CharucoBoard

    if args.board is not None:
        raise ConfigError("--board and --charuco: give one (--board is a chessboard's inner corners, --charuco a ChArUco board's squares)")
    if args.marker is None:
        raise ConfigError("--charuco: give the side of one marker with --marker (in the unit of --square)")
    return CharucoBoard.parse(charuco, args.square, args.marker, args.dict or DEFAULT_DICTIONARY, args.legacy_pattern)


def _positive(name: str):
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a number, got {text!r}") from None
        if not (v > 0 and math.isfinite(v)):
            raise argparse.ArgumentTypeError(f"{name}: must be positive, got {text!r}")
        return v

    return conv


#: The largest ``--square`` taken: a side over a metre is a side given in millimetres.
MAX_SQUARE_M = 1.0


def _square(text: str) -> float:
    """``--square``: the side of one square in metres, over 0 and at most :data:`MAX_SQUARE_M`."""
    v = _positive("--square")(text)
    if v > MAX_SQUARE_M:
        raise argparse.ArgumentTypeError(f"--square is in metres (25 mm is 0.025): {text} is over {MAX_SQUARE_M:g} m")
    return v


def _report(path: Optional[str], image) -> None:
    if path:
        from edge.calibration.report import write_png

        write_png(path, image)
        print(f"report: {path}")


# ----- handlers -----------------------------------------------------------------------------


def cmd_intrinsics(args) -> int:
    _check_outputs(args, "intrinsics.yaml", "intrinsics.png")
    from edge.calibration.chessboard import expand_images, load_gray
    from edge.calibration.intrinsics import calibrate_intrinsics

    board = _board(args)
    files = expand_images(args.images, "--images")
    res = calibrate_intrinsics(files, board, fisheye=args.fisheye, min_sharpness=args.min_sharpness)
    header = "edge calibrate intrinsics: the camera.intrinsics file"
    if res.model == "fisheye":
        header += "\nmodel: fisheye (k1..k4 in dist_coeffs): the runtime ranging handles only the pinhole model for now"
    write_yaml(args.out, res.to_dict(), header)
    print(res.summary())
    print(f"wrote {args.out}")
    if args.report:
        from edge.calibration.report import intrinsics_report

        bg = load_gray(next(f for f in files if Path(f).name == res.views[0].name))
        _report(args.report, intrinsics_report(res, bg))
    return 0


def _fixed_camera(path: Optional[str]):
    if not path:
        return None
    from edge.camera_model import CameraModel

    return CameraModel.from_yaml(path)


def cmd_stereo(args) -> int:
    _check_outputs(args, "stereo.yaml", "stereo.png")
    from edge.calibration.chessboard import expand_images, load_gray
    from edge.calibration.stereo import calibrate_stereo

    board = _board(args)
    left = expand_images(args.left, "--left")
    right = expand_images(args.right, "--right")
    res = calibrate_stereo(
        left, right, board,
        left_camera=_fixed_camera(args.left_intrinsics),
        right_camera=_fixed_camera(args.right_intrinsics),
        min_sharpness=args.min_sharpness,
        alpha=args.alpha,
    )
    write_yaml(args.out, res.to_dict(), "edge calibrate stereo: camera.stereo.calibration (top-level intrinsics are the left camera's)")
    print(res.summary())
    print(f"wrote {args.out}")
    if args.report:
        from edge.calibration.report import stereo_report

        i = next(k for k, (a, b) in enumerate(zip(left, right)) if (Path(a).name, Path(b).name) in res.pair_names)
        _report(args.report, stereo_report(res, load_gray(left[i]), load_gray(right[i])))
    return 0


def _bundled_detector(model: Optional[str]):
    try:
        from detectors.yolo import YoloDetector, bundled_model_path
    except ImportError as exc:
        raise ConfigError(f"focal: no detector available ({exc}); give the object's box with --box x1,y1,x2,y2") from exc
    det = YoloDetector(model or bundled_model_path())
    return det.detect


def cmd_focal(args) -> int:
    _check_outputs(args, "intrinsics.yaml", "focal.png")
    import cv2

    from edge.calibration.focal import one_shot_focal, parse_box

    img = cv2.imread(args.image, cv2.IMREAD_COLOR)
    if img is None:
        raise ConfigError(f"--image: cannot read {args.image}")
    box = parse_box(args.box) if args.box else None
    detector = None if box is not None else _bundled_detector(args.model)
    res = one_shot_focal(img, args.distance_m, args.width_m, box, detector, height_m=args.height_m, class_name=args.class_name)
    write_yaml(args.out, res.to_dict(), "edge calibrate focal: a one-shot camera.intrinsics file (no distortion)")
    print(res.summary())
    print(f"wrote {args.out}")
    if args.report:
        from edge.calibration.report import focal_report

        _report(args.report, focal_report(res, img))
    return 0


def cmd_ground(args) -> int:
    _check_outputs(args, "mount.yaml", "ground.png")
    from edge.calibration.chessboard import load_gray
    from edge.calibration.ground import calibrate_ground
    from edge.camera_model import CameraModel

    camera = CameraModel.from_yaml(args.intrinsics)
    gray = load_gray(args.image)
    res = calibrate_ground(
        gray, _board(args), camera, x_m=args.x_m, y_m=args.y_m, yaw_deg=args.yaw_deg,
        board_thickness_m=args.board_thickness_m, name=args.image, min_sharpness=args.min_sharpness,
    )
    write_yaml(args.out, res.to_dict(), "edge calibrate ground: copy camera.mount into your config")
    print(res.summary())
    for doubt in res.doubts:  # written too, but said where a redirected stdout does not hide it
        print(f"edge calibrate ground: warning: {doubt}", file=sys.stderr)
    print(f"wrote {args.out}")
    if args.report:
        from edge.calibration.report import ground_report

        _report(args.report, ground_report(res, gray, camera))
    return 0


def cmd_row_curve(args) -> int:
    _check_outputs(args, "row_curve.yaml", "row_curve.png")
    from edge.calibration.rowcurve import fit_samples, read_samples

    rows, dist = read_samples(args.samples)
    size = None
    if args.image_size:
        try:
            w, h = (int(v) for v in args.image_size.lower().split("x"))
        except ValueError:
            raise ConfigError(f"--image-size: expected WIDTHxHEIGHT like 640x480, got {args.image_size!r}") from None
        size = (w, h)
    res = fit_samples(rows, dist, model=args.model, image_size_wh=size)
    write_yaml(args.out, res.to_dict(), "edge calibrate row-curve: ranging.<class>.curve_file")
    print(res.summary())
    print(f"wrote {args.out}")
    if args.report:
        from edge.calibration.report import row_curve_report

        _report(args.report, row_curve_report(rows, dist, res.predict, res.title(), res.valid_rows))
    return 0


def cmd_check(args) -> int:
    from edge.calibration.check import check_main

    return check_main(args)


# ----- parser -------------------------------------------------------------------------------


def _board_args(p: argparse.ArgumentParser, charuco: bool = False) -> None:
    p.add_argument("--board", default=None if charuco else "9x6", help="chessboard inner corners COLSxROWS (default 9x6)")
    p.add_argument("--square", type=_square, required=True,
                   help=f"side of one square in metres (25 mm is 0.025; at most {MAX_SQUARE_M:g})")
    if charuco:
        p.add_argument("--charuco", default=None, metavar="SQUARES_XxSQUARES_Y",
                       help="a ChArUco board instead of a chessboard: its squares (not inner corners), e.g. 10x7")
        p.add_argument("--marker", type=_positive("--marker"), default=None, help="ChArUco: side of one marker, in the unit of --square")
        p.add_argument("--dict", default=None, help="ChArUco: ArUco dictionary (default DICT_4X4_50)")
        p.add_argument("--legacy-pattern", action="store_true", help="ChArUco: a board made by OpenCV before 4.6 (even rows)")
    from edge.calibration.chessboard import DEFAULT_MIN_SHARPNESS

    p.add_argument(
        "--min-sharpness", type=float, default=DEFAULT_MIN_SHARPNESS,
        help=f"blur threshold: variance of Laplacian on the board (default {DEFAULT_MIN_SHARPNESS:g})",
    )


def add_calibrate_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``calibrate`` and its sub-commands to the ``edge`` sub-parsers."""
    cal = subparsers.add_parser("calibrate", help="turn photos into calibration files (intrinsics, stereo, focal, ground, row-curve, check)")
    sub = cal.add_subparsers(dest="calibrate_command", required=True, metavar="WHAT")

    i = sub.add_parser("intrinsics", help="camera matrix and distortion from chessboard or ChArUco photos")
    i.add_argument("--images", required=True, nargs="+", help="image files, a glob (quote it) or a folder")
    _board_args(i, charuco=True)
    i.add_argument("--fisheye", action="store_true", help="fisheye (equidistant) model for wide lenses")
    i.add_argument("--out", default="intrinsics.yaml", help="calibration YAML to write (default intrinsics.yaml)")
    i.add_argument("--report", default=None, help="PNG report: corner coverage and per-view errors")
    i.set_defaults(func=cmd_intrinsics)

    s = sub.add_parser("stereo", help="stereo pair: both intrinsics, R, T, rectification")
    s.add_argument("--left", required=True, nargs="+", help="left images (glob or files), paired in sorted order")
    s.add_argument("--right", required=True, nargs="+", help="right images, as many as left")
    _board_args(s, charuco=True)
    s.add_argument("--left-intrinsics", default=None, help="fix the left intrinsics from this calibration YAML")
    s.add_argument("--right-intrinsics", default=None, help="fix the right intrinsics from this calibration YAML")
    s.add_argument("--alpha", type=float, default=0.0, help="rectification scaling: 0 valid pixels only, 1 all pixels")
    s.add_argument("--out", default="stereo.yaml", help="stereo YAML to write (default stereo.yaml)")
    s.add_argument("--report", default=None, help="PNG report: the rectified pair with horizontal lines")
    s.set_defaults(func=cmd_stereo)

    f = sub.add_parser("focal", help="one-shot focal length f = R*w/W from an object of known width")
    f.add_argument("--image", required=True)
    f.add_argument("--distance-m", type=_positive("--distance-m"), required=True, help="distance to the object along the optical axis")
    f.add_argument("--width-m", type=_positive("--width-m"), required=True, help="the object's real width")
    f.add_argument("--height-m", type=_positive("--height-m"), default=None, help="its real height (gives fy; default fy = fx)")
    f.add_argument("--box", default=None, help="the object's box x1,y1,x2,y2 in pixels (default: the detector finds it)")
    f.add_argument("--class", dest="class_name", default=None, help="with the detector: take the best box of this class")
    f.add_argument("--model", default=None, help="with the detector: ONNX model (default: the bundled one)")
    f.add_argument("--out", default="intrinsics.yaml", help="calibration YAML to write (default intrinsics.yaml)")
    f.add_argument("--report", default=None, help="PNG report: the box used")
    f.set_defaults(func=cmd_focal)

    g = sub.add_parser("ground", help="camera height, pitch and roll from a chessboard lying on the floor")
    g.add_argument("--image", required=True)
    _board_args(g)
    g.add_argument("--intrinsics", required=True, help="the camera's calibration YAML")
    g.add_argument("--x-m", type=float, default=0.0, help="camera x in the robot frame (kept as given)")
    g.add_argument("--y-m", type=float, default=0.0, help="camera y in the robot frame (kept as given)")
    g.add_argument("--yaw-deg", type=float, default=0.0, help="camera yaw on the robot (kept as given)")
    g.add_argument("--board-thickness-m", type=float, default=0.0, help="added to the height (a board on a plate)")
    g.add_argument("--out", default="mount.yaml", help="YAML with camera.mount to write (default mount.yaml)")
    g.add_argument("--report", default=None, help="PNG report: board axes and the floor's horizon")
    g.set_defaults(func=cmd_ground)

    r = sub.add_parser("row-curve", help="fit distance against the contact pixel row (a two-exponential curve, as in Said et al. 2012)")
    r.add_argument("--samples", required=True, help="CSV with columns row_px,distance_m")
    r.add_argument("--model", choices=["exp2", "poly3"], default="exp2", help="exp2: a*e^(b*v)+c*e^(f*v); poly3: cubic")
    r.add_argument("--image-size", default=None, help="WIDTHxHEIGHT the rows were measured at (rows rescale for other sizes)")
    r.add_argument("--out", default="row_curve.yaml", help="curve file to write (default row_curve.yaml)")
    r.add_argument("--report", default=None, help="PNG report: samples, fit and residuals")
    r.set_defaults(func=cmd_row_curve)

    c = sub.add_parser("check", help="range a chessboard at a known distance with each configured method")
    c.add_argument("--config", required=True)
    c.add_argument("--image", required=True)
    _board_args(c)
    c.add_argument("--distance-m", type=_positive("--distance-m"), required=True, help="true distance to the board's centre")
    c.add_argument("--class", dest="class_name", default=None, help="ranging entry to use (default: every entry)")
    c.set_defaults(func=cmd_check)
    return cal
