"""Stereo on the real OpenCV chessboard pairs (13 boards at 0.26-0.41 m) against each board's own
pose: solvePnP on the raw left view's 54 corners (with the example calibration, the rig's own),
the truth range being where the box centre's ray meets the board plane. With the search at
128 px the rig's minimum range is f·B / 128 = 0.335 m, and most boards are nearer: a board must
come back ranged within 10 % or ``too_near``, never a confident wrong range (a chessboard repeats
itself, so a search window that misses the true match finds another square: 7 of the 13 came
back 0.68-4.1 m, 100-1400 % long). The boards turned far from the camera (left09, left11) range
6 % short: the near cluster of a face whose disparity spreads wide keeps its nearer part."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from edge import cli
from tests.data_paths import REPO, SHARED_DATA

BOARDS = SHARED_DATA / "calibration" / "opencv-stereo-9x6"
CALIB = REPO / "config" / "examples" / "example-calibration" / "stereo_camera.yaml"


def _board_truth(cv2, left_path, cal):
    """The rectified box around the board's corners and the truth range along its centre ray."""
    K, dist = np.array(cal["camera_matrix"]), np.array(cal["dist_coeffs"])
    R1, P1 = np.array(cal["R1"]), np.array(cal["P1"])
    square = float(cal["board"]["square_m"])
    cols, rows = cal["board"]["inner_corners_cols_rows"]
    grey = cv2.imread(str(left_path), cv2.IMREAD_GRAYSCALE)
    ok, corners = cv2.findChessboardCorners(grey, (cols, rows))
    assert ok, left_path
    corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3))
    obj = np.zeros((cols * rows, 3))
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    _, rvec, tvec = cv2.solvePnP(obj, corners, K, dist)
    R = cv2.Rodrigues(rvec)[0]
    rect = cv2.undistortPoints(corners, K, dist, R=R1, P=P1).reshape(-1, 2)
    (x1, y1), (x2, y2) = rect.min(axis=0), rect.max(axis=0)
    ray = np.array([((x1 + x2) / 2 - P1[0][2]) / P1[0][0], ((y1 + y2) / 2 - P1[1][2]) / P1[1][1], 1.0])
    normal, point = R1 @ R[:, 2], R1 @ tvec.ravel()  # the board plane in the rectified left camera
    return [float(x1), float(y1), float(x2), float(y2)], float(np.linalg.norm(ray * (normal @ point) / (normal @ ray)))


def test_chessboards_nearer_than_the_search_reaches_are_too_near_or_right(tmp_path, capsys):
    cv2 = pytest.importorskip("cv2")
    if not BOARDS.is_dir():
        pytest.skip(f"real stereo data {BOARDS} is absent")
    cal = yaml.safe_load(CALIB.read_text())
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(yaml.safe_dump({
        "camera": {"intrinsics": str(CALIB), "stereo": {"calibration": str(CALIB), "rectified": False,
                                                         "max_disparity_px": 128}},
        "ranging": {"box": {"method": "stereo"}}}))
    ranged, too_near, wrong = [], [], []
    for left in sorted(BOARDS.glob("left*.jpg")):
        box, truth_m = _board_truth(cv2, left, cal)
        rc = cli.main(["measure", str(left), "--right", str(left).replace("left", "right"), "--config", str(cfg),
                       "--json", "--boxes", json.dumps([{"class": "box", "box_xyxy": box}])])
        out = capsys.readouterr().out
        assert rc == 0
        (t,) = json.loads(out.splitlines()[-1])["targets"]
        if t["status"] == "too_near":
            too_near.append(left.name)
            assert truth_m < 0.335  # only boards nearer than the minimum range
        elif abs(t["range_m"] / truth_m - 1) <= 0.10:
            ranged.append(left.name)
        else:
            wrong.append((left.name, t["status"], t["range_m"], truth_m))
    assert wrong == []
    assert len(ranged) >= 9 and len(ranged) + len(too_near) == 13
