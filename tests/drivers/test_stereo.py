"""Stereo sources: a synchronized pair of (fake) cameras, side-by-side devices, image pairs, video
pairs through real OpenCV, and the simulator's stereo frames."""

from __future__ import annotations

import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.camera_model import CameraModel
from edge.errors import CameraError
from drivers.stereo import (
    ImagePairSource,
    SideBySideSource,
    StereoPairSource,
    load_pair,
    open_stereo_source,
    pair_image_files,
    parse_sbs_url,
    split_side_by_side,
)

H, W = 24, 32


def img(value: int, shape=(H, W, 3)) -> np.ndarray:
    return np.full(shape, value, np.uint8)


class FakeCapture:
    """A VideoCapture-like camera: ``frames`` delivered once each, ``stamps_ms`` its buffer
    timestamps (CAP_PROP_POS_MSEC; 0 = none), every call logged to the shared ``log``."""

    def __init__(self, name: str, frames, log: list, stamps_ms=None, opened: bool = True, fail_after=None):
        self.name, self.frames, self.log = name, list(frames), log
        self.stamps_ms = stamps_ms
        self.opened = opened
        self.fail_after = fail_after
        self.i = -1
        self.props: list[tuple[int, float]] = []
        self.released = False
        self.lock = threading.Lock()

    def isOpened(self) -> bool:
        return self.opened

    def grab(self) -> bool:
        self.log.append((self.name, "grab"))
        if self.i + 1 >= len(self.frames) or (self.fail_after is not None and self.i + 1 >= self.fail_after):
            return False
        self.i += 1
        return True

    def retrieve(self):
        self.log.append((self.name, "retrieve"))
        return True, self.frames[self.i].copy()

    def read(self):
        return (self.retrieve() if self.grab() else (False, None))

    def set(self, prop, value) -> bool:
        self.props.append((prop, value))
        return True

    def get(self, prop) -> float:
        if prop == cv2.CAP_PROP_POS_MSEC:
            return float(self.stamps_ms[self.i]) if self.stamps_ms is not None and self.i >= 0 else 0.0
        return 0.0

    def release(self) -> None:
        self.released = True


def factory_of(caps: dict):
    return lambda url: caps[url]


def drain(src, max_frames: int = 1000, timeout_s: float = 2.0) -> list:
    out = []
    while len(out) < max_frames:
        f = src.read(timeout_s)
        if f is None:
            break
        out.append(f)
    return out


def test_pair_grabs_both_then_retrieves_both():
    log: list = []
    n = 5
    caps = {"L": FakeCapture("L", [img(i) for i in range(n)], log),
            "R": FakeCapture("R", [img(100 + i) for i in range(n)], log)}
    src = StereoPairSource("L", "R", capture_factory=factory_of(caps), max_failures=1)
    src.open()
    frames = drain(src)
    src.close()
    assert log[:4] == [("L", "grab"), ("R", "grab"), ("L", "retrieve"), ("R", "retrieve")]
    # every delivered frame is one pair, left i with right i, in order
    assert frames
    for f in frames:
        i = int(f.image[0, 0, 0])
        assert int(f.right[0, 0, 0]) == 100 + i
    assert [f.seq for f in frames] == sorted(f.seq for f in frames)
    assert src.stats.captured == n
    assert src.state == "closed"
    assert caps["L"].released and caps["R"].released


def test_a_camera_that_stops_fails_the_source_naming_the_side():
    log: list = []
    caps = {"L": FakeCapture("L", [img(i) for i in range(10)], log),
            "R": FakeCapture("R", [img(i) for i in range(10)], log, fail_after=3)}
    src = StereoPairSource("L", "R", capture_factory=factory_of(caps), max_failures=3)
    src.open()
    drain(src)
    assert src.state == "failed"
    assert isinstance(src.error, CameraError) and "right camera stopped" in str(src.error)
    src.close()


@pytest.mark.parametrize("left_ms, right_ms, median_ns, max_ns, source", [
    ([1000.0, 1033.3, 1066.6, 1100.0, 1133.3], [1000.5, 1033.8, 1067.1, 1103.0, 1133.8], 500_000, 3_000_000, "device"),
    ([1000.0, 1033.3, 1066.6], [999.0, 1032.3, 1065.6], -1_000_000, 1_000_000, "device"),
])
def test_skew_from_device_timestamps(left_ms, right_ms, median_ns, max_ns, source):
    log: list = []
    n = len(left_ms)
    caps = {"L": FakeCapture("L", [img(i) for i in range(n)], log, stamps_ms=left_ms),
            "R": FakeCapture("R", [img(i) for i in range(n)], log, stamps_ms=right_ms)}
    src = StereoPairSource("L", "R", capture_factory=factory_of(caps), max_failures=1)
    src.open()
    drain(src)
    st = src.stats
    src.close()
    assert st.pairs == n
    assert st.skew_median_ns == pytest.approx(median_ns, abs=1)
    assert st.skew_max_ns == pytest.approx(max_ns, abs=1)
    assert st.skew_source == source


def test_skew_falls_back_to_host_grab_times():
    log: list = []
    caps = {"L": FakeCapture("L", [img(i) for i in range(3)], log),
            "R": FakeCapture("R", [img(i) for i in range(3)], log)}
    src = StereoPairSource("L", "R", capture_factory=factory_of(caps), max_failures=1)
    src.open()
    frames = drain(src)
    st = src.stats
    src.close()
    assert st.skew_source == "host" and st.pairs == 3
    assert st.skew_median_ns >= 0 and st.skew_max_ns >= st.skew_median_ns
    assert all(f.t_mono_ns > 0 for f in frames)


def test_requested_format_is_applied_fourcc_first():
    log: list = []
    caps = {"L": FakeCapture("L", [img(0)], log), "R": FakeCapture("R", [img(0)], log)}
    src = StereoPairSource("L", "R", width=640, height=480, fps=30, fourcc="MJPG",
                           capture_factory=factory_of(caps), max_failures=1)
    src.open()
    src.close()
    for cap in caps.values():
        props = [p for p, _ in cap.props]
        assert props[0] == cv2.CAP_PROP_FOURCC
        assert dict(cap.props)[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"MJPG")
        assert dict(cap.props)[cv2.CAP_PROP_FRAME_WIDTH] == 640
        assert dict(cap.props)[cv2.CAP_PROP_FRAME_HEIGHT] == 480
        assert dict(cap.props)[cv2.CAP_PROP_FPS] == 30


def test_size_mismatch_between_the_cameras_is_an_error():
    log: list = []
    caps = {"L": FakeCapture("L", [img(0)] * 3, log), "R": FakeCapture("R", [img(0, (H, W + 2, 3))] * 3, log)}
    src = StereoPairSource("L", "R", capture_factory=factory_of(caps))
    src.open()
    drain(src)
    assert src.state == "failed" and "set the same width and height" in str(src.error)
    src.close()


def test_a_camera_that_does_not_open():
    log: list = []
    caps = {"L": FakeCapture("L", [img(0)], log), "R": FakeCapture("R", [img(0)], log, opened=False)}
    src = StereoPairSource("L", "R", capture_factory=factory_of(caps))
    with pytest.raises(CameraError, match="R: cannot open"):
        src.open()
    assert caps["L"].released  # the left one is not left open
    with pytest.raises(CameraError, match="no such video device"):
        StereoPairSource("/dev/video97", "/dev/video98").open()


def test_grey_frames_become_bgr():
    log: list = []
    caps = {"L": FakeCapture("L", [img(7, (H, W))], log), "R": FakeCapture("R", [img(9, (H, W))], log)}
    src = StereoPairSource("L", "R", capture_factory=factory_of(caps), max_failures=1)
    src.open()
    f = src.read(2.0)
    src.close()
    assert f.image.shape == (H, W, 3) and f.right.shape == (H, W, 3)
    assert f.image[0, 0].tolist() == [7, 7, 7] and f.right[0, 0].tolist() == [9, 9, 9]


# ----- side by side ----------------------------------------------------------------------------
def sbs_frame(value_left: int, value_right: int) -> np.ndarray:
    f = np.zeros((H, 2 * W, 3), np.uint8)
    f[:, :W] = value_left
    f[:, W:] = value_right
    f[0, 0] = (1, 2, 3)  # the left view's own top-left pixel
    f[0, W] = (4, 5, 6)  # the right view's
    return f


@pytest.mark.parametrize("swap", [False, True])
def test_side_by_side_split(swap):
    frame = sbs_frame(10, 200)
    left, right = split_side_by_side(frame, swap)
    a, b = (frame[:, :W], frame[:, W:])
    np.testing.assert_array_equal(left, b if swap else a)
    np.testing.assert_array_equal(right, a if swap else b)
    left[...] = 0
    assert frame[5, 5, 0] == 10  # halves are copies


def test_side_by_side_odd_width():
    with pytest.raises(CameraError, match="odd width"):
        split_side_by_side(np.zeros((4, 7, 3), np.uint8))


def test_side_by_side_source_frames():
    log: list = []
    cap = FakeCapture("S", [sbs_frame(i, 100 + i) for i in range(4)], log)
    src = open_stereo_source("S?sbs=1", capture_factory=lambda url: cap)
    assert isinstance(src, SideBySideSource) and src.url == "S"
    src.max_failures = 1
    src.open()
    frames = drain(src)
    src.close()
    assert frames
    for f in frames:
        assert f.image.shape == (H, W, 3) and f.right.shape == (H, W, 3)
        assert f.image[0, 0].tolist() == [1, 2, 3] and f.right[0, 0].tolist() == [4, 5, 6]
        assert int(f.right[5, 5, 0]) == 100 + int(f.image[5, 5, 0])


@pytest.mark.parametrize("url, expected", [
    ("/dev/video0?sbs=1", ("/dev/video0", False)),
    ("0?sbs=1", ("0", False)),
    ("/dev/video2?sbs=swap", ("/dev/video2", True)),
    ("pair.mp4?sbs=rl", ("pair.mp4", True)),
    ("/dev/video0", None),
    ("folder?loop=1", None),
    ("v4l2src ! videoconvert ! appsink", None),
])
def test_parse_sbs_url(url, expected):
    assert parse_sbs_url(url) == expected


@pytest.mark.parametrize("url, match", [
    ("/dev/video0?sbs=2", "sbs='2'"),
    ("/dev/video0?sbs=1&fps=3", "unknown option"),
])
def test_parse_sbs_url_errors(url, match):
    with pytest.raises(CameraError, match=match):
        parse_sbs_url(url)


# ----- image pairs -----------------------------------------------------------------------------
def write(path: Path, value: int, shape=(H, W, 3)) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img(value, shape))
    return path


def test_load_pair(tmp_path):
    lp, rp = write(tmp_path / "l.png", 10), write(tmp_path / "r.png", 20, (H, W))  # right one grey
    f = load_pair(lp, rp)
    assert f.image.shape == f.right.shape == (H, W, 3)
    assert int(f.image[0, 0, 0]) == 10 and f.right[0, 0].tolist() == [20, 20, 20]


@pytest.mark.parametrize("right_shape, match", [((H + 1, W, 3), "same size")])
def test_load_pair_errors(tmp_path, right_shape, match):
    lp, rp = write(tmp_path / "l.png", 10), write(tmp_path / "r.png", 20, right_shape)
    with pytest.raises(CameraError, match=match):
        load_pair(lp, rp)
    with pytest.raises(CameraError, match="no such image file"):
        load_pair(lp, tmp_path / "missing.png")
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(CameraError, match="cannot decode"):
        load_pair(lp, tmp_path / "bad.png")


def test_pairs_by_name_and_by_order(tmp_path):
    # same names on both sides (KITTI style): paired by name in natural order
    for i in (2, 10, 1):
        write(tmp_path / "a" / f"{i:d}.png", i)
        write(tmp_path / "b" / f"{i:d}.png", 100 + i)
    pairs = pair_image_files(str(tmp_path / "a"), str(tmp_path / "b"))
    assert [(p.name, q.name) for p, q in pairs] == [("1.png", "1.png"), ("2.png", "2.png"), ("10.png", "10.png")]
    # different names, the same count: paired by order
    for i in range(3):
        write(tmp_path / "c" / f"left{i}.png", i)
        write(tmp_path / "d" / f"right{i}.png", i)
    pairs = pair_image_files(str(tmp_path / "c"), str(tmp_path / "d"))
    assert [(p.name, q.name) for p, q in pairs] == [(f"left{i}.png", f"right{i}.png") for i in range(3)]
    # globs in one folder (Middlebury-like im0/im1 naming)
    for i in range(2):
        write(tmp_path / "e" / f"s{i}_L.png", i)
        write(tmp_path / "e" / f"s{i}_R.png", i)
    pairs = pair_image_files(str(tmp_path / "e" / "*_L.png"), str(tmp_path / "e" / "*_R.png"))
    assert [(p.name, q.name) for p, q in pairs] == [("s0_L.png", "s0_R.png"), ("s1_L.png", "s1_R.png")]


def test_pair_counts_must_match(tmp_path):
    write(tmp_path / "a" / "x.png", 1)
    write(tmp_path / "a" / "y.png", 1)
    write(tmp_path / "b" / "z.png", 1)
    with pytest.raises(CameraError, match="holds 2 images but"):
        pair_image_files(str(tmp_path / "a"), str(tmp_path / "b"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(CameraError, match="no image files"):
        pair_image_files(str(tmp_path / "a"), str(tmp_path / "empty"))


def test_image_pair_source_reads_every_pair_then_ends(tmp_path):
    for i in range(4):
        write(tmp_path / "left" / f"{i:03d}.png", 10 * i)
        write(tmp_path / "right" / f"{i:03d}.png", 10 * i + 5)
    src = open_stereo_source(str(tmp_path / "left"), str(tmp_path / "right"))
    assert isinstance(src, ImagePairSource)
    with src:
        frames = drain(src)
        assert src.state == "ended"
    assert [int(f.image[0, 0, 0]) for f in frames] == [0, 10, 20, 30]
    assert [int(f.right[0, 0, 0]) for f in frames] == [5, 15, 25, 35]
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert [f.source for f in frames] == [f"{tmp_path / 'left' / f'{i:03d}.png'}|{tmp_path / 'right' / f'{i:03d}.png'}"
                                          for i in range(4)]  # each frame names its pair


def test_video_file_pair_through_opencv(tmp_path):
    paths = []
    for side, base in (("l", 40), ("r", 120)):
        p = tmp_path / f"{side}.avi"
        vw = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
        if not vw.isOpened():
            pytest.skip("this OpenCV build cannot write MJPG .avi files")
        for i in range(6):
            vw.write(img(base + 10 * i, (48, 64, 3)))
        vw.release()
        paths.append(str(p))
    src = open_stereo_source(paths[0], paths[1])
    assert isinstance(src, StereoPairSource)
    with src:
        frames = drain(src)
        assert src.state == "ended"
        st = src.stats
    assert len(frames) == 6 and st.pairs == 6
    for i, f in enumerate(frames):
        assert abs(float(f.image.mean()) - (40 + 10 * i)) < 4
        assert abs(float(f.right.mean()) - (120 + 10 * i)) < 4
    assert st.skew_max_ns == 0  # the files' positions advance together


@pytest.mark.parametrize("left, right, match", [
    ("", None, "empty"),
    ("/dev/video0", None, "not a stereo source on its own"),
    ("/dev/video0?sbs=1", "/dev/video1", "do not also give right_url"),
])
def test_open_stereo_source_errors(left, right, match):
    with pytest.raises(CameraError, match=match):
        open_stereo_source(left, right)


def test_open_stereo_source_mixed_kinds(tmp_path):
    write(tmp_path / "l" / "a.png", 1)
    with pytest.raises(CameraError, match="one is an image folder"):
        open_stereo_source(str(tmp_path / "l"), "/dev/video0")


def test_bad_fourcc():
    with pytest.raises(CameraError, match="fourcc"):
        StereoPairSource("0", "1", fourcc="MJPEG")


def test_sim_stereo_frames_carry_the_right_view():
    from drivers.sim import SimSource

    cam = CameraModel.from_fov(160, 120, 70)
    with SimSource("sim://greenhouse?stereo=0.06&fps=0&noise=0", cam) as src:
        f = src.read(5.0)
    assert f is not None and f.right is not None
    assert f.right.shape == f.image.shape == (120, 160, 3)
    assert not np.array_equal(f.image, f.right)


@pytest.mark.parametrize("width, height, asked", [(W, H, (2 * W, H)), (None, None, (None, None))])
def test_side_by_side_width_is_per_view_and_the_device_is_asked_for_both(width, height, asked, caplog):
    """source.width/height mean one view's size for every stereo source (the size the intrinsics
    are scaled to); a side-by-side device delivers both views in one frame twice as wide."""
    cap = FakeCapture("S", [sbs_frame(i, 100 + i) for i in range(3)], [])
    src = open_stereo_source("S?sbs=1", width=width, height=height, capture_factory=lambda url: cap)
    src.max_failures = 1
    src.open()
    frames = drain(src)
    src.close()
    props = dict(cap.props)
    assert (props.get(cv2.CAP_PROP_FRAME_WIDTH), props.get(cv2.CAP_PROP_FRAME_HEIGHT)) == asked
    assert frames and all(f.image.shape == f.right.shape == (H, W, 3) for f in frames)
    assert not [r for r in caplog.records if "per view" in r.getMessage()]


def test_side_by_side_device_that_ignores_the_size_is_reported(caplog):
    cap = FakeCapture("S", [sbs_frame(i, 100 + i) for i in range(2)], [])
    src = SideBySideSource("S", width=2 * W, height=H, capture_factory=lambda url: cap, max_failures=1)
    src.open()
    frames = drain(src)
    src.close()
    assert frames and frames[0].image.shape == (H, W, 3)
    (warn,) = [r for r in caplog.records if "per view" in r.getMessage()]
    assert f"asked for {2 * W}x{H} per view" in warn.getMessage() and f"gives {W}x{H} per view" in warn.getMessage()


def test_image_pair_source_skips_a_bad_pair_and_goes_on(tmp_path, caplog):
    for i in range(4):
        write(tmp_path / "left" / f"{i:03d}.png", 10 * i)
        write(tmp_path / "right" / f"{i:03d}.png", 10 * i + 5)
    (tmp_path / "right" / "001.png").write_bytes(b"\x89PNG\r\n\x1a\n junk")  # does not decode
    cv2.imwrite(str(tmp_path / "left" / "002.png"), img(20, (H + 2, W, 3)))  # another size than its right
    with open_stereo_source(str(tmp_path / "left"), str(tmp_path / "right")) as src:
        frames = drain(src)
        assert src.state == "ended"
    assert [int(f.image[0, 0, 0]) for f in frames] == [0, 30]
    assert [int(f.right[0, 0, 0]) for f in frames] == [5, 35]
    assert src.skipped == 2 and len([r for r in caplog.records if "pair skipped" in r.getMessage()]) == 2
