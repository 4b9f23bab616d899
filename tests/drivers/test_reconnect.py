"""ReconnectingSource on a camera rig that fails on demand: losses of each kind are detected,
the read side never blocks past its timeout, reopening backs off and resumes by itself."""

from __future__ import annotations

import threading
import time

import pytest

from drivers.reconnect import ReconnectingSource
from edge.errors import CameraError
from tests.fakes import Rig, RigSource, wait_for


def read_until(src, cond, timeout_s: float = 3.0):
    """Read (as the loop does) until cond(frame) holds; returns (frames read, elapsed s)."""
    t0 = time.monotonic()
    frames = []
    while time.monotonic() - t0 < timeout_s:
        f = src.read(0.05)
        frames.append(f)
        if cond(f):
            break
    return frames, time.monotonic() - t0


@pytest.mark.parametrize("mode,kind", [("fail", "failed"), ("end", "ended"), ("raise", "read_error"), ("silent", "stalled")])
def test_each_kind_of_loss_is_detected_and_the_source_reopened(mode, kind):
    rig = Rig()
    src = ReconnectingSource(rig.factory, stall_s=0.2, backoff_min_s=0.02, backoff_max_s=0.05)
    src.open()
    try:
        assert src.read(0.1) is not None
        rig.made[0].mode = mode
        frames, _ = read_until(src, lambda f: src.state == "reconnecting" or src.reconnect_stats.reconnects, 2.0)
        assert all(f is None for f in frames)
        frames, _ = read_until(src, lambda f: f is not None, 2.0)
        assert frames[-1] is not None and frames[-1].source == "rig://cam"
        rs = src.reconnect_stats
        assert rs.losses == 1 and rs.reconnects == 1 and dict(rs.loss_kinds) == {kind: 1}
        assert rig.opens == 2 and rig.made[0].state == "closed"
        assert src.state == "running" and src.is_up and src.ended is False
    finally:
        src.close()


def test_a_finite_source_that_ends_ends_the_wrapper_instead_of_being_reopened():
    rig = Rig()
    rig.finite = True
    src = ReconnectingSource(rig.factory, stall_s=0.2, backoff_min_s=0.02, backoff_max_s=0.05)
    src.open()
    try:
        assert src.read(0.1) is not None and not src.ended
        rig.made[0].mode = "end"
        assert src.read(0.1) is None
        assert src.ended and src.state == "ended" and not src.is_up and src.failure is None
        t0 = time.monotonic()
        assert src.read(1.0) is None and time.monotonic() - t0 < 0.5  # no wait for a source that will not come
        time.sleep(0.2)
        assert rig.opens == 1 and src.reconnect_stats.losses == 0
    finally:
        src.close()
    assert rig.made[0].state == "closed" and src.state == "closed"


def test_a_finite_source_that_ends_before_its_first_frame_fails():
    # a video file that opens but decodes nothing, a folder of pairs all skipped: reopening it
    # gives the same nothing, and ending as if it had been played would hide it
    rig = Rig()
    rig.finite, rig.new_mode = True, "end"
    src = ReconnectingSource(rig.factory, stall_s=5.0, backoff_min_s=0.02, backoff_max_s=0.05)
    src.open()
    try:
        read_until(src, lambda f: src.ended, 2.0)
        assert src.ended and "without giving a single frame" in src.failure
        time.sleep(0.1)
        assert rig.opens == 1 and src.reconnect_stats.losses == 0
    finally:
        src.close()


def test_a_source_that_opens_but_fails_before_its_first_frame_is_reopened_with_backoff():
    # a folder whose images do not decode, a device that opens and fails at once: no busy loop
    rig = Rig()
    src = ReconnectingSource(rig.factory, stall_s=5.0, backoff_min_s=0.05, backoff_max_s=0.2)
    src.open()
    try:
        assert src.read(0.1) is not None
        rig.new_mode = "fail"
        rig.made[0].mode = "fail"
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            src.read(0.01)
        # delays 0, 0.05, 0.1, 0.2, 0.2, ...: about 7 opens in a second, not hundreds
        assert 3 <= rig.opens <= 12, rig.opens
        rig.new_mode = "ok"
        frames, _ = read_until(src, lambda f: f is not None, 2.0)
        assert frames[-1] is not None
        rig.made[-1].mode = "fail"  # lost after a frame: reopened at once again
        n = rig.opens
        read_until(src, lambda f: rig.opens > n, 1.0)
        assert rig.opens == n + 1
    finally:
        src.close()


def test_unplugged_camera_is_retried_with_backoff_and_resumes_when_plugged():
    rig = Rig()
    src = ReconnectingSource(rig.factory, stall_s=0.5, backoff_min_s=0.02, backoff_max_s=0.08)
    src.open()
    try:
        assert src.read(0.1) is not None
        rig.plugged = False
        frames, _ = read_until(src, lambda f: rig.open_attempts >= 5, 3.0)
        assert all(f is None for f in frames)
        assert not src.is_up
        attempts_while_down = rig.open_attempts - 1
        # Back-off: 0.02, 0.04, 0.08, 0.08, ... -> at least 0.14 s for the first 4 failures.
        assert src.reconnect_stats.open_failures == attempts_while_down >= 4
        t_plug = time.monotonic()
        rig.plugged = True
        frames, _ = read_until(src, lambda f: f is not None, 2.0)
        back_s = time.monotonic() - t_plug
        assert frames[-1] is not None
        assert back_s < 0.08 + 0.5, f"camera back {back_s:.2f} s after it was plugged in"
        rs = src.reconnect_stats
        assert rs.reconnects == 1 and rs.last_down_s > 0.1
    finally:
        src.close()


def test_read_while_down_returns_within_its_timeout():
    rig = Rig()
    rig.plugged = False
    src = ReconnectingSource(rig.factory, backoff_min_s=0.5, backoff_max_s=0.5)
    src.start_reconnecting("not there at start")
    try:
        t0 = time.monotonic()
        for _ in range(5):
            assert src.read(0.02) is None
        assert time.monotonic() - t0 < 0.5
        assert src.state == "reconnecting"
    finally:
        src.close()


def test_first_open_raises_for_bad_input_before_the_loop():
    rig = Rig()
    rig.plugged = False
    src = ReconnectingSource(rig.factory)
    with pytest.raises(CameraError, match="rig://cam"):
        src.open()
    with pytest.raises(CameraError, match="before open"):
        src.read(0.01)


def test_stats_add_up_over_reopened_sources_and_close_is_idempotent():
    rig = Rig()
    src = ReconnectingSource(rig.factory, stall_s=0.2, backoff_min_s=0.02, backoff_max_s=0.02)
    src.open()
    for _ in range(3):
        src.read(0.1)
    rig.made[0].mode = "end"
    read_until(src, lambda f: f is not None and len(rig.made) == 2, 2.0)
    first = rig.made[0].stats
    second = rig.made[1].stats
    st = src.stats
    assert st.delivered == first.delivered + second.delivered and st.dropped == 2
    src.close()
    src.close()
    assert src.state == "closed" and rig.made[1].state == "closed"
    with pytest.raises(CameraError, match="closed"):
        src.open()


def test_close_while_reconnecting_stops_the_helper():
    rig = Rig()
    rig.plugged = False
    src = ReconnectingSource(rig.factory, backoff_min_s=0.05, backoff_max_s=0.05)
    src.start_reconnecting()
    time.sleep(0.12)
    src.close()
    attempts = rig.open_attempts
    time.sleep(0.15)
    assert rig.open_attempts == attempts  # no more tries after close


@pytest.mark.parametrize("kw", [{"stall_s": 0}, {"backoff_min_s": 0}, {"backoff_min_s": 2.0, "backoff_max_s": 1.0}])
def test_bad_settings(kw):
    with pytest.raises(ValueError):
        ReconnectingSource(Rig().factory, **kw)


def test_a_slow_first_frame_is_not_a_stall_but_a_source_that_never_starts_is():
    """A camera starting its stream (or the simulator building its scene) may take longer than
    stall_s for its first frame; it gets first_frame_s, and only then is declared stalled."""
    rig = Rig()
    rig.factory()  # made[0] is replaced below by the source the wrapper opens
    src = ReconnectingSource(rig.factory, stall_s=0.1, first_frame_s=0.6, backoff_min_s=0.02, backoff_max_s=0.05)
    src.open()
    try:
        rig.made[-1].mode = "silent"
        frames, elapsed = read_until(src, lambda f: src.reconnect_stats.losses > 0, 0.4)
        assert src.reconnect_stats.losses == 0 and elapsed >= 0.35  # well past stall_s, still waiting
        frames, _ = read_until(src, lambda f: src.reconnect_stats.losses > 0, 2.0)
        assert dict(src.reconnect_stats.loss_kinds) == {"stalled": 1}
    finally:
        src.close()


def test_close_returns_while_the_inner_source_is_stuck_closing():
    """SIGTERM must stop within 1 s even when the camera's own close() hangs (a driver stuck in
    a read): the wrapper closes it off the caller's thread and does not wait past its bound."""
    rig = Rig()
    unblock = threading.Event()
    closing = threading.Event()
    outcome = {}

    class StuckClose(RigSource):
        def close(self) -> None:
            closing.set()
            outcome["timed_out"] = not unblock.wait(5.0)
            super().close()

    src = ReconnectingSource(lambda: StuckClose(rig), close_timeout_s=0.2)
    src.open()
    assert src.read(1.0) is not None
    t0 = time.monotonic()
    src.close()
    close_s = time.monotonic() - t0
    assert closing.wait(2.0)  # the inner close was started ...
    assert "timed_out" not in outcome and rig.closes == 0  # ... and close() did not wait for it
    assert close_s < 1.0 and src.state == "closed"
    unblock.set()
    assert wait_for(lambda: rig.closes >= 1, timeout_s=2.0) and outcome == {"timed_out": False}


def test_close_timeout_must_not_be_negative():
    with pytest.raises(ValueError, match="close_timeout_s"):
        ReconnectingSource(Rig().factory, close_timeout_s=-1)
