"""OpenCV capture drivers on files written here, and open_source's dispatch and errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.camera_model import CameraModel
from edge.errors import CameraError
from drivers.camera import ImageFolderSource, VideoCaptureSource, open_source, probe_source
from drivers.sim import SimSource


def _pattern(i: int, w: int = 64, h: int = 48) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = (20 * i % 256, 255 - 20 * i % 256, 100)
    cv2.putText(img, str(i), (5, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (255, 255, 255), 2)
    return img


def _read_all(src, timeout_s: float = 2.0) -> list:
    frames = []
    while True:
        f = src.read(timeout_s)
        if f is None:
            if src.state != "running":
                return frames
            continue
        frames.append(f)


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    for i in (2, 0, 1):  # written out of order: the source sorts by name
        cv2.imwrite(str(d / f"frame_{i:03d}.png"), _pattern(i))
    (d / "notes.txt").write_text("not an image")
    return d


def test_image_folder_in_order_then_ended(folder):
    with ImageFolderSource(folder) as src:
        frames = _read_all(src)
        assert src.state == "ended"
    assert [f.seq for f in frames] == [0, 1, 2]
    for i, f in enumerate(frames):
        assert np.array_equal(f.image, _pattern(i))  # PNG is lossless
        assert f.source == str(folder / f"frame_{i:03d}.png")  # each frame names its file
    assert src.stats.dropped == 0


def test_image_folder_loops(folder):
    with ImageFolderSource(folder, loop=True) as src:
        frames = [src.read(1.0) for _ in range(7)]
    assert [int(f.image[0, 0, 0]) for f in frames] == [20 * (k % 3) for k in range(7)]


def test_image_folder_paced_runs_in_a_thread(folder):
    with ImageFolderSource(folder, fps=200) as src:
        frames = _read_all(src)
    st = src.stats
    assert st.captured == 3 and st.delivered == len(frames) and st.dropped == 3 - len(frames)


def test_open_source_folder_with_loop_option(folder):
    src = open_source(f"{folder}?loop=1")
    assert isinstance(src, ImageFolderSource) and src.loop
    with pytest.raises(CameraError, match="unknown option"):
        open_source(f"{folder}?shuffle=1")


def test_empty_folder_is_an_error(tmp_path):
    with pytest.raises(CameraError, match="no image files"):
        ImageFolderSource(tmp_path).open()


@pytest.fixture
def video(tmp_path):
    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    if not vw.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG .avi")
    for i in range(10):
        vw.write(_pattern(i))
    vw.release()
    return path


def test_video_file_plays_to_the_end(video):
    src = open_source(str(video), fps=500)
    assert isinstance(src, VideoCaptureSource)
    with src:
        frames = _read_all(src)
        assert src.state == "ended"
        assert src.actual["width"] == 64 and src.actual["height"] == 48
    st = src.stats
    assert st.captured == 10 and st.delivered + st.dropped == 10
    # the newest frame arrives last; MJPG is lossy, so compare loosely
    last = frames[-1]
    assert last.seq == 9
    assert np.abs(last.image.astype(int) - _pattern(9).astype(int)).mean() < 8
    src.close()  # idempotent


def test_missing_video_file(tmp_path):
    with pytest.raises(CameraError, match="nothing.avi"):
        open_source(str(tmp_path / "nothing.avi"))


@pytest.mark.parametrize("url,match", [
    ("foo://bar", "unknown scheme 'foo'"),
    ("oak://?fps=abc", "fps"),
    ("/dev/video99", "no such video device"),
    ("", "empty"),
    ("/no/such/path", "no such file, folder or device"),
    ("sim://warehouse", "needs the camera model"),
])
def test_open_source_errors_name_the_url(url, match):
    with pytest.raises(CameraError, match=match) as info:
        open_source(url)
    if url:
        assert url in str(info.value)


def test_open_source_dispatches_oak_and_stereo(folder):
    from drivers.oak import OakSource
    from drivers.stereo import ImagePairSource

    assert isinstance(open_source("oak://"), OakSource)  # depthai is only needed on open()
    assert isinstance(open_source(str(folder), right_url=str(folder)), ImagePairSource)


def test_open_source_rejects_single_images(folder):
    with pytest.raises(CameraError, match="single image"):
        open_source(str(folder / "frame_000.png"))


def test_bad_fourcc():
    with pytest.raises(CameraError, match="fourcc"):
        VideoCaptureSource("0", fourcc="MJPEG")


@pytest.mark.parametrize("url,kind", [("0", "device"), ("/dev/video3", "device"),
                                      ("rtsp://10.0.0.2/stream", "stream"),
                                      ("videotestsrc ! appsink", "gstreamer")])
def test_capture_kinds(url, kind):
    src = VideoCaptureSource(url)
    assert src._target()[2] == kind


def test_open_source_sim_scales_the_camera():
    cam = CameraModel.from_fov(640, 480, 70)
    src = open_source("sim://greenhouse?seed=1", camera=cam, width=320, height=240, fps=0)
    assert isinstance(src, SimSource)
    assert src.camera.image_size_wh == (320, 240) and src.fps == 0
    with src:
        f = src.read(1.0)
    assert f.image.shape == (240, 320, 3) and f.truth is not None


class HungCapture:
    """A cv2.VideoCapture-like device: the first read() delivers, the second hangs until
    ``unblock`` is set (or 5 s pass), like a USB camera that stopped mid-transfer."""

    def __init__(self) -> None:
        import threading

        self.unblock = threading.Event()
        self.in_hung_read = threading.Event()
        self.released = threading.Event()
        self.reads = 0
        self.reading = False
        self.released_during_read = False
        self.hang_timed_out = False

    def isOpened(self) -> bool:
        return True

    def set(self, prop, value) -> bool:
        return True

    def get(self, prop) -> float:
        return 0.0

    def read(self):
        self.reads += 1
        if self.reads >= 2:
            self.reading = True
            self.in_hung_read.set()
            self.hang_timed_out = not self.unblock.wait(5.0)
            self.reading = False
        return True, np.zeros((6, 8, 3), np.uint8)

    def release(self) -> None:
        if self.reading:
            self.released_during_read = True
        self.released.set()


def test_close_does_not_wait_for_a_hung_read_and_the_device_is_released_after_it():
    import time

    cap = HungCapture()
    src = VideoCaptureSource("0", capture_factory=lambda target, api: cap)
    src.open()
    assert cap.in_hung_read.wait(2.0)
    t0 = time.monotonic()
    src.close()
    close_s = time.monotonic() - t0
    # close() came back while read() was still stuck, and did not release the device under it
    assert not cap.hang_timed_out and cap.reading and not cap.released.is_set()
    assert close_s < 1.0  # issue 6: SIGTERM stops within 1 s
    assert src.state == "closed"
    cap.unblock.set()
    assert cap.released.wait(2.0)  # released by the capture thread once read() returned
    assert not cap.released_during_read and src.state == "closed"
    src.close()  # idempotent, still released once


@pytest.fixture
def folder_with_bad_files(tmp_path):
    d = tmp_path / "mixed"
    d.mkdir()
    cv2.imwrite(str(d / "frame_000.png"), _pattern(0))
    (d / "frame_001.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")  # a PNG header, then junk
    cv2.imwrite(str(d / "frame_002.png"), _pattern(2))
    (d / "frame_003.jpg").write_bytes(b"")
    cv2.imwrite(str(d / "frame_004.png"), _pattern(4))
    return d


@pytest.mark.parametrize("fps", [0.0, 200.0])  # synchronous and threaded
def test_undecodable_images_are_skipped_and_the_folder_goes_on(folder_with_bad_files, fps, caplog):
    with ImageFolderSource(folder_with_bad_files, fps=fps) as src:
        frames = _read_all(src)
        assert src.state == "ended"
        dropped = src.stats.dropped  # threaded: a loaded machine may let a newer frame replace one
    assert len(frames) + dropped == 3 and len(frames) >= 1
    good = [_pattern(i) for i in (0, 2, 4)]
    shown = [next(i for i, g in enumerate(good) if np.array_equal(f.image, g)) for f in frames]
    assert shown == sorted(set(shown))  # decodable frames only, in order
    if fps == 0.0:
        assert shown == [0, 1, 2]  # synchronous: nothing dropped
    assert src.skipped == 2
    bad = [r for r in caplog.records if r.levelname == "WARNING" and "cannot decode" in r.getMessage()]
    assert {r.getMessage().split(":")[0].rsplit("/", 1)[-1] for r in bad} == {"frame_001.png", "frame_003.jpg"}


def test_looping_folder_skips_bad_files_every_pass(folder_with_bad_files):
    src = ImageFolderSource(folder_with_bad_files, loop=True)
    src.open()
    try:
        frames = [src.read(1.0) for _ in range(7)]
    finally:
        src.close()
    got = [next(i for i in (0, 2, 4) if np.array_equal(f.image, _pattern(i))) for f in frames]
    assert got == [0, 2, 4, 0, 2, 4, 0] and src.skipped == 4


def test_a_folder_of_files_that_are_not_images_fails_at_open(tmp_path):
    d = tmp_path / "bad"
    d.mkdir()
    for name in ("a.png", "b.jpg"):
        (d / name).write_bytes(b"junk")
    src = ImageFolderSource(d, loop=True)
    with pytest.raises(CameraError, match="none of its 2 image files is an image OpenCV can decode"):
        src.open()
    with pytest.raises(CameraError, match="none of its 2 image files"):
        probe_source(src)  # what check-config runs, without opening


@pytest.mark.parametrize("loop", [True, False])
def test_a_folder_of_only_undecodable_images_fails_instead_of_spinning(tmp_path, loop):
    # the files start like images (OpenCV's signature check passes) but do not decode; played
    # once, such a folder fails too: it must not end as if it had been played
    d = tmp_path / "bad"
    d.mkdir()
    (d / "a.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"junk" * 10)
    (d / "b.jpg").write_bytes(b"\xff\xd8\xff\xe0" + b"junk" * 10)
    src = ImageFolderSource(d, loop=loop)
    src.open()
    try:
        assert src.read(1.0) is None
        assert src.state == "failed" and "none of its 2 image files" in str(src.error)
    finally:
        src.close()


def test_a_folder_that_cannot_be_listed_is_a_camera_error(tmp_path, monkeypatch):
    from pathlib import Path

    d = tmp_path / "locked"
    d.mkdir()

    def refuse(self):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "iterdir", refuse)
    with pytest.raises(CameraError, match="locked: cannot list the folder: Permission denied"):
        probe_source(ImageFolderSource(d))
