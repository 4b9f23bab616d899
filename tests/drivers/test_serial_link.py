"""SerialLink: URL checks, loop://, socket:// round trips read by the independent decoder,
reconnect after the server restarts, a pty, and the queue rules on fake ports (slow, broken,
stale) passed in through ``serial_factory``."""

from __future__ import annotations

import os
import select
import sys
import threading
import time

import pytest
import serial

from drivers.serial_link import LinkStats, SerialLink, parse_link_url
from edge.errors import LinkError
from tests.edge.protocol import wire_spec
from tests.fakes import wait_for
from tests.tcp_peer import TcpPeer


def hb(seq: int) -> bytes:
    """A HEARTBEAT packet built from the table (seq identifies it)."""
    return wire_spec.build(2, seq, seq * 10, bytes(8))


def tp(seq: int) -> bytes:
    """An empty TARGETS packet built from the table."""
    return wire_spec.build(1, seq, seq * 10, b"\x00")


def seqs(stream: bytes) -> list[int]:
    return [wire_spec.decode(f + b"\x00")["seq"] for f in wire_spec.split_frames(stream)]


# ------------------------------------------------------------------------- URLs and settings
@pytest.mark.parametrize(
    "url,scheme,target",
    [
        ("/dev/ttyACM0", "device", "/dev/ttyACM0"),
        ("COM3", "device", "COM3"),
        ("loop://", "loop", ""),
        ("socket://127.0.0.1:5760", "socket", "127.0.0.1:5760"),
        ("socket://robot.local:1", "socket", "robot.local:1"),
        ("rfc2217://10.0.0.2:7000", "rfc2217", "10.0.0.2:7000"),
        ("spy:///dev/ttyUSB0?file=/tmp/x.txt", "spy", "/dev/ttyUSB0"),
        ("hwgrep://0483:5740", "hwgrep", "0483:5740"),
    ],
)
def test_parse_link_url_accepts(url, scheme, target):
    parsed = parse_link_url(url)
    assert (parsed.url, parsed.scheme, parsed.target) == (url, scheme, target)


@pytest.mark.parametrize(
    "url,why",
    [("", "empty"), ("ttyACM0", "no scheme"), ("socket://127.0.0.1", "HOST:PORT"),
     ("socket://:5760", "HOST:PORT"), ("socket://h:0", "1..65535"), ("socket://h:99999", "port"),
     ("socket://h:abc", "port"), ("serial://dev", "unknown scheme 'serial'"),
     ("spy://", "wraps a device"), ("spy://loop://", "wraps a device"), ("hwgrep://", "argument")],
)
def test_parse_link_url_rejects_naming_the_url(url, why):
    with pytest.raises(LinkError, match=why) as info:
        parse_link_url(url)
    assert repr(url) in str(info.value)


def test_a_device_path_that_can_never_be_a_serial_port_is_rejected(tmp_path):
    # a regular file, a folder and /dev/null exist but opening them as a port fails for ever
    f = tmp_path / "ttyUSB0"
    f.write_text("")
    for path, why in ((str(f), "a regular file"), (str(tmp_path), "a folder")):
        with pytest.raises(LinkError, match=why) as info:
            parse_link_url(path)
        assert repr(path) in str(info.value)
        with pytest.raises(LinkError, match=why):
            parse_link_url(f"spy://{path}")
    if sys.platform.startswith("linux"):
        with pytest.raises(LinkError, match="memory device"):
            parse_link_url("/dev/null")
    # a pseudo-terminal is a character device that works as a port; a node not there yet passes
    master, slave = os.openpty()
    try:
        assert parse_link_url(os.ttyname(slave)).scheme == "device"
    finally:
        os.close(master)
        os.close(slave)
    assert parse_link_url(str(tmp_path / "ttyACM9")).scheme == "device"


@pytest.mark.parametrize(
    "kw,why",
    [({"baudrate": 0}, "baudrate"), ({"queue_packets": 0}, "queue_packets"),
     ({"reconnect_min_s": 1.0, "reconnect_max_s": 0.5}, "reconnect"),
     ({"max_age_s": 0}, "max_age_s")],
)
def test_bad_settings_are_link_errors(kw, why):
    with pytest.raises(LinkError, match=why):
        SerialLink("loop://", **kw)


def test_pyserial_setting_errors_are_translated():
    def factory(url, **settings):
        raise ValueError("Not a valid baudrate: 7")

    with pytest.raises(LinkError, match="loop://.*baudrate") as info:
        SerialLink("loop://", serial_factory=factory)
    assert isinstance(info.value.__cause__, ValueError)


# ------------------------------------------------------------------------- real pyserial URLs
def test_loop_write_then_read_back():
    with SerialLink("loop://", preamble=b"\x00") as link:
        assert link.wait_connected(2.0)
        for s in range(5):
            link.send(hb(s) if s % 2 else tp(s), "heartbeat" if s % 2 else "targets")
        assert link.flush(2.0)
        got = b""
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and len(got) < 1 + sum(len(tp(s)) for s in range(5)):
            got += link.read(4096, 0.1)
        assert got.startswith(b"\x00")
        assert seqs(got) == [0, 1, 2, 3, 4]
        assert link.stats.sent == 5 and link.stats.connected


def test_socket_round_trip_to_a_test_server():
    server = TcpPeer()
    try:
        with SerialLink(f"socket://127.0.0.1:{server.port}") as link:
            assert link.wait_connected(2.0)
            for s in range(20):
                link.send(tp(s))
                time.sleep(0.002)
            assert link.flush(2.0)
            assert wait_for(lambda: len(seqs(server.received())) >= 20)
        frames = wire_spec.split_frames(server.received())
        decoded = [wire_spec.decode(f + b"\x00") for f in frames]
        assert [d["seq"] for d in decoded] == list(range(20))
        assert all(d["type"] == 1 and d["count"] == 0 for d in decoded)
    finally:
        server.stop()


def test_socket_server_restart_reconnects_quickly():
    server = TcpPeer()
    port = server.port
    stop = threading.Event()
    sent = [0]

    with SerialLink(f"socket://127.0.0.1:{port}", reconnect_min_s=0.05, reconnect_max_s=0.2,
                    preamble=b"\x00") as link:

        def pump():
            while not stop.is_set():
                link.send(hb(sent[0] & 0xFFFF), "heartbeat")
                sent[0] += 1
                time.sleep(0.01)

        pumper = threading.Thread(target=pump, daemon=True)
        pumper.start()
        try:
            assert wait_for(lambda: len(seqs(server.received())) >= 5)
            server.stop()
            assert wait_for(lambda: not link.is_connected and link.stats.write_errors >= 1)
            assert wait_for(lambda: link.stats.open_failures >= 1)  # refused while it is down
            seq_at_restart = sent[0]
            t_restart = time.monotonic()
            server = TcpPeer(port)
            assert wait_for(lambda: len(seqs(server.received())) >= 3, timeout_s=5.0)
            reconnect_s = server.first_data_t - t_restart
        finally:
            stop.set()
            pumper.join(2.0)
        stats = link.stats
    server.stop()
    got = seqs(server.received())
    assert stats.reconnects >= 1
    assert reconnect_s < 2.0, f"fresh packets arrived {reconnect_s:.2f} s after the restart"
    # Only packets queued around the restart arrive, never the backlog of the outage (the queue
    # holds 8, and stale ones are dropped): the first seq is close to the restart's.
    assert got[0] >= seq_at_restart - 8
    assert got == sorted(got)


def test_pty_link_and_master_gone():
    if not sys.platform.startswith("linux"):
        pytest.skip("pty behaviour checked on Linux only")
    master, slave = os.openpty()
    name = os.ttyname(slave)
    os.close(slave)
    link = SerialLink(f"spy://{name}?file={os.devnull}", reconnect_min_s=0.05, reconnect_max_s=0.1)
    try:
        assert link.wait_connected(2.0)
        for s in range(3):
            link.send(tp(s))
        assert link.flush(2.0)
        got = b""
        deadline = time.monotonic() + 2.0
        while len(seqs(got)) < 3 and time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.1)
            if ready:
                got += os.read(master, 4096)
        assert seqs(got) == [0, 1, 2]
        os.close(master)
        master = -1

        def lost() -> bool:
            link.send(tp(9))  # keeps working while the port is gone
            s = link.stats
            return s.write_errors >= 1 and s.open_failures >= 1 and not s.connected

        assert wait_for(lost, step_s=0.02)
    finally:
        if master >= 0:
            os.close(master)
        link.close()


# ------------------------------------------------------------------------- fake ports
class FakePorts:
    """A serial_factory whose ports record writes and can be made slow, broken or unopenable."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.gate.set()
        self.in_write = threading.Event()
        self.open_plan: list[bool] = []  # False = the next open fails
        self.write_plan: list[BaseException] = []  # raised by the next writes
        self.ports: list[FakePort] = []
        self.lock = threading.Lock()

    def __call__(self, url, **settings):
        port = FakePort(self, settings)
        self.ports.append(port)
        return port

    def written(self) -> list[bytes]:
        with self.lock:
            return [w for p in self.ports for w in p.writes]


class FakePort:
    def __init__(self, owner: FakePorts, settings: dict) -> None:
        self.owner = owner
        self.settings = settings
        self.writes: list[bytes] = []
        self.is_open = False
        self.resets = 0

    def open(self) -> None:
        if self.owner.open_plan and not self.owner.open_plan.pop(0):
            raise serial.SerialException("could not open port: no such device")
        self.is_open = True

    def write(self, data: bytes) -> int:
        self.owner.in_write.set()
        self.owner.gate.wait(5.0)
        if self.owner.write_plan:
            raise self.owner.write_plan.pop(0)
        with self.owner.lock:
            self.writes.append(bytes(data))
        return len(data)

    def read(self, n: int) -> bytes:
        time.sleep(0.01)
        return b""

    def reset_input_buffer(self) -> None:
        self.resets += 1

    def close(self) -> None:
        self.is_open = False


def _blocked_link(fake: FakePorts, **kw) -> SerialLink:
    """A link whose writer sits inside write() of packet T0 until fake.gate is set."""
    fake.gate.clear()
    link = SerialLink("/dev/ttyFAKE0", serial_factory=fake, **kw)
    link.send(tp(0))
    assert fake.in_write.wait(2.0)
    return link


def _send_all(link: SerialLink, items) -> None:
    """Send from another thread: if send() ever blocked, the join below would time out."""
    th = threading.Thread(target=lambda: [link.send(p, k) for p, k in items])
    th.start()
    th.join(2.0)
    assert not th.is_alive(), "send() blocked"


def test_slow_link_drops_oldest_targets_and_keeps_heartbeats():
    fake = FakePorts()
    link = _blocked_link(fake, queue_packets=4, max_age_s=30.0)
    try:
        # T1 H1 T2 T3 T4 T5 H2 T6 T7 T8 T9 T10, while the writer is stuck in write(T0).
        order = [("t", 1), ("h", 101), ("t", 2), ("t", 3), ("t", 4), ("t", 5), ("h", 102),
                 ("t", 6), ("t", 7), ("t", 8), ("t", 9), ("t", 10)]
        _send_all(link, [(tp(s), "targets") if k == "t" else (hb(s), "heartbeat") for k, s in order])
        s = link.stats
        assert s.queued == 4 and s.dropped_full == len(order) - 4 and s.sent == 0
        fake.gate.set()
        assert link.flush(2.0)
        assert seqs(b"".join(fake.written())) == [0, 101, 102, 9, 10]
        assert link.stats.sent == 5
    finally:
        fake.gate.set()
        link.close()


def test_queue_of_heartbeats_drops_the_oldest_heartbeat():
    fake = FakePorts()
    link = _blocked_link(fake, queue_packets=2, max_age_s=30.0)
    try:
        _send_all(link, [(hb(s), "heartbeat") for s in (1, 2, 3)])
        assert link.stats.dropped_full == 1
        fake.gate.set()
        assert link.flush(2.0)
        assert seqs(b"".join(fake.written())) == [0, 2, 3]
    finally:
        fake.gate.set()
        link.close()


def test_stale_packets_are_dropped_at_write_time():
    fake = FakePorts()
    link = _blocked_link(fake, queue_packets=8, max_age_s=0.05)
    try:
        _send_all(link, [(tp(1), "targets"), (hb(2), "heartbeat")])
        time.sleep(0.2)  # both now wait four times longer than max_age_s
        fake.gate.set()
        assert link.flush(2.0)
        link.send(tp(3))
        assert link.flush(2.0)
        assert seqs(b"".join(fake.written())) == [0, 3]
        assert link.stats.dropped_stale == 2
    finally:
        fake.gate.set()
        link.close()


def test_lost_port_is_reopened_with_backoff_and_preamble():
    fake = FakePorts()
    with SerialLink("/dev/ttyFAKE0", serial_factory=fake, preamble=b"\x00",
                    reconnect_min_s=0.01, reconnect_max_s=0.04) as link:
        assert link.wait_connected(2.0)
        link.send(tp(1))
        assert link.flush(2.0)
        fake.open_plan = [False, False, False]
        fake.write_plan = [serial.SerialException("write failed: [Errno 5] Input/output error")]
        link.send(tp(2))  # this write fails: the port is lost
        assert wait_for(lambda: link.stats.write_errors == 1)

        def back() -> bool:
            link.send(tp(3))
            return bool(fake.ports[-1].writes[1:])

        assert wait_for(back)
        s = link.stats
        assert (s.write_errors, s.open_failures, s.reconnects) == (1, 3, 1)
        assert s.connected and link.is_connected
        # Ports: the first, three that failed to open, the one that works now.
        assert len(fake.ports) == 5
        assert fake.ports[0].writes[:2] == [b"\x00", tp(1)] and not fake.ports[0].is_open
        assert fake.ports[-1].writes[0] == b"\x00" and fake.ports[-1].writes[1] == tp(3)
        assert fake.ports[0].settings == {"baudrate": 115200, "timeout": 0.05, "write_timeout": 0.5}


def test_missing_port_at_start_is_retried():
    fake = FakePorts()
    fake.open_plan = [False, False]
    with SerialLink("/dev/ttyFAKE0", serial_factory=fake, reconnect_min_s=0.01) as link:
        link.send(tp(1))  # queued while nothing is open
        assert link.wait_connected(2.0)
        assert link.flush(2.0)
        assert fake.written() == [tp(1)]
        assert link.stats.open_failures == 2 and link.stats.reconnects == 0


@pytest.mark.parametrize(
    "error,reopened",
    [(serial.SerialTimeoutException("Write timeout"), False),
     (OSError(5, "Input/output error"), True),
     (RuntimeError("driver bug"), True)],
)
def test_write_failures(error, reopened):
    fake = FakePorts()
    fake.write_plan = [error]
    with SerialLink("/dev/ttyFAKE0", serial_factory=fake, reconnect_min_s=0.01) as link:
        link.send(tp(1))
        assert wait_for(lambda: fake.write_plan == [])
        link.send(tp(2))
        assert wait_for(lambda: tp(2) in fake.written())
        s = link.stats
        assert (len(fake.ports) == 2) is reopened
        if reopened:
            assert (s.write_errors, s.write_timeouts, s.reconnects) == (1, 0, 1)
        else:
            assert (s.write_errors, s.write_timeouts, s.reconnects) == (0, 1, 0)


def test_discard_input_resets_after_writes():
    fake = FakePorts()
    with SerialLink("/dev/ttyFAKE0", serial_factory=fake, discard_input=True) as link:
        link.send(tp(1))
        link.send(tp(2))
        assert link.flush(2.0)
        assert fake.ports[0].resets == 2


def test_close_drains_is_idempotent_and_rejects_later_sends():
    fake = FakePorts()
    link = SerialLink("/dev/ttyFAKE0", serial_factory=fake)
    for s in range(3):
        link.send(tp(s))
    link.close()
    assert fake.written() == [tp(0), tp(1), tp(2)]
    assert not fake.ports[0].is_open and not link.is_connected
    link.close()
    with pytest.raises(LinkError, match="closed"):
        link.send(tp(4))
    with pytest.raises(ValueError, match="kind"):
        SerialLink("/dev/ttyFAKE0", serial_factory=FakePorts()).send(b"x", "video")


def test_close_while_the_port_is_down_returns():
    fake = FakePorts()
    fake.open_plan = [False] * 1000
    link = SerialLink("/dev/ttyFAKE0", serial_factory=fake, reconnect_min_s=0.5, reconnect_max_s=2.0)
    link.send(tp(1))
    link.close()
    assert not link._thread.is_alive()
    assert isinstance(link.stats, LinkStats) and link.stats.sent == 0


def test_reopen_backs_off_even_while_the_loop_keeps_sending():
    """send() wakes the writer thread; that must not turn the back-off into a retry per packet."""
    import serial as _serial

    class NeverOpens:
        def __init__(self):
            self.is_open = False

        def open(self):
            raise _serial.SerialException("no such port")

        def close(self):
            pass

    attempts = []

    def factory(url, **settings):
        attempts.append(time.monotonic())
        return NeverOpens()

    link = SerialLink("/dev/ttyNOPE", serial_factory=factory, reconnect_min_s=0.1, reconnect_max_s=0.4)
    try:
        t_end = time.monotonic() + 1.2
        while time.monotonic() < t_end:  # a 100 Hz loop sending all the time
            link.send(b"\x01\x00", "targets")
            time.sleep(0.01)
    finally:
        link.close()
    # Back-off 0.1, 0.2, 0.4, 0.4 ... s: at most about 5 tries in 1.2 s, never one per send.
    assert 2 <= len(attempts) <= 6, attempts


class PartialWritePort(FakePort):
    """Writes the first ``keep`` bytes of the packet with seq ``cut_seq``, then times out, the way
    pyserial's posix write() does when the far end stops reading mid-packet."""

    def __init__(self, owner: FakePorts, settings: dict, cut_seq: int, keep: int) -> None:
        super().__init__(owner, settings)
        self.cut_seq, self.keep = cut_seq, keep

    def write(self, data: bytes) -> int:
        frames = wire_spec.split_frames(data)
        if len(frames) == 1 and wire_spec.decode(frames[0] + b"\x00")["seq"] == self.cut_seq:
            self.cut_seq = -1
            with self.owner.lock:
                self.writes.append(bytes(data[: self.keep]))
            raise serial.SerialTimeoutException("Write timeout")
        return super().write(data)


@pytest.mark.parametrize("keep", [1, 6, 11])  # of 13 bytes: never the whole frame
def test_write_timeout_mid_packet_does_not_corrupt_the_next(keep):
    from edge.protocol.binary import Packetizer

    fake = FakePorts()
    factory = lambda url, **settings: fake.ports.append(  # noqa: E731
        PartialWritePort(fake, settings, cut_seq=2, keep=keep)) or fake.ports[-1]
    with SerialLink("/dev/ttyFAKE0", serial_factory=factory, preamble=b"\x00") as link:
        for s in range(1, 6):
            link.send(tp(s))
            assert link.flush(2.0)
        stream = b"".join(fake.written())
        rx = Packetizer()
        got = [p.seq for p in rx.feed(stream)]
        s = link.stats
    assert got == [1, 3, 4, 5]
    assert rx.errors == 1  # the fragment of packet 2, alone
    assert (s.sent, s.write_timeouts, s.resyncs, s.write_errors) == (4, 1, 1, 0)
    assert s.sent + s.write_timeouts == 5  # every packet handed to send() is accounted for


def test_short_write_counts_as_a_timeout_and_resyncs():
    class ShortPort(FakePort):
        def write(self, data: bytes) -> int:
            n = super().write(data)
            return n - 1 if data == tp(2) else n

    fake = FakePorts()
    factory = lambda url, **settings: fake.ports.append(ShortPort(fake, settings)) or fake.ports[-1]  # noqa: E731
    with SerialLink("/dev/ttyFAKE0", serial_factory=factory, preamble=b"\x00") as link:
        for s in (1, 2, 3):
            link.send(tp(s))
            assert link.flush(2.0)
        assert fake.written() == [b"\x00", tp(1), tp(2), b"\x00", tp(3)]
        assert (link.stats.sent, link.stats.write_timeouts, link.stats.resyncs) == (2, 1, 1)
