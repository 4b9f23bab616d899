"""`edge monitor`: the printed lines, error counting and exit codes; over a fake link and over a
real socket:// link to a test server."""

from __future__ import annotations

import io
import socket
import threading
import time

import pytest

from edge.errors import ConfigError, LinkError
from edge.monitor import format_packet, monitor
from edge.protocol.binary import encode_heartbeat, encode_targets
from edge.protocol.packets import HeartbeatPacket, TargetsPacket, WireTarget
from edge.protocol.text import encode_heartbeat_line, encode_targets_line
from edge.types import Target

NAMES = ("tomato", "leaf", "box")


def _targets():
    return [
        Target("box", 2, 0.91, (0, 0, 1, 1), None, (1.2, -0.3, 0.15), 1.24, 0.03, "ground_plane",
               track_id=0),
        Target("tomato", 0, 0.5, (0, 0, 1, 1), method="known_size", track_id=3, flags=2),
    ]


def test_format_targets_line():
    packet = TargetsPacket(12, 400, (
        WireTarget(0, 2, 232, 1200, -300, 150, 1240, 30, 2, 0),
        WireTarget(3, 0, 128, 0, 0, 0, None, None, 1, 2),
        WireTarget(5, 9, 255, 32767, 0, 0, 65534, None, 7, 1),
    ))
    assert format_packet(packet, NAMES) == (
        "TARGETS seq=12 t=400ms n=3"
        " | #0 box conf=0.91 xyz=(1200,-300,150)mm range=1.240m±0.030 ground_plane"
        " | #3 tomato conf=0.50 xyz=? range=? known_size predicted"
        " | #5 class9 conf=1.00 xyz=(32767,0,0)mm range=65.534m fused CLAMPED"
    )
    assert format_packet(TargetsPacket(1, 2, ())) == "TARGETS seq=1 t=2ms n=0"


@pytest.mark.parametrize(
    "packet,expected",
    [
        (HeartbeatPacket(13, 500, 7, 298, 31, 0),
         "HEARTBEAT seq=13 t=500ms status=camera,detector,link fps=29.8 latency=31ms dropped=0"),
        (HeartbeatPacket(1, 2, 0, 0, 0xFFFF, 9),
         "HEARTBEAT seq=1 t=2ms status=none fps=0.0 latency=? dropped=9"),
        (HeartbeatPacket(1, 2, 0x0018, 5, 1, 0),
         "HEARTBEAT seq=1 t=2ms status=calibrated+0x0010 fps=0.5 latency=1ms dropped=0"),
    ],
)
def test_format_heartbeat_line(packet, expected):
    assert format_packet(packet) == expected


class FakeLink:
    """Hands out prepared chunks, then nothing."""

    def __init__(self, chunks):
        self.chunks = list(chunks)
        self.closed = False

    def read(self, n, timeout_s):
        if self.chunks:
            return self.chunks.pop(0)
        time.sleep(min(timeout_s, 0.01))
        return b""

    def close(self):
        self.closed = True


def _run(chunks, **kw):
    links = []

    def factory(url, baudrate):
        links.append(FakeLink(chunks))
        return links[-1]

    out = io.StringIO()
    rc = monitor("loop://", out, link_factory=factory, class_names=NAMES, **kw)
    assert links[0].closed
    return rc, out.getvalue().splitlines()


def test_monitor_binary_prints_one_line_per_packet():
    stream = encode_targets(12, 400, _targets()) + encode_heartbeat(13, 500, 7, 29.8, 31, 0)
    rc, lines = _run([stream[:5], stream[5:30], stream[30:]], max_packets=2)
    assert rc == 0
    assert lines[0].startswith("TARGETS seq=12 t=400ms n=2 | #0 box conf=0.91 xyz=(1200,-300,150)mm")
    assert lines[1] == "HEARTBEAT seq=13 t=500ms status=camera,detector,link fps=29.8 latency=31ms dropped=0"
    assert lines[2] == (f"# 2 packets, 0 bad (cobs=0 crc=0 format=0 overflow=0); {len(stream)} bytes arrived: "
                        f"{len(stream)} decoded, 0 discarded")


def test_monitor_counts_bad_frames_and_returns_1():
    good = encode_heartbeat(1, 2, 1, 10.0, 5, 0)
    bad = bytearray(encode_heartbeat(2, 3, 1, 10.0, 5, 0))
    bad[2] ^= 0x40  # the type byte (data of the first COBS block)
    rc, lines = _run([good + bytes(bad) + b"junk\x00" + good], timeout_s=0.3)
    assert rc == 1
    assert len([x for x in lines if x.startswith("HEARTBEAT")]) == 2
    assert lines[-1].startswith("# 2 packets, 2 bad (cobs=")
    assert "crc=1" in lines[-1]


def test_monitor_text_protocol():
    stream = encode_targets_line(12, 400, _targets()) + b"garbage\r\n$garbage\r\n" + encode_heartbeat_line(
        13, 500, 15, 29.8, 31, 0)
    rc, lines = _run([stream], protocol="text", timeout_s=0.3)
    assert rc == 1  # the garbage line counts as bad
    assert lines[0].startswith("TARGETS seq=12 t=400ms n=2 | #0 box")
    assert lines[1].startswith("HEARTBEAT seq=13 t=500ms status=camera,detector,link,calibrated")
    assert lines[-1].startswith("# 2 packets, 1 bad (checksum=0 format=1 overflow=0)")


def test_monitor_text_refuses_swapped_characters_and_xor_checksums():
    good = encode_targets_line(12, 400, _targets())
    assert b",1240," in good
    swapped = good.replace(b",1240,", b",4210,")  # CRC-16 of the line as sent, content swapped
    xor_line = b"$EDGT,12,400,2,7,2,232,1200,-300,150,4210,30,2,0,0,0,128,,,,,,1,0*18\r\n"
    rc, lines = _run([swapped + xor_line + good], protocol="text", timeout_s=0.3)
    assert rc == 1
    assert [x for x in lines if x.startswith("TARGETS")] == [lines[0]] and "range=1.240m" in lines[0]
    assert lines[-1].startswith("# 1 packets, 2 bad (checksum=1 format=1 overflow=0)")


@pytest.mark.parametrize("version", [1, 2])
def test_monitor_binary_reads_both_versions(version):
    stream = encode_heartbeat(13, 500, 7, 29.8, 31, 0, version=version)
    rc, lines = _run([stream], max_packets=1)
    assert rc == 0 and lines[0].startswith("HEARTBEAT seq=13 t=500ms")


def test_monitor_nothing_arrived_is_1():
    rc, lines = _run([], timeout_s=0.1)
    assert rc == 1 and lines == ["# 0 packets, 0 bad (cobs=0 crc=0 format=0 overflow=0); 0 bytes arrived: 0 decoded, 0 discarded"]


@pytest.mark.parametrize("kw,err", [({"protocol": "json"}, ConfigError), ({"max_packets": 0}, ConfigError)])
def test_monitor_bad_arguments(kw, err):
    with pytest.raises(err):
        monitor("loop://", io.StringIO(), **kw)


def test_monitor_bad_url():
    with pytest.raises(LinkError, match="'bogus://x'"):
        monitor("bogus://x", io.StringIO(), timeout_s=0.1)


def test_monitor_over_socket_url():
    stream = b"".join(encode_heartbeat(i, i * 500, 7, 30.0, 20, 0) for i in range(3))
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]

    def serve():
        conn, _ = srv.accept()
        with conn:
            # pyserial's socket:// open() discards what is already waiting: send a bit later.
            time.sleep(0.3)
            conn.sendall(stream)
            time.sleep(0.2)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    out = io.StringIO()
    try:
        rc = monitor(f"socket://127.0.0.1:{port}", out, max_packets=3, timeout_s=5.0)
    finally:
        th.join(2.0)
        srv.close()
    lines = out.getvalue().splitlines()
    assert rc == 0, lines
    assert [x.split()[1] for x in lines[:3]] == ["seq=0", "seq=1", "seq=2"]
