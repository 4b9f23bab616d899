"""Intrinsic calibration accuracy against the known truth: ``edge calibrate intrinsics``
(``edge.calibration.intrinsics.calibrate_intrinsics``) and two plain OpenCV pipelines on the same
simulated photos of a 9x6 chessboard.

    python benchmarks/calibration_accuracy.py [--sets 3] [--views 20] [--first-seed 500]

The photos are rendered through ``sim.chessboard.CAMERA_800X600`` (800x600, fx 640, fy 636.5,
cx 408.3, cy 296.1, k1 -0.24, k2 0.07, p1 0.0011, p2 -0.0008, k3 -0.008) by
``sim.chessboard.calibration_renders``: the board tilted up to about 40 degrees and spread over
the image, each view with its own lens blur (sigma 0.8-2.2 px) and sensor noise (sigma 1-7 grey
levels). The test (tests/edge/calibration/test_calib_accuracy.py) renders seed 600; the
benchmark starts at 500. The pipelines:

- ``ours``: what ``edge calibrate intrinsics`` runs;
- ``plain subpix``: findChessboardCorners (adaptive threshold, normalise), cornerSubPix with
  winSize (11, 11) (a 23x23 window) and criteria (EPS | MAX_ITER, 30, 0.001), calibrateCamera;
- ``plain SB``: findChessboardCornersSB (EXHAUSTIVE | ACCURACY), calibrateCamera.

For each set and pipeline it prints the relative error of fx, fy, cx, cy (%) and the RMS
reprojection error (px), then the largest error over all sets.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.calibration.chessboard import Board  # noqa: E402
from edge.calibration.intrinsics import calibrate_intrinsics  # noqa: E402
from sim.chessboard import CAMERA_800X600, calibration_renders  # noqa: E402

BOARD = Board(9, 6, 0.025)


def rel_errors_pct(K: np.ndarray) -> np.ndarray:
    """|fx, fy, cx, cy relative to the truth - 1| in percent."""
    T = CAMERA_800X600.K
    got = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    want = np.array([T[0, 0], T[1, 1], T[0, 2], T[1, 2]])
    return np.abs(got / want - 1.0) * 100.0


def plain(images, sb: bool):
    """One of the plain OpenCV pipelines: (K, RMS, views used)."""
    corners = []
    for g in images:
        if sb:
            ok, c = cv2.findChessboardCornersSB(g, BOARD.pattern_size, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        else:
            ok, c = cv2.findChessboardCorners(g, BOARD.pattern_size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            if ok:
                crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
                c = cv2.cornerSubPix(g, c, (11, 11), (-1, -1), crit)
        if ok:
            corners.append(c.astype(np.float32))
    obj = [BOARD.object_points()] * len(corners)
    rms, K, _, _, _ = cv2.calibrateCamera(obj, corners, CAMERA_800X600.image_size_wh, None, None)
    return K, float(rms), len(corners)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=3, help="render sets (one seed each; default 3)")
    ap.add_argument("--views", type=int, default=20, help="photos per set (default 20)")
    ap.add_argument("--first-seed", type=int, default=500, help="seed of the first set (default 500)")
    args = ap.parse_args(argv)
    worst: dict[str, list] = {}
    print(f"{'set':>5} {'pipeline':<14} {'views':>5} {'fx %':>7} {'fy %':>7} {'cx %':>7} {'cy %':>7} {'RMS px':>7} {'s':>5}")
    for seed in range(args.first_seed, args.first_seed + args.sets):
        images, _ = calibration_renders(CAMERA_800X600, n=args.views, seed=seed)
        rows = []
        t0 = time.perf_counter()
        res = calibrate_intrinsics(images, BOARD)
        rows.append((f"ours ({'SB' if 'SB' in res.corner_refinement else res.corner_refinement.split('window ')[-1].split(' ')[0]})", res.K, res.rms_px, len(res.views), time.perf_counter() - t0))
        for name, sb in (("plain subpix", False), ("plain SB", True)):
            t0 = time.perf_counter()
            K, rms, n = plain(images, sb)
            rows.append((name, K, rms, n, time.perf_counter() - t0))
        best_plain = min(r[2] for r in rows[1:])
        for name, K, rms, n, dt in rows:
            e = rel_errors_pct(K)
            key = name.split(" (")[0]
            w = worst.setdefault(key, [0.0, 0.0])
            w[0], w[1] = max(w[0], float(e.max())), max(w[1], rms)
            print(f"{seed:>5} {name:<14} {n:>5} {e[0]:>7.3f} {e[1]:>7.3f} {e[2]:>7.3f} {e[3]:>7.3f} {rms:>7.4f} {dt:>5.1f}")
        print(f"{'':>5} ours RMS / best plain RMS: {rows[0][2] / best_plain:.3f}")
    for key, (e, rms) in worst.items():
        print(f"worst over {args.sets} sets: {key:<14} largest intrinsic error {e:.3f} %, largest RMS {rms:.4f} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
