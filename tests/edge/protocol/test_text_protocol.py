"""Text lines: exact strings with CRC-16 checksums computed from the definition (the bitwise
CRC of wire_spec), the parser's checks, agreement with the binary format, and the LineSplitter on
split, joined and garbled streams."""

from __future__ import annotations

import math
import random

import pytest
import wire_spec

from edge.errors import ProtocolError
from edge.protocol.binary import decode_packet, encode_heartbeat, encode_targets
from edge.protocol.packets import HeartbeatPacket, TargetsPacket
from edge.protocol.text import (
    ChecksumError,
    LineSplitter,
    checksum,
    encode_heartbeat_line,
    encode_targets_line,
    parse_line,
)
from edge.types import FLAG_PREDICTED, Target


def crc_hex(content: str) -> str:
    """The checksum from its definition: CRC-16/CCITT-FALSE of the bytes between '$' and '*',
    four uppercase hex digits."""
    return format(wire_spec.crc_bitwise(content.encode("ascii")), "04X")


def line(content: str) -> bytes:
    return f"${content}*{crc_hex(content)}\r\n".encode()


def tgt(xyz, range_m, sigma_m, *, conf=0.91, cls=2, method="ground_plane", track_id=0, flags=0):
    return Target("obj", cls, conf, (0.0, 0.0, 1.0, 1.0), None, xyz, range_m, sigma_m, method,
                  track_id=track_id, flags=flags)


@pytest.mark.parametrize(
    "content,crc",
    [
        ("123456789", 0x29B1),  # the CRC's published check value
        ("", 0xFFFF),
        ("A", 0xB915),  # CRC-16/CCITT-FALSE of b"A", a published test vector
        # The examples of docs/protocol.md.
        ("EDGH,13,500,15,298,31,0", 0x83AE),
        ("EDGT,12,400,2,7,2,232,1200,-300,150,1240,30,2,0,0,0,128,,,,,,1,0", 0x5E8F),
    ],
)
def test_checksum_values(content, crc):
    assert checksum(content) == crc == wire_spec.crc_bitwise(content.encode())


def test_swapped_characters_are_rejected():
    # The XOR checksum of the docs' TARGETS line (0x18) is the same with '1240' read as '4210'; the
    # CRC-16 is not: range 4210 mm must never come out of the line that said 1240.
    good = "EDGT,12,400,2,7,2,232,1200,-300,150,1240,30,2,0,0,0,128,,,,,,1,0"
    assert parse_line(line(good)).targets[0].range_mm == 1240
    swapped = good.replace(",1240,", ",4210,")
    with pytest.raises(ChecksumError):
        parse_line(f"${swapped}*{crc_hex(good)}\r\n")
    with pytest.raises(ProtocolError, match="XXXX"):
        parse_line(f"${swapped}*18\r\n")  # the old two-digit XOR form is refused outright
    # Every swap of two different characters anywhere in the line is caught.
    for i in range(len(good)):
        for j in range(i + 1, len(good)):
            if good[i] != good[j]:
                chars = list(good)
                chars[i], chars[j] = chars[j], chars[i]
                with pytest.raises(ProtocolError):
                    parse_line(f"${''.join(chars)}*{crc_hex(good)}")


TARGET_LINES = [
    ("one ranged", [tgt((1.2, -0.3, 0.15), 1.24, 0.03, track_id=7)],
     "EDGT,12,400,1,7,2,232,1200,-300,150,1240,30,2,0"),
    ("unknown position is all empty",
     [tgt(None, 2.0, 0.1, conf=0.5, cls=0, method="known_size")],
     "EDGT,12,400,1,0,0,128,,,,,,1,0"),
    ("unknown sigma only", [tgt((1.0, 2.0, 3.0), 3.742, None, method="stereo", flags=FLAG_PREDICTED)],
     "EDGT,12,400,1,0,2,232,1000,2000,3000,3742,,4,2"),
    ("nearest first, clamped", [tgt((70.0, 0.0, 0.0), 70.0, 1.0), tgt((0.5, 0.0, 0.0), 0.5, 0.01)],
     "EDGT,12,400,2,0,2,232,500,0,0,500,10,2,0,0,2,232,32767,0,0,65534,1000,2,1"),
    ("none", [], "EDGT,12,400,0"),
]


@pytest.mark.parametrize("name,targets,content", TARGET_LINES, ids=[c[0] for c in TARGET_LINES])
def test_targets_line_exact(name, targets, content):
    assert encode_targets_line(12, 400, targets) == line(content)


def test_targets_line_wraps_and_truncates():
    targets = [tgt((float(d), 0.0, 0.0), float(d), None) for d in (5, 4, 3, 2, 1)]
    got = encode_targets_line(65536 + 3, 2**32 + 9, targets, max_targets=2)
    assert got == line("EDGT,3,9,2,0,2,232,1000,0,0,1000,,2,0,0,2,232,2000,0,0,2000,,2,0")


@pytest.mark.parametrize(
    "args,content",
    [((13, 500, 15, 29.8, 31, 0), "EDGH,13,500,15,298,31,0"),
     ((65537, 2**32, 1, None, None, 65536), "EDGH,1,0,1,0,65535,0")],
)
def test_heartbeat_line_exact(args, content):
    assert encode_heartbeat_line(*args) == line(content)


def test_lines_are_short_ascii_and_end_in_crlf():
    full = [tgt((-32.0, -32.0, -32.0), 60.0, 60.0, conf=1.0, cls=255, flags=3, track_id=65535)] * 8
    raw = encode_targets_line(65535, 2**32 - 1, full)
    assert raw.isascii() and raw.endswith(b"\r\n") and raw.count(b"\n") == 1
    assert len(raw) <= 33 + 53 * 8
    assert len(encode_heartbeat_line(65535, 2**32 - 1, 0xFFFF, 1e9, 1e9, 65535)) <= 53


def _random_targets(rng: random.Random, n: int) -> list[Target]:
    out = []
    for _ in range(n):
        known = rng.random() < 0.7
        out.append(tgt(tuple(rng.uniform(-40, 40) for _ in range(3)) if known else None,
                       rng.uniform(0.0, 70.0) if known else None,
                       rng.choice([None, rng.uniform(0, 1)]), conf=rng.random(),
                       cls=rng.randrange(256), method=rng.choice(["known_size", "fused", "none"]),
                       track_id=rng.randrange(65536), flags=rng.randrange(4)))
    return out


def test_text_and_binary_carry_the_same_records():
    rng = random.Random(4)
    for seq in range(40):
        targets = _random_targets(rng, rng.randrange(9))
        from_text = parse_line(encode_targets_line(seq, seq * 7, targets))
        from_binary = decode_packet(encode_targets(seq, seq * 7, targets)[:-1])
        assert from_text == from_binary
    hb = (5, 6, 13, 12.34, 99.6, 70000)
    assert parse_line(encode_heartbeat_line(*hb)) == decode_packet(encode_heartbeat(*hb)[:-1])


def test_parse_accepts_lowercase_hex_and_no_line_end():
    content = "EDGH,1,2,3,4,5,6"
    text = f"${content}*{crc_hex(content).lower()}"
    assert parse_line(text) == HeartbeatPacket(1, 2, 3, 4, 5, 6)
    p = parse_line(line("EDGT,1,2,1,3,4,5,,,,,,0,0").decode())
    assert isinstance(p, TargetsPacket)
    (t,) = p.targets
    assert (t.track_id, t.class_id, t.confidence_u8, t.range_m, t.xyz_robot_m) == (3, 4, 5, None, None)


def _with_bad_checksum(content: str) -> bytes:
    good = int(crc_hex(content), 16)
    return f"${content}*{good ^ 0x01:04X}\r\n".encode()


@pytest.mark.parametrize(
    "raw,match",
    [
        (b"EDGH,1,2,3,4,5,6*0000\r\n", "start with"),
        (b"$EDGH,1,2,3,4,5,6\r\n", "CRC-16"),
        (b"$EDGH,1,2,3,4,5,6*G1A2\r\n", "hex"),
        (b"$EDGH,1,2,3,4,5,6* 1A2\r\n", "hex"),
        (b"$EDGH,1,2,3,4,5,6*1_A2\r\n", "hex"),
        (b"$EDGH,1,2,3,4,5,6*13\r\n", "XXXX"),
        (line("EDGH,1,2,3,4,5"), "fields"),
        (line("EDGH,1,2,3,4,5,x"), "decimal"),
        (line("EDGH,1,2,3,4,5,"), "empty"),
        (line("EDGH,70000,2,3,4,5,6"), "outside"),
        (line("EDGH,-1,2,3,4,5,6"), "decimal"),
        (line("EDGX,1,2,3"), "unknown sentence"),
        (line("EDGT,1,2,2,0,0,0,,,,,,0,0"), "count 2"),
        (line("EDGT,1,2,1,0,0,0,1,2,,3,,0,0"), "all known or all empty"),
        (line("EDGT,1,2,1,0,0,0,,,,,5,0,0"), "sigma but no range"),
        (line("EDGT,1,2,1,0,0,0,40000,0,0,5,5,0,0"), "x_mm"),
        (line("EDGT,1,2,1,0,0,0,0,0,0,65535,5,0,0"), "range_mm"),
        (line("EDGT,1,2,1,0,256,0,,,,,,0,0"), "class_id"),
        (line("EDGT,1,2"), "at least 4"),
        ("$EDGH,1,2,3,4,5,\u00b2*0000".encode("utf-8"), "ASCII"),
    ],
)
def test_parse_rejects(raw, match):
    with pytest.raises(ProtocolError, match=match):
        parse_line(raw)


def test_parse_checksum_error_type():
    with pytest.raises(ChecksumError, match="mismatch"):
        parse_line(_with_bad_checksum("EDGH,1,2,3,4,5,6"))


def _stream(n: int):
    rng = random.Random(8)
    lines, packets = [], []
    for seq in range(n):
        raw = (encode_heartbeat_line(seq, seq, 7, 30.0, 10.0, 0) if seq % 4 == 3
               else encode_targets_line(seq, seq, _random_targets(rng, rng.randrange(3))))
        lines.append(raw)
        packets.append(parse_line(raw))
    return lines, packets


def test_splitter_joined_and_byte_by_byte():
    lines, packets = _stream(20)
    data = b"".join(lines)
    sp = LineSplitter()
    assert sp.feed(data) == packets
    sp2, got = LineSplitter(), []
    for b in data:
        got += sp2.feed(bytes([b]))
    assert got == packets and sp.errors == sp2.errors == 0


def test_splitter_skips_garbage_and_counts_bad_lines():
    lines, packets = _stream(5)
    corrupted = bytearray(lines[2])
    corrupted[8] ^= 0x04  # a digit changes: the checksum catches it
    data = b"\x00\xffboot banner\r\n" + b"xx" + lines[0] + lines[1] + bytes(corrupted) + b"$EDGT,1*" \
        + b"\r\n" + lines[3] + lines[4]
    sp = LineSplitter()
    assert sp.feed(data) == [packets[0], packets[1], packets[3], packets[4]]
    assert (sp.checksum_errors, sp.format_errors, sp.packets) == (1, 1, 4)
    assert sp.bytes_discarded > len(b"\x00\xffboot banner\r\nxx")


def test_empty_lines_are_no_garbage():
    # The sender writes "\r\n" after every opening of the link (ending any half-received line);
    # blank lines carry nothing and are counted as idle, not discarded; a stray byte is discarded
    # with the end of its line.
    lines, packets = _stream(2)
    sp = LineSplitter()
    assert sp.feed(b"\r\n" + lines[0] + b"\n \t\r\n" + lines[1]) == packets
    assert (sp.bytes_discarded, sp.errors, sp.bytes_idle) == (0, 0, len(b"\r\n\n \t\r\n"))
    assert sp.feed(b"x\r\n") == [] and sp.bytes_discarded == 3


def test_splitter_overflow():
    lines, packets = _stream(2)
    sp = LineSplitter(max_line_bytes=300)
    got = sp.feed(b"$" + b"7" * 200) + sp.feed(b"8" * 200 + b"\r\n" + lines[0])
    got += sp.feed(b"9" * 1000 + b"\n" + lines[1])
    assert got == packets and sp.overflows == 2


def test_non_finite_values_never_reach_the_line():
    raw = encode_targets_line(0, 0, [tgt((math.inf, 0.0, 0.0), 1.0, 0.1)])
    assert b"inf" not in raw.lower() and b"nan" not in raw.lower()
    (t,) = parse_line(raw).targets
    assert t.range_mm is None
