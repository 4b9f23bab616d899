"""`edge calibrate ...` end to end: files written, loadable, exit code 2 with a reason on bad input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from edge.camera_model import CameraModel, MountPose
from edge.cli import main
from tests.edge.calibration.sim_boards import TRUE_CAMERA, floor_board_pose, render_views


def run(argv, capsys):
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        rc = exc.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_intrinsics_and_stereo_on_the_real_sample(opencv_sample, tmp_path, capsys):
    out, rep = tmp_path / "left.yaml", tmp_path / "left.png"
    rc, text, _ = run(["calibrate", "intrinsics", "--images", str(opencv_sample / "left*.jpg"), "--square", "1",
                       "--out", str(out), "--report", str(rep)], capsys)
    assert rc == 0 and "RMS" in text and "fx" in text
    cam = CameraModel.from_yaml(out)
    assert cam.fx == pytest.approx(536.07, rel=0.01)
    assert cv2.imread(str(rep)) is not None
    right = tmp_path / "right.yaml"
    assert main(["calibrate", "intrinsics", "--images", str(opencv_sample / "right*.jpg"), "--square", "1", "--out", str(right)]) == 0
    st, srep = tmp_path / "stereo.yaml", tmp_path / "stereo.png"
    rc, text, _ = run(["calibrate", "stereo", "--left", str(opencv_sample / "left*.jpg"), "--right", str(opencv_sample / "right*.jpg"),
                       "--square", "1", "--left-intrinsics", str(out), "--right-intrinsics", str(right),
                       "--out", str(st), "--report", str(srep)], capsys)
    assert rc == 0 and "epipolar" in text
    d = yaml.safe_load(st.read_text())
    np.testing.assert_allclose(d["left"]["camera_matrix"], cam.K)  # fixed intrinsics kept
    assert d["baseline_m"] == pytest.approx(3.345, rel=0.01)
    img = cv2.imread(str(srep))
    assert img.shape[1] == 2 * 640


@pytest.mark.parametrize(
    "argv, reason",
    [
        (["calibrate", "intrinsics", "--images", "/nonexistent/*.png", "--square", "0.025"], "no image files"),
        (["calibrate", "intrinsics", "--images", "/nonexistent/*.png", "--square", "0.025", "--board", "9by6"], "COLSxROWS"),
        (["calibrate", "focal", "--image", "/nonexistent.png", "--distance-m", "1", "--width-m", "0.2", "--box", "1,2,3,4"], "cannot read"),
        (["calibrate", "row-curve", "--samples", "/nonexistent.csv"], "not found"),
        (["calibrate", "ground", "--image", "/nonexistent.png", "--square", "0.05", "--intrinsics", "/nonexistent.yaml"], "not found"),
    ],
)
def test_bad_input_exits_2_with_a_reason(argv, reason, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, _, err = run(argv, capsys)
    assert rc == 2 and reason in err


def test_blank_images_exit_2_naming_the_rejections(tmp_path, capsys):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"v{i}.png"), np.full((240, 320), 128, np.uint8))
    rc, _, err = run(["calibrate", "intrinsics", "--images", str(tmp_path / "*.png"), "--square", "0.025",
                      "--out", str(tmp_path / "x.yaml")], capsys)
    assert rc == 2 and "v0.png: board not found" in err
    assert not (tmp_path / "x.yaml").exists()
    # every image searched is reported on stderr as it goes (3 images: a line each)
    assert [ln for ln in err.splitlines() if ln.startswith("board search:")] == [
        f"board search: {i + 1}/3 v{i}.png: no board" for i in range(3)]


def test_an_unreadable_file_among_the_views_is_rejected_and_the_rest_calibrate(opencv_sample, tmp_path, capsys):
    import shutil

    for f in sorted(opencv_sample.glob("left0*.jpg")):
        shutil.copy(f, tmp_path / f.name)
    (tmp_path / "zz.jpg").write_text("not an image")
    out = tmp_path / "left.yaml"
    rc, text, err = run(["calibrate", "intrinsics", "--images", str(tmp_path / "*.jpg"), "--square", "1",
                         "--out", str(out)], capsys)
    assert rc == 0 and out.exists(), err
    assert "rejected zz.jpg: cannot read the image file" in text


def test_out_naming_a_folder_is_refused_before_any_work(tmp_path, capsys):
    rc, _, err = run(["calibrate", "intrinsics", "--images", "/nonexistent/*.png", "--square", "1",
                      "--out", str(tmp_path)], capsys)
    assert rc == 2 and f"--out {tmp_path}: is a folder; give a file name, e.g. {tmp_path / 'intrinsics.yaml'}" in err and "no image files" not in err


# every sub-command that writes files, with the least it takes to reach the output check
WRITERS = [
    ["calibrate", "intrinsics", "--images", "/nonexistent/*.png", "--square", "0.025"],
    ["calibrate", "stereo", "--left", "/nonexistent/l*.png", "--right", "/nonexistent/r*.png", "--square", "0.025"],
    ["calibrate", "focal", "--image", "/nonexistent.png", "--distance-m", "1", "--width-m", "0.2", "--box", "1,2,3,4"],
    ["calibrate", "ground", "--image", "/nonexistent.png", "--square", "0.05", "--intrinsics", "/nonexistent.yaml"],
    ["calibrate", "row-curve", "--samples", "/nonexistent.csv"],
]


@pytest.mark.parametrize("argv", WRITERS, ids=lambda a: a[1])
@pytest.mark.parametrize("flag", ["--out", "--report"])
def test_an_output_in_a_missing_folder_is_refused_not_created(argv, flag, tmp_path, capsys):
    missing = tmp_path / "no" / "such"
    target = missing / ("f.png" if flag == "--report" else "f.yaml")
    rc, _, err = run(argv + [flag, str(target)], capsys)
    assert rc == 2 and f"{flag} {target}: the folder {missing} does not exist" in err
    assert not (tmp_path / "no").exists()


@pytest.mark.parametrize("square", ["25", "1.5"])
@pytest.mark.parametrize("argv", [a for a in WRITERS if "--square" in a], ids=lambda a: a[1])
def test_a_square_over_a_metre_is_refused_as_millimetres(argv, square, tmp_path, capsys):
    argv = list(argv)
    argv[argv.index("--square") + 1] = square
    rc, _, err = run(argv + ["--out", str(tmp_path / "f.yaml")], capsys)
    assert rc == 2 and f"--square is in metres (25 mm is 0.025): {square} is over 1 m" in err
    assert not (tmp_path / "f.yaml").exists()


@pytest.mark.parametrize("square", ["0", "-0.025", "nan"])
def test_a_square_not_over_zero_is_refused(square, capsys):
    rc, _, err = run(["calibrate", "ground", "--image", "x.png", "--square", square, "--intrinsics", "x.yaml"], capsys)
    assert rc == 2 and f"--square: must be positive, got {square!r}" in err


def test_focal_command(tmp_path, capsys):
    img = tmp_path / "shot.png"
    cv2.imwrite(str(img), np.zeros((480, 640, 3), np.uint8))
    out = tmp_path / "f.yaml"
    rc, text, _ = run(["calibrate", "focal", "--image", str(img), "--distance-m", "2", "--width-m", "0.5",
                       "--box", "220,200,420,260", "--out", str(out), "--report", str(tmp_path / "f.png")], capsys)
    assert rc == 0 and "ignores lens distortion" in text
    cam = CameraModel.from_yaml(out)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((800.0, 800.0, 319.5, 239.5))
    assert yaml.safe_load(out.read_text())["source"] == "one_shot_focal"


def test_ground_command_writes_the_mount(tmp_path, capsys):
    mount = MountPose(0.0, 0.0, 0.7, 1.5, 32.0, 0.0)
    R, t = floor_board_pose(mount, (9, 6), 0.05, 0.8)
    imgs, _ = render_views(TRUE_CAMERA, [(R, t)], (9, 6), 0.05)
    cv2.imwrite(str(tmp_path / "floor.png"), imgs[0])
    (tmp_path / "cam.yaml").write_text(yaml.safe_dump(TRUE_CAMERA.to_dict()))
    out = tmp_path / "mount.yaml"
    rc, text, _ = run(["calibrate", "ground", "--image", str(tmp_path / "floor.png"), "--square", "0.05",
                       "--intrinsics", str(tmp_path / "cam.yaml"), "--out", str(out), "--report", str(tmp_path / "g.png")], capsys)
    assert rc == 0 and "height" in text
    m = yaml.safe_load(out.read_text())["camera"]["mount"]
    assert m["z_m"] == pytest.approx(0.7, abs=0.01) and m["pitch_deg"] == pytest.approx(32.0, abs=0.3)
    assert m["roll_deg"] == pytest.approx(1.5, abs=0.3)
    assert set(m) == {"x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg"}
    # the written values are what the config's camera.mount accepts
    from edge.config import MountConfig

    assert MountConfig.model_validate(m).to_pose().z_m == pytest.approx(m["z_m"])


def test_row_curve_command(tmp_path, capsys):
    csv = tmp_path / "s.csv"
    rows = np.linspace(250, 470, 10)
    dist = 900.0 * np.exp(-0.025 * rows) + 5.0 * np.exp(-0.004 * rows)
    csv.write_text("row_px,distance_m\n" + "".join(f"{r},{d}\n" for r, d in zip(rows, dist)))
    out = tmp_path / "curve.yaml"
    rc, text, _ = run(["calibrate", "row-curve", "--samples", str(csv), "--out", str(out), "--report", str(tmp_path / "c.png"),
                       "--image-size", "640x480"], capsys)
    assert rc == 0 and "valid rows 250..470" in text
    from edge.config import load_row_curve

    curve = load_row_curve(out)
    assert curve.model == "exp2" and tuple(curve.valid_rows) == (250.0, 470.0)
    assert cv2.imread(str(tmp_path / "c.png")) is not None


def test_check_command_ranges_the_board(tmp_path, capsys):
    """A board upright facing a level camera at a known distance, ranged by known_size."""
    from edge.calibration.chessboard import Board

    board = Board(9, 6, 0.04)
    w, h = board.corner_box_m
    centre = np.array([0.05, -0.03, 1.1])
    R, t = np.eye(3), centre - np.array([w / 2, h / 2, 0.0])
    imgs, _ = render_views(TRUE_CAMERA, [(R, t)], board.pattern_size, board.square_m)
    cv2.imwrite(str(tmp_path / "board.png"), imgs[0])
    (tmp_path / "cam.yaml").write_text(yaml.safe_dump(TRUE_CAMERA.to_dict()))
    (tmp_path / "robot.yaml").write_text(
        "camera:\n  intrinsics: cam.yaml\n  mount: {z_m: 0.6}\n"
        "ranging:\n  label: {method: known_size, width_m: 0.1, height_m: 0.05}\n"
        "  box: {method: [known_size, ground_plane], width_m: 0.3, height_m: 0.2}\n"
    )
    true_range = float(np.linalg.norm(centre))
    rc, text, err = run(["calibrate", "check", "--config", str(tmp_path / "robot.yaml"), "--image", str(tmp_path / "board.png"),
                         "--square", "0.04", "--distance-m", f"{true_range:.4f}"], capsys)
    assert rc == 0, err
    from edge.calibration.check import check_board
    from edge.config import load_config

    cfg = load_config(tmp_path / "robot.yaml")
    rows, pnp, _ = check_board(dict(cfg.ranging.items()), TRUE_CAMERA, cfg.camera.mount.to_pose(), imgs[0], board, true_range)
    assert pnp == pytest.approx(true_range, rel=0.005)
    known = [r for r in rows if r.method == "known_size"]
    assert len(known) == 2 and all(abs(r.error_m) < 0.01 * true_range for r in known)
    assert {r.method for r in rows} == {"known_size", "ground_plane", "known_size+ground_plane"}
    assert text.count("known_size") >= 3


def test_check_says_a_stereo_method_is_not_checked_from_one_image():
    from types import SimpleNamespace

    from edge.calibration.check import check_board
    from edge.calibration.chessboard import Board

    board = Board(9, 6, 0.04)
    w, h = board.corner_box_m
    centre = np.array([0.0, 0.0, 1.0])
    imgs, _ = render_views(TRUE_CAMERA, [(np.eye(3), centre - np.array([w / 2, h / 2, 0.0]))], board.pattern_size, board.square_m)
    entry = SimpleNamespace(method=("stereo", "known_size"), width_m=0.1, height_m=0.05)
    rows, _, _ = check_board({"label": entry}, TRUE_CAMERA, MountPose(), imgs[0], board, 1.0)
    by_method = {r.method: r for r in rows}
    for m in ("stereo", "stereo+known_size"):
        assert by_method[m].range_m is None and by_method[m].status.startswith("not checked: stereo needs a left/right pair")


def test_a_wrong_board_size_is_refused_not_written(opencv_sample, tmp_path, capsys):
    # 7x5 inner corners on the sample's 9x6 board: a part of it is found, in another place each view
    out = tmp_path / "wrong.yaml"
    rc, _, err = run(["calibrate", "intrinsics", "--images", str(opencv_sample / "left*.jpg"), "--square", "1",
                      "--board", "7x5", "--out", str(out)], capsys)
    assert rc == 2 and "the corners fit no one camera. Does --board count the board's inner corners" in err
    assert not out.exists()


def test_stereo_with_mismatched_pairs_is_refused_not_written(sample_files, tmp_path, capsys):
    # left[i] paired with right[i + 1]: every pair shows the board from two moments
    left, right = sample_files
    for i, (lf, rf) in enumerate(zip(left[:-1], right[1:])):
        (tmp_path / f"left{i + 1:02d}.jpg").symlink_to(lf)
        (tmp_path / f"right{i + 1:02d}.jpg").symlink_to(rf)
    out = tmp_path / "stereo.yaml"
    rc, _, err = run(["calibrate", "stereo", "--left", str(tmp_path / "left*.jpg"), "--right", str(tmp_path / "right*.jpg"),
                      "--square", "1", "--out", str(out)], capsys)
    assert rc == 2 and not out.exists()
    assert "the left and right corners fit no one rig. Most likely the pairs are mismatched" in err
    assert "left01.jpg with right01.jpg" in err and "not taken at the same moment" in err and "--board" in err


def test_stereo_with_left_and_right_swapped_is_refused_not_written(opencv_sample, tmp_path, capsys):
    out = tmp_path / "stereo.yaml"
    rc, _, err = run(["calibrate", "stereo", "--left", str(opencv_sample / "right*.jpg"), "--right", str(opencv_sample / "left*.jpg"),
                      "--square", "1", "--out", str(out)], capsys)
    assert rc == 2 and not out.exists()
    assert "the left and right images look swapped: T_x is +3.3" in err and "Swap --left and --right" in err


def test_intrinsics_of_both_cameras_images_warns_that_they_mix(sample_files, tmp_path, capsys):
    left, right = sample_files
    for f in left[:4] + right[:4]:
        (tmp_path / Path(f).name.replace("left", "Left")).symlink_to(f)  # the test is case-insensitive
    out = tmp_path / "one.yaml"
    rc, text, _ = run(["calibrate", "intrinsics", "--images", str(tmp_path), "--square", "1", "--out", str(out)], capsys)
    assert rc == 0 and out.exists()
    msg = "the images mix left* and right* files (4 like Left01.jpg, 4 like right01.jpg): one calibration needs one camera's images"
    assert f"warning: {msg}" in text
    assert any(w.startswith(msg) for w in yaml.safe_load(out.read_text())["warnings"])
