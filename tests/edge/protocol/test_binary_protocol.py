"""Binary wire formats v1 and v2: the encoder's bytes read by an independent decoder (wire_spec,
written from the tables), the product decoder fed packets built from the tables, and the
Packetizer on split, joined and garbled streams."""

from __future__ import annotations

import math
import random
import struct

import pytest
import wire_spec

from edge.errors import ProtocolError
from edge.protocol.binary import (
    CrcError,
    Packetizer,
    decode_packet,
    encode_heartbeat,
    encode_targets,
)
from edge.protocol.cobs import CobsError
from edge.protocol.packets import (
    STATUS_CAMERA_OK,
    STATUS_DETECTOR_OK,
    STATUS_LINK_OK,
    STATUS_RANGING_CALIBRATED,
    HeartbeatPacket,
    TargetsPacket,
)
from edge.types import FLAG_CLAMPED, FLAG_PREDICTED, Target

U = 0xFFFF  # unknown on the wire


def tgt(xyz=(1.0, 0.0, 0.0), range_m=1.0, sigma_m=0.01, *, conf=0.9, cls=0, method="known_size",
        track_id=0, flags=0, name="obj") -> Target:
    return Target(class_name=name, class_id=cls, confidence=conf, box_xyxy=(0.0, 0.0, 1.0, 1.0),
                  xyz_cam_m=None, xyz_robot_m=xyz, range_m=range_m, sigma_m=sigma_m,
                  method=method, track_id=track_id, flags=flags)


def records_of(packet: bytes, version: int = 2) -> list[tuple]:
    d = wire_spec.decode(packet)
    assert d["version"] == version and d["type"] == 1
    head, crc = {1: (8, 2), 2: (10, 4)}[version]
    assert d["body_len"] == head + 1 + 16 * d["count"] + crc
    return [tuple(r[k] for k in wire_spec.RECORD_KEYS) for r in d["records"]]


# (target, expected record: track, class, conf, x, y, z, range, sigma, method, flags)
RECORD_CASES = [
    ("ground_plane box", tgt((1.2, -0.3, 0.15), 1.24, 0.03, conf=0.91, cls=2, method="ground_plane",
                             track_id=7), (7, 2, 232, 1200, -300, 150, 1240, 30, 2, 0)),
    ("rounds to mm", tgt((0.0004, -0.0006, 2.0006), 2.0004, 0.0015),
     (0, 0, 230, 0, -1, 2001, 2000, 2, 1, 0)),
    ("predicted flag kept", tgt((3.0, 1.0, 0.5), 3.2, 0.2, method="fused", flags=FLAG_PREDICTED),
     (0, 0, 230, 3000, 1000, 500, 3200, 200, 7, 2)),
    ("x over int16", tgt((40.0, 0.0, 0.0), 40.0, 0.5), (0, 0, 230, 32767, 0, 0, 40000, 500, 1, 1)),
    ("y under int16", tgt((1.0, -33.0, 0.0), 33.0, 0.5),
     (0, 0, 230, 1000, -32768, 0, 33000, 500, 1, 1)),
    ("at int16 edges, no clamp", tgt((32.767, -32.768, 0.0), 46.3, None),
     (0, 0, 230, 32767, -32768, 0, 46300, U, 1, 0)),
    ("range over 65.534 m", tgt((30.0, 0.0, 0.0), 70.0, 1.0),
     (0, 0, 230, 30000, 0, 0, 65534, 1000, 1, 1)),
    ("range at 65.534 m, no clamp", tgt((30.0, 0.0, 0.0), 65.534, 1.0),
     (0, 0, 230, 30000, 0, 0, 65534, 1000, 1, 0)),
    ("clamp keeps predicted", tgt((50.0, 0.0, 0.0), 50.0, 1.0, flags=FLAG_PREDICTED),
     (0, 0, 230, 32767, 0, 0, 50000, 1000, 1, 3)),
    ("sigma saturates, no flag", tgt((1.0, 0.0, 0.0), 1.0, 80.0),
     (0, 0, 230, 1000, 0, 0, 1000, 65534, 1, 0)),
    ("unknown sigma", tgt((1.0, 0.0, 0.0), 1.0, None), (0, 0, 230, 1000, 0, 0, 1000, U, 1, 0)),
    ("unknown xyz, known range", tgt(None, 2.0, 0.1), (0, 0, 230, 0, 0, 0, U, U, 1, 0)),
    ("known xyz, unknown range", tgt((2.0, 0.0, 0.0), None, 0.1), (0, 0, 230, 0, 0, 0, U, U, 1, 0)),
    ("NaN in xyz", tgt((2.0, math.nan, 0.0), 2.0, 0.1), (0, 0, 230, 0, 0, 0, U, U, 1, 0)),
    ("NaN range", tgt((2.0, 0.0, 0.0), math.nan, 0.1), (0, 0, 230, 0, 0, 0, U, U, 1, 0)),
    ("no method", tgt(None, None, None, method="none"), (0, 0, 230, 0, 0, 0, U, U, 0, 0)),
    ("track id wraps past 65535", tgt(track_id=70000), (4465, 0, 230, 1000, 0, 0, 1000, 10, 1, 0)),
    ("track id 65535 kept", tgt(track_id=65535), (65535, 0, 230, 1000, 0, 0, 1000, 10, 1, 0)),
    ("track id 65536 -> 1, not 0", tgt(track_id=65536), (1, 0, 230, 1000, 0, 0, 1000, 10, 1, 0)),
    ("class 255", tgt(cls=255), (0, 255, 230, 1000, 0, 0, 1000, 10, 1, 0)),
]


@pytest.mark.parametrize("name,target,expected", RECORD_CASES, ids=[c[0] for c in RECORD_CASES])
def test_record_fields(name, target, expected):
    (record,) = records_of(encode_targets(5, 1000, [target]))
    assert record == expected
    (record,) = records_of(encode_targets(5, 1000, [target], version=1), version=1)
    assert record == expected


@pytest.mark.parametrize(
    "conf,expected",
    [(0.0, 0), (1.0, 255), (0.91, 232), (0.5, 128), (0.1, 26), (1.2, 255), (-0.1, 0)],
)
def test_confidence_byte(conf, expected):
    (record,) = records_of(encode_targets(0, 0, [tgt(conf=conf)]))
    assert record[2] == expected


@pytest.mark.parametrize("method,code", sorted(wire_spec.METHODS.items()))
def test_method_codes_follow_the_table(method, code):
    (record,) = records_of(encode_targets(0, 0, [tgt(method=method)]))
    assert record[8] == code


@pytest.mark.parametrize(
    "seq,t_ms,seq_wire,t_wire",
    [(0, 0, 0, 0), (65535, 4294967295, 65535, 4294967295), (65536, 4294967296, 0, 0),
     (70000, 2**32 + 1234, 70000 - 65536, 1234), (131073, 3 * 2**32 + 7, 1, 7)],
)
def test_seq_and_t_ms_wrap(seq, t_ms, seq_wire, t_wire):
    for packet in (encode_targets(seq, t_ms, []), encode_targets(seq, t_ms, [], version=1),
                   encode_heartbeat(seq, t_ms, 0, 30.0, 10.0, 0),
                   encode_heartbeat(seq, t_ms, 0, 30.0, 10.0, 0, version=1)):
        d = wire_spec.decode(packet)
        assert (d["seq"], d["t_ms"]) == (seq_wire, t_wire)


def test_empty_targets_packet():
    packet = encode_targets(3, 99, [])
    d = wire_spec.decode(packet)
    assert (d["version"], d["type"], d["count"], d["records"], d["body_len"]) == (2, 1, 0, [], 15)
    assert packet.count(0) == 1 and packet.endswith(b"\x00")
    d = wire_spec.decode(encode_targets(3, 99, [], version=1))
    assert (d["version"], d["type"], d["count"], d["records"], d["body_len"]) == (1, 1, 0, [], 11)


@pytest.mark.parametrize("version", [0, 3, "2", None])
def test_unknown_version_is_refused_by_the_encoders(version):
    with pytest.raises(ValueError, match="version"):
        encode_targets(0, 0, [], version=version)
    with pytest.raises(ValueError, match="version"):
        encode_heartbeat(0, 0, 0, 1.0, 1.0, 0, version=version)


ORDER_RANGES = [3.0, None, 1.0, 2.0, None, 1.0, 0.5]


@pytest.mark.parametrize(
    "max_targets,expected_order",
    [(8, [6, 2, 5, 3, 0, 1, 4]), (3, [6, 2, 5]), (6, [6, 2, 5, 3, 0, 1]), (1, [6]), (0, [])],
)
def test_nearest_first_unknown_last_at_most_max(max_targets, expected_order):
    # track_id carries the input index so the order can be read back.
    targets = [tgt((r or 1.0, 0.0, 0.0) if r is not None else None, r, 0.01, track_id=i + 1)
               for i, r in enumerate(ORDER_RANGES)]
    records = records_of(encode_targets(0, 0, targets, max_targets=max_targets))
    assert [r[0] - 1 for r in records] == expected_order


def test_default_max_targets_is_8():
    targets = [tgt((float(i + 1), 0.0, 0.0), float(i + 1), 0.01) for i in reversed(range(12))]
    records = records_of(encode_targets(0, 0, targets))
    assert [r[6] for r in records] == [1000 * (i + 1) for i in range(8)]


@pytest.mark.parametrize(
    "target,match",
    [(tgt(conf=math.nan), "confidence is NaN"), (tgt(range_m=-1.0), "negative"),
     (tgt(sigma_m=-0.1), "negative"), (tgt(cls=256), "class_id"), (tgt(method="sonar"), "method"),
     (tgt(track_id=-1), "track_id"), (tgt(flags=256), "flags")],
)
def test_values_no_rule_can_carry_are_errors(target, match):
    with pytest.raises(ValueError, match=match):
        encode_targets(0, 0, [tgt(), target])


def test_encoder_does_not_touch_the_input_list():
    targets = [tgt((5.0, 0, 0), 5.0), tgt((1.0, 0, 0), 1.0)]
    before = list(targets)
    encode_targets(0, 0, targets)
    assert targets == before


@pytest.mark.parametrize(
    "status,fps,latency,dropped,expected",
    [
        (STATUS_CAMERA_OK | STATUS_DETECTOR_OK | STATUS_LINK_OK, 29.8, 31.0, 0, (7, 298, 31, 0)),
        (STATUS_RANGING_CALIBRATED, 0.04, 0.4, 65537, (8, 0, 0, 1)),
        (15, 7000.0, 1e6, 65535, (15, 65535, 65535, 65535)),
        (0, None, None, 3, (0, 0, 65535, 3)),
        (0, math.nan, math.nan, 0, (0, 0, 65535, 0)),
        (0, -5.0, -1.0, 0, (0, 0, 0, 0)),
    ],
)
def test_heartbeat_fields(status, fps, latency, dropped, expected):
    d = wire_spec.decode(encode_heartbeat(9, 1234, status, fps, latency, dropped))
    assert (d["version"], d["type"], d["body_len"]) == (2, 2, 22)
    assert (d["status"], d["fps_x10"], d["latency_ms"], d["dropped"]) == expected
    d = wire_spec.decode(encode_heartbeat(9, 1234, status, fps, latency, dropped, version=1))
    assert (d["version"], d["type"], d["body_len"]) == (1, 2, 18)
    assert (d["status"], d["fps_x10"], d["latency_ms"], d["dropped"]) == expected


def test_status_bits_follow_the_table():
    assert (STATUS_CAMERA_OK, STATUS_DETECTOR_OK, STATUS_LINK_OK, STATUS_RANGING_CALIBRATED) == (
        1, 2, 4, 8)
    with pytest.raises(ValueError, match="status"):
        encode_heartbeat(0, 0, 0x10000, 1.0, 1.0, 0)


# The worked examples of docs/protocol.md, checked field by field with the independent decoder.
DOC_HEARTBEAT = {
    1: bytes.fromhex("04 01 02 0d 03 f4 01 01 02 0f 04 2a 01 1f 01 01 03 04 16 00"),
    2: bytes.fromhex("04 02 02 0d 03 f4 01 01 02 16 02 0f 04 2a 01 1f 01 01 05 70 d3 ec 14 00"),
}
DOC_TARGETS = {
    1: bytes.fromhex(
        "04 01 01 0c 03 90 01 01 03 02 07 08 02 e8 b0 04 d4 fe 96 04 d8 04 1e 02 02 01 01 01 02 80"
        "01 01 01 01 01 06 ff ff ff ff 01 03 53 1c 00"),
    2: bytes.fromhex(
        "04 02 01 0c 03 90 01 01 02 2f 03 02 07 08 02 e8 b0 04 d4 fe 96 04 d8 04 1e 02 02 01 01 01"
        "02 80 01 01 01 01 01 06 ff ff ff ff 01 05 e1 c3 01 26 00"),
}


@pytest.mark.parametrize("version", [1, 2])
def test_docs_worked_examples(version):
    d = wire_spec.decode(DOC_HEARTBEAT[version])
    assert (d["version"], d["seq"], d["t_ms"], d["status"], d["fps_x10"], d["latency_ms"], d["dropped"]) == (
        version, 13, 500, 15, 298, 31, 0)
    assert encode_heartbeat(13, 500, 15, 29.8, 31, 0, version=version) == DOC_HEARTBEAT[version]
    assert records_of(DOC_TARGETS[version], version) == [(7, 2, 232, 1200, -300, 150, 1240, 30, 2, 0),
                                                         (0, 0, 128, 0, 0, 0, U, U, 1, 0)]
    targets = [tgt(None, None, None, conf=0.5, cls=0, method="known_size"),
               tgt((1.2, -0.3, 0.15), 1.24, 0.03, conf=0.91, cls=2, method="ground_plane",
                   track_id=7)]
    assert encode_targets(12, 400, targets, version=version) == DOC_TARGETS[version]


def test_crc_check_values():
    from edge.protocol.crc import crc16_ccitt_false, crc32c

    assert crc32c(b"123456789") == 0xE3069283 == wire_spec.crc32c_bitwise(b"123456789")
    assert crc32c(b"") == 0 and crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720 B.4: 32 bytes of zeros
    assert crc32c(bytes(range(32))) == 0x46DD794E  # RFC 3720 B.4: 32 bytes ascending
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    rng = random.Random(4)
    for n in range(0, 300, 7):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert crc32c(data) == wire_spec.crc32c_bitwise(data)


# ---------------------------------------------------------------- the product decoder
def test_decode_packet_reads_table_built_packets():
    payload = wire_spec.targets_payload([(7, 2, 232, 1200, -300, 150, 1240, 30, 2, 0),
                                         (0, 1, 10, -5, 6, -7, U, U, 0, FLAG_CLAMPED)])
    p = decode_packet(wire_spec.build(1, 65535, 2**32 - 1, payload)[:-1])
    assert isinstance(p, TargetsPacket) and (p.seq, p.t_ms) == (65535, 2**32 - 1)
    assert decode_packet(wire_spec.build(1, 65535, 2**32 - 1, payload, version=2)[:-1]) == p
    a, b = p.targets
    assert (a.track_id, a.class_id, a.confidence_u8, a.x_mm, a.y_mm, a.z_mm) == (7, 2, 232, 1200, -300, 150)
    assert (a.range_mm, a.sigma_mm, a.method, a.flags) == (1240, 30, "ground_plane", 0)
    assert a.xyz_robot_m == pytest.approx((1.2, -0.3, 0.15))
    assert a.range_m == pytest.approx(1.24) and a.sigma_m == pytest.approx(0.03)
    assert a.confidence == pytest.approx(232 / 255)
    # Unknown range: the position is unknown whatever x, y, z say.
    assert (b.range_mm, b.sigma_mm, b.xyz_robot_m, b.range_m, b.method, b.clamped) == (
        None, None, None, None, "none", True)

    h = decode_packet(wire_spec.build(2, 4, 5, struct.pack("<HHHH", 5, 299, 40, 2))[:-1])
    assert h == HeartbeatPacket(4, 5, 5, 299, 40, 2)
    assert decode_packet(wire_spec.build(2, 4, 5, struct.pack("<HHHH", 5, 299, 40, 2), version=2)[:-1]) == h
    assert h.fps == pytest.approx(29.9) and h.status_names == ("camera", "link")


def _bad_cobs_packet() -> bytes:
    frame = bytearray(wire_spec.build(2, 1, 1, bytes(8))[:-1])
    frame[0] = 0xF0  # the first block now runs past the end
    return bytes(frame)


@pytest.mark.parametrize(
    "frame,error,match",
    [
        (_bad_cobs_packet(), CobsError, "past the end"),
        (b"\x03\x01\x00\x05", CobsError, "zero"),
        (b"", CobsError, "empty"),
        (wire_spec.build(2, 1, 1, bytes(8), crc_xor=0x0100)[:-1], CrcError, "CRC"),
        (wire_spec.build(2, 1, 1, bytes(8), version=3)[:-1], ProtocolError, "version 3"),
        (wire_spec.build(2, 1, 1, bytes(8), version=2, crc_xor=0x0100)[:-1], CrcError, "v2 CRC"),
        (wire_spec.build(2, 1, 1, bytes(8), version=2, length_delta=1)[:-1], ProtocolError, "23 bytes, got 22"),
        (wire_spec.build(2, 1, 1, bytes(8), version=2, length_delta=-1)[:-1], ProtocolError, "21 bytes, got 22"),
        (wire_spec.build(2, 1, 1, bytes(8), version=2, layout=1)[:-1], ProtocolError, "says its body"),
        (wire_spec.build(2, 1, 1, bytes(8), version=1, layout=2)[:-1], CrcError, "v1 CRC"),
        (wire_spec.build(3, 1, 1, bytes(8), version=2)[:-1], ProtocolError, "unknown packet type 3"),
        (wire_spec.build(2, 1, 1, bytes(7), version=2)[:-1], ProtocolError, "HEARTBEAT payload"),
        (wire_spec.build(1, 1, 1, bytes([2]) + bytes(16), version=2)[:-1], ProtocolError, "count 2"),
        (wire_spec.cobs_stuff(b"\x02\x01\x02\x03\x04\x05\x06\x07\x08\x09\x0a\x0b\x0c"), ProtocolError, "shorter"),
        (wire_spec.build(3, 1, 1, bytes(8))[:-1], ProtocolError, "unknown packet type 3"),
        (wire_spec.build(2, 1, 1, bytes(7))[:-1], ProtocolError, "HEARTBEAT payload"),
        (wire_spec.build(1, 1, 1, bytes([2]) + bytes(16))[:-1], ProtocolError, "count 2"),
        (wire_spec.build(1, 1, 1, bytes([0, 0]))[:-1], ProtocolError, "count 0"),
        (wire_spec.build(1, 1, 1, b"")[:-1], ProtocolError, "count byte"),
        (wire_spec.cobs_stuff(b"\x01\x02\x03"), ProtocolError, "shorter"),
    ],
    ids=["cobs-overrun", "cobs-zero", "empty", "crc", "version", "v2-crc", "v2-length-over",
         "v2-length-under", "v2-as-v1-layout", "v1-as-v2-layout", "v2-type", "v2-hb-length",
         "v2-targets-length", "v2-short", "type", "hb-length",
         "targets-length", "targets-extra", "no-count", "short"],
)
def test_decode_packet_rejects(frame, error, match):
    with pytest.raises(error, match=match):
        decode_packet(frame)


@pytest.mark.parametrize("version", [1, 2])
def test_every_single_bit_flip_is_caught(version):
    packet = encode_targets(77, 123456, [tgt((1.2, -0.3, 0.15), 1.24, 0.03, track_id=9)], version=version)
    frame = packet[:-1]
    for i in range(len(frame)):
        for bit in range(8):
            bad = bytearray(frame)
            bad[i] ^= 1 << bit
            if 0 in bad:
                continue  # would split the frame: the Packetizer test covers that
            with pytest.raises(ProtocolError):
                decode_packet(bytes(bad))


def _random_targets(rng: random.Random, n: int) -> list[Target]:
    out = []
    for _ in range(n):
        known = rng.random() < 0.8
        xyz = tuple(rng.uniform(-40, 40) for _ in range(3)) if known else None
        out.append(tgt(xyz, rng.uniform(0.1, 80.0) if known else None,
                       rng.choice([None, rng.uniform(0, 2)]), conf=rng.random(),
                       cls=rng.randrange(256), method=rng.choice(list(wire_spec.METHODS)),
                       track_id=rng.randrange(70000), flags=rng.choice([0, FLAG_PREDICTED])))
    return out


@pytest.mark.parametrize("version", [1, 2])
def test_round_trip_through_product_decoder_agrees_with_spec_decoder(version):
    rng = random.Random(11)
    for seq in range(60):
        packet = encode_targets(seq * 1000, seq * 33, _random_targets(rng, rng.randrange(10)), version=version)
        decoded = decode_packet(packet[:-1])
        spec = records_of(packet, version)
        assert (decoded.seq, decoded.t_ms) == ((seq * 1000) & 0xFFFF, seq * 33)
        assert [(t.track_id, t.class_id, t.confidence_u8, t.x_mm, t.y_mm, t.z_mm,
                 U if t.range_mm is None else t.range_mm, U if t.sigma_mm is None else t.sigma_mm,
                 t.method_code, t.flags) for t in decoded.targets] == spec


# ---------------------------------------------------------------- Packetizer
def _stream(n: int, seed: int = 5) -> tuple[list[bytes], list]:
    rng = random.Random(seed)
    packets, decoded = [], []
    for seq in range(n):
        if seq % 5 == 4:
            p = encode_heartbeat(seq, seq * 10, 7, 30.0, 12.0, seq)
        else:
            p = encode_targets(seq, seq * 10, _random_targets(rng, rng.randrange(4)))
        packets.append(p)
        decoded.append(decode_packet(p[:-1]))
    return packets, decoded


def test_packetizer_reads_both_versions_or_only_those_it_is_told():
    v1 = encode_heartbeat(1, 10, 7, 30.0, 12.0, 0, version=1)
    v2 = encode_heartbeat(2, 20, 7, 30.0, 12.0, 0, version=2)
    pk = Packetizer()
    assert [p.seq for p in pk.feed(v1 + v2)] == [1, 2]
    strict = Packetizer(versions=(2,))
    assert [p.seq for p in strict.feed(v1 + v2)] == [2]
    assert strict.format_errors == 1
    with pytest.raises(ValueError, match="version"):
        Packetizer(versions=(3,))


def test_packetizer_joined_stream():
    packets, expected = _stream(50)
    pk = Packetizer()
    assert pk.feed(b"".join(packets)) == expected
    assert (pk.packets, pk.errors, pk.bytes_discarded) == (50, 0, 0)


def test_packetizer_byte_by_byte():
    packets, expected = _stream(12)
    pk = Packetizer()
    got = []
    for b in b"".join(packets):
        got += pk.feed(bytes([b]))
    assert got == expected and pk.errors == 0


def test_packetizer_random_chunks():
    packets, expected = _stream(40)
    data = b"".join(packets)
    rng = random.Random(2)
    pk, got, i = Packetizer(), [], 0
    while i < len(data):
        n = rng.randrange(1, 60)
        got += pk.feed(data[i:i + n])
        i += n
    assert got == expected and pk.errors == 0


def test_packetizer_resyncs_after_garbage_and_skips_empty_frames():
    packets, expected = _stream(6)
    stream = (b"\x13\x37garbage" + packets[0] + b"\x00\x00" + packets[1] + b"noise\x00"
              + b"".join(packets[2:]))
    pk = Packetizer()
    got = pk.feed(stream)
    # The first packet is glued to the garbage before it (no delimiter between them) and lost;
    # the lone 'noise' frame is dropped; the double zero is an empty frame, ignored.
    assert got == expected[1:]
    assert pk.errors == 2 and pk.packets == 5


def test_packetizer_overflow():
    packets, expected = _stream(3)
    pk = Packetizer(max_frame_bytes=200)
    got = pk.feed(b"\x01" * 150)
    got += pk.feed(b"\x02" * 150 + b"\x00" + packets[0])
    got += pk.feed(b"\x03" * 500 + b"\x00" + packets[1] + packets[2])
    assert got == expected
    assert pk.overflows == 2 and pk.errors == 2


def test_packetizer_garbled_stream_never_accepts_a_wrong_packet():
    packets, expected = _stream(400, seed=9)
    rng = random.Random(21)
    out = bytearray()
    damaged = set()
    for seq, p in enumerate(packets):
        body = bytearray(p[:-1])  # never touch the delimiter, so damage stays in one frame
        if rng.random() < 0.4:
            damaged.add(seq)
            for _ in range(rng.randrange(1, 4)):
                kind = rng.randrange(3)
                i = rng.randrange(len(body))
                if kind == 0:
                    body[i] = (body[i] + rng.randrange(1, 256)) % 256  # always a different byte
                elif kind == 1 and len(body) > 1:
                    del body[i]
                else:
                    body.insert(i, rng.randrange(256))
            if bytes(body) == p[:-1]:
                damaged.discard(seq)
        out += body + b"\x00"
    pk = Packetizer()
    got = []
    data = bytes(out)
    for i in range(0, len(data), 97):
        got += pk.feed(data[i:i + 97])
    by_seq = {p.seq: p for p in expected}
    for packet in got:
        assert packet == by_seq[packet.seq]  # nothing accepted that was not sent
    assert sorted(p.seq for p in got) == sorted(set(range(400)) - damaged)
    assert pk.errors >= len(damaged) > 100
    assert pk.crc_errors > 0 and pk.cobs_errors > 0


def test_every_flag_bit_is_in_the_mcu_header_and_the_protocol_reference():
    import re
    from pathlib import Path

    import edge.types as types

    repo = Path(__file__).resolve().parents[3]
    flags = {name[len("FLAG_"):]: v for name, v in vars(types).items() if name.startswith("FLAG_")}
    header = (repo / "mcu" / "edgerange_proto.h").read_text()
    defines = {m.group(1): int(m.group(2), 16) for m in re.finditer(r"#define ER_FLAG_(\w+) 0x([0-9A-Fa-f]+)", header)}
    assert defines == flags and len(set(flags.values())) == len(flags)
    doc = (repo / "docs" / "protocol.md").read_text()
    line = re.search(r"\| flags: (.*) \|", doc).group(1)
    assert {f"bit{v.bit_length() - 1}" for v in flags.values()} <= set(re.findall(r"bit\d", line))


def test_the_worked_examples_in_the_docs_are_these_bytes():
    import re
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[3] / "docs" / "protocol.md").read_text()
    shown = [bytes.fromhex(m.group(1).replace("\n", " "))
             for m in re.finditer(r"^on the wire[^:]*:\s*((?:[0-9a-f]{2}(?: |\n))+)", doc, re.M)]
    assert shown == [DOC_HEARTBEAT[2], DOC_TARGETS[2], DOC_HEARTBEAT[1], DOC_TARGETS[1]]
