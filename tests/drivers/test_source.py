"""The newest-frame machinery: LatestFrameGrabber and ThreadedSource, with fake devices."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from edge.errors import CameraError
from edge.types import Frame
from drivers.source import LatestFrameGrabber, Pacer, SourceStats, ThreadedSource
from edge.interfaces import FrameSource


def _frame(seq: int) -> Frame:
    return Frame(image=np.full((2, 2, 3), seq % 256, np.uint8), t_mono_ns=time.monotonic_ns(), seq=seq)


def test_grabber_keeps_only_the_newest_and_counts_the_rest():
    g = LatestFrameGrabber()
    for i in range(5):
        g.put(_frame(i))
    got = g.get(0.0)
    assert got.seq == 4
    assert g.get(0.0) is None  # nothing newer yet
    assert g.stats == SourceStats(captured=5, dropped=4, delivered=1)


def test_grabber_get_waits_for_a_frame_and_times_out():
    g = LatestFrameGrabber()
    assert g.get(0.05) is None
    threading.Timer(0.02, g.put, args=(_frame(7),)).start()
    assert g.get(2.0).seq == 7


class FakeCamera(ThreadedSource):
    """Delivers ``n`` frames as fast as possible (or fails at frame ``fail_at``)."""

    def __init__(self, n: int, fail_at: int | None = None, period_s: float = 0.0) -> None:
        super().__init__("fake://cam")
        self.n, self.fail_at, self.period_s = n, fail_at, period_s
        self.i = 0
        self.closed = 0

    def _open_device(self):
        self.i = 0

    def _grab(self):
        if self.period_s:
            time.sleep(self.period_s)
        if self.fail_at is not None and self.i == self.fail_at:
            raise OSError("device unplugged")
        if self.i >= self.n:
            return None
        self.i += 1
        return np.full((4, 4, 3), self.i % 256, np.uint8), {}

    def _close_device(self):
        self.closed += 1


def _drain(src: ThreadedSource, consumer_delay_s: float) -> list[Frame]:
    frames = []
    while True:
        f = src.read(0.5)
        if f is None:
            if src.state != "running":
                return frames
            continue
        frames.append(f)
        time.sleep(consumer_delay_s)


def test_slow_consumer_gets_newest_frames_and_stale_ones_are_dropped():
    src = FakeCamera(200, period_s=0.001)
    with src:
        frames = _drain(src, consumer_delay_s=0.01)
    st = src.stats
    assert src.state == "closed" and src.closed == 1
    assert st.captured == 200
    assert st.dropped > 50  # the consumer is ~10x slower than the camera
    assert st.delivered == len(frames) and st.captured == st.dropped + st.delivered
    seqs = [f.seq for f in frames]
    assert seqs == sorted(set(seqs)) and seqs[-1] == 199  # increasing, and the last one arrives
    ts = [f.t_mono_ns for f in frames]
    assert all(a < b for a, b in zip(ts, ts[1:]))
    assert all(f.source == "fake://cam" for f in frames)


def test_end_of_stream_is_reported_not_raised():
    src = FakeCamera(3)
    src.open()
    frames = _drain(src, 0.0)
    assert src.state == "ended" and src.ended and 1 <= len(frames) <= 3
    assert src.read(0.01) is None
    src.close()
    src.close()  # idempotent
    assert src.closed == 1


def test_a_failing_device_turns_failed_and_nothing_escapes():
    src = FakeCamera(100, fail_at=5)
    src.open()
    _drain(src, 0.0)
    assert src.state == "failed"
    assert isinstance(src.error, OSError)
    assert src.read(0.01) is None
    src.close()


def test_synchronous_mode_drops_nothing():
    src = FakeCamera(20)
    src.synchronous = True
    with src:
        frames = _drain(src, 0.0)
    assert [f.seq for f in frames] == list(range(20))
    assert src.stats == SourceStats(captured=20, dropped=0, delivered=20)


def test_read_before_open_and_reopen_after_close_are_errors():
    src = FakeCamera(1)
    with pytest.raises(CameraError, match="fake://cam"):
        src.read(0.0)
    src.open()
    src.close()
    with pytest.raises(CameraError, match="closed"):
        src.open()


def test_open_errors_are_translated_with_the_name():
    class Broken(FakeCamera):
        def _open_device(self):
            raise OSError("no such device")

    src = Broken(1)
    with pytest.raises(CameraError, match="fake://cam.*no such device"):
        src.open()
    assert src.state == "failed"
    src.close()


def test_fake_satisfies_the_protocol():
    assert isinstance(FakeCamera(1), FrameSource)


@pytest.mark.parametrize("fps,period_s", [(50.0, 0.02), (0.0, 0.0), (None, 0.0)])
def test_pacer_period(fps, period_s):
    assert Pacer(fps).period_s == pytest.approx(period_s)


def test_pacer_wakes_up_when_stopped():
    stop = threading.Event()
    p = Pacer(0.01, stop)  # a 100 s period
    p.wait()  # the first call does not wait
    stop.set()
    p.wait()  # returns at once because stop is set (would hang the test otherwise)
