"""`edge calibrate ground` on a board that was not lying flat on the floor: the mount is still
written (exit 0), with a warning on stderr, and in the file, that names the implausible figure
and the likely cause."""

from __future__ import annotations

import cv2
import pytest
import yaml

from edge.calibration.ground import doubts_about
from edge.camera_model import MountPose
from edge.cli import main
from tests.edge.calibration.sim_boards import TRUE_CAMERA, floor_board_pose, render_views


def _ground(image, intrinsics, out, square, capsys):
    rc = main(["calibrate", "ground", "--image", str(image), "--square", square, "--intrinsics", str(intrinsics),
               "--out", str(out)])
    got = capsys.readouterr()
    return rc, got.out, got.err


def test_a_held_up_board_of_the_real_sample_is_written_with_a_warning(real_stereo, opencv_sample, tmp_path, capsys):
    # OpenCV's stereo sample: a board held up in front of the camera, not lying on the floor
    intr = tmp_path / "left.yaml"
    intr.write_text(yaml.safe_dump(real_stereo.left_intrinsics.to_dict()))
    out = tmp_path / "mount.yaml"
    rc, text, err = _ground(opencv_sample / "left01.jpg", intr, out, "0.025", capsys)
    assert rc == 0 and out.is_file()
    m = yaml.safe_load(out.read_text())["camera"]["mount"]
    assert m["roll_deg"] == pytest.approx(120.9, abs=1.0) and m["pitch_deg"] == pytest.approx(71.6, abs=1.0)
    [line] = err.splitlines()
    assert line.startswith("edge calibrate ground: warning: roll +120.9 deg is beyond +-45 deg")
    assert "pitch +71.6 deg is beyond +60 deg (> 0 is down" in line
    assert "most likely the board was not lying flat on the floor" in line
    assert "warning" not in text  # said on stderr, not hidden in a redirected stdout
    assert line.removeprefix("edge calibrate ground: warning: ") in yaml.safe_load(out.read_text())["warnings"]


def _render(tmp_path, mount, ahead_m, square_m=0.05):
    R, t = floor_board_pose(mount, (9, 6), square_m, ahead_m)
    imgs, _ = render_views(TRUE_CAMERA, [(R, t)], (9, 6), square_m)
    cv2.imwrite(str(tmp_path / "floor.png"), imgs[0])
    (tmp_path / "cam.yaml").write_text(yaml.safe_dump(TRUE_CAMERA.to_dict()))
    return tmp_path / "floor.png", tmp_path / "cam.yaml"


@pytest.mark.parametrize(
    "mount, ahead_m, square, said",
    [
        # a camera rolled 50 deg over a real floor board: the figure is right, and still warned of
        (MountPose(0.0, 0.0, 0.7, 50.0, 35.0, 0.0), 0.9, "0.05", "roll +50.0 deg is beyond +-45 deg"),
        (MountPose(0.0, 0.0, 0.7, 0.0, 70.0, 0.0), 0.25, "0.05", "pitch +70.0 deg is beyond +60 deg"),
        # a 5 cm board given as 50 cm: ten times the height
        (MountPose(0.0, 0.0, 0.7, 0.0, 30.0, 0.0), 0.9, "0.5", "m is above 5 m: is --square the side of one square in metres"),
    ],
)
def test_implausible_figures_of_a_known_pose_are_warned_of_and_written(mount, ahead_m, square, said, tmp_path, capsys):
    image, intr = _render(tmp_path, mount, ahead_m)
    out = tmp_path / "mount.yaml"
    rc, _, err = _ground(image, intr, out, square, capsys)
    assert rc == 0 and out.is_file()
    assert said in err and err.startswith("edge calibrate ground: warning: ")


def test_a_plausible_mount_is_written_without_a_warning(tmp_path, capsys):
    image, intr = _render(tmp_path, MountPose(0.0, 0.0, 0.7, 1.5, 32.0, 0.0), 0.8)
    rc, _, err = _ground(image, intr, tmp_path / "mount.yaml", "0.05", capsys)
    assert rc == 0 and "warning" not in err
    assert yaml.safe_load((tmp_path / "mount.yaml").read_text())["warnings"] == []


@pytest.mark.parametrize(
    "roll, pitch, height, said",
    [
        (-46.0, 20.0, 0.5, ["roll -46.0 deg is beyond +-45 deg"]),
        (180.0, 20.0, 0.5, ["roll +180.0 deg", "180 upside down"]),
        (0.0, -61.0, 0.5, ["pitch -61.0 deg is beyond -60 deg (< 0 is up"]),
        (0.0, 20.0, 5.5, ["height 5.50 m is above 5 m"]),
        (45.0, 60.0, 5.0, []),  # the limits themselves pass
        (-45.0, -60.0, 0.01, []),
    ],
)
def test_doubts_name_each_figure_beyond_its_limit(roll, pitch, height, said):
    doubts = " | ".join(doubts_about(MountPose(0.0, 0.0, height, roll, pitch, 0.0)))
    assert all(s in doubts for s in said)
    assert bool(doubts) == bool(said)
