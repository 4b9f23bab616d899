"""A plate of known size on real photos: the chessboards of
``../shared/data/calibration/opencv-stereo-9x6`` (13 left and 13 right views, 9 x 6 inner
corners). Each camera is calibrated from its 13 boards (``cv2.calibrateCamera``); each board's
pose from all 54 of its corners is the truth. The board's 10 x 7-square pattern is the plate
(units: squares; the error is relative), its box the tight box of the pattern's outline through
the lens (what a perfect detector gives). Printed per photo: the range, the board's turn from
facing the camera and its roll in the image, the box, then ``known_size`` (a facing plate,
``sigma_px`` 1) and ``pnp`` (from the pattern's corners where it finds them, else its fallback):
the error and the sigma, in per cent of the range.

    python benchmarks/plate_chessboards.py [--data ../shared/data/calibration/opencv-stereo-9x6]
"""

from __future__ import annotations

import argparse
import glob
import math
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.camera_model import CameraModel  # noqa: E402
from edge.lazy import cv2 as _cv2  # noqa: E402
from edge.ranging import KnownSizeRanger, ObjectShape  # noqa: E402
from edge.ranging.pnp import PnPRanger  # noqa: E402
from edge.types import Frame  # noqa: E402

COLS, ROWS = 9, 6  # inner corners
W, H = COLS + 1.0, ROWS + 1.0  # the pattern, in squares
CENTRE = np.array([(COLS - 1) / 2, (ROWS - 1) / 2, 0.0])


def _outline(n: int = 100) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    x0, y0, x1, y1 = -1.0, -1.0, float(COLS), float(ROWS)
    sides = [np.c_[x0 + (x1 - x0) * s, np.full(n, y0)], np.c_[np.full(n, x1), y0 + (y1 - y0) * s],
             np.c_[x1 - (x1 - x0) * s, np.full(n, y1)], np.c_[np.full(n, x0), y1 - (y1 - y0) * s]]
    return np.c_[np.concatenate(sides), np.zeros(4 * n)]


def _pct(result, truth: float) -> str:
    if not result.ok:
        return f"{'-':>8s} {'-':>6s}"
    return f"{100 * (result.range_m - truth) / truth:+7.2f}% {100 * result.sigma_m / truth:5.2f}%"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    data = Path(os.environ.get("EDGERANGE_DATA") or ROOT.parent / "shared" / "data")
    ap.add_argument("--data", type=Path, default=data / "calibration" / "opencv-stereo-9x6")
    args = ap.parse_args(argv)
    cv2 = _cv2()
    obj = np.array([[i, j, 0.0] for j in range(ROWS) for i in range(COLS)], np.float32)
    outline = _outline()
    rows = []
    print("photo        range  turn  roll  box (px)     known_size err  sigma   pnp err   sigma  pnp fallback")
    for side in ("left", "right"):
        files = sorted(glob.glob(str(args.data / f"{side}*.jpg")))
        if not files:
            print(f"plate_chessboards: no {side}*.jpg in {args.data}", file=sys.stderr)
            return 2
        images = [cv2.imread(f) for f in files]
        corners = []
        for f, img in zip(files, images):
            gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            ok, c = cv2.findChessboardCorners(gray, (COLS, ROWS))
            if not ok:
                print(f"plate_chessboards: no {COLS}x{ROWS} board in {f}", file=sys.stderr)
                return 2
            corners.append(cv2.cornerSubPix(gray, c, (11, 11), (-1, -1),
                                            (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)))
        h, w = images[0].shape[:2]
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera([obj] * len(corners), corners, (w, h), None, None)
        cam = CameraModel(K, dist.ravel(), (w, h), rms)
        for f, img, rv, tv in zip(files, images, rvecs, tvecs):
            R = cv2.Rodrigues(rv)[0]
            centre = R @ CENTRE + tv.ravel()
            truth = float(np.linalg.norm(centre))
            turn = math.degrees(math.acos(min(1.0, abs(float(R[:, 2] @ (-centre / truth))))))
            roll = math.degrees(math.atan2(R[1, 0], R[0, 0]))  # the pattern's width axis in the image
            uv = cv2.projectPoints(outline, rv, tv, K, dist)[0].reshape(-1, 2)
            box = np.r_[uv.min(axis=0), uv.max(axis=0)]
            known = KnownSizeRanger(cam, ObjectShape("plate", W, H), sigma_px=1.0).estimate(box)
            out = PnPRanger(cam, W, H, sigma_px=1.0).solve(box, Frame(img, 0, 0))
            print(f"{Path(f).name:11s} {truth:6.1f} {turn:5.1f} {roll:+6.1f}  {box[2] - box[0]:4.0f} x {box[3] - box[1]:4.0f}  "
                  f"{_pct(known, truth)} {_pct(out.result, truth)}  {out.fallback or 'none'}")
            folded = abs(roll) % 180.0  # a board upside down is upright: its corners come in reverse order
            rows.append((min(folded, 180.0 - folded), known, out.result, truth))
    print("summary (boards ranged; |error| range; within 2 sigma):")
    for name, lo, hi in (("upright, rolled under 10 deg", 0, 10), ("rolled 10-45 deg", 10, 45),
                         ("sideways, rolled 45-90 deg", 45, 91)):
        sel = [r for r in rows if lo <= r[0] < hi]
        for method, k in (("known_size", 1), ("pnp", 2)):
            ok = [r for r in sel if r[k].ok]
            if not ok:
                continue
            err = [abs(r[k].range_m - r[3]) / r[3] for r in ok]
            within = sum(abs(r[k].range_m - r[3]) <= 2 * r[k].sigma_m for r in ok)
            print(f"  {name:30s} {method:10s} {len(ok):2d} boards  {100 * min(err):.1f}-{100 * max(err):.1f} %  "
                  f"{within} of {len(ok)} within 2 sigma")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
