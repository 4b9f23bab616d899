"""COBS and CRC-16 against published vectors and an independent implementation."""

from __future__ import annotations

import random

import pytest
import wire_spec

from edge.errors import ProtocolError
from edge.protocol.cobs import CobsError, cobs_decode, cobs_encode, crc16_ccitt_false

_R01_FE = bytes(range(0x01, 0xFF))  # 254 bytes 01..FE
_R01_FF = bytes(range(0x01, 0x100))  # 255 bytes 01..FF
_R02_FF = bytes(range(0x02, 0x100))  # 254 bytes 02..FF
_R03_FF = bytes(range(0x03, 0x100))  # 253 bytes 03..FF

# The examples of the COBS article on Wikipedia (after Cheshire & Baker), written out by hand.
VECTORS = [
    ("00", b"\x00", b"\x01\x01"),
    ("00 00", b"\x00\x00", b"\x01\x01\x01"),
    ("00 11 00", b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    ("11 22 00 33", b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    ("11 22 33 44", b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    ("11 00 00 00", b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    ("01..FE", _R01_FE, b"\xff" + _R01_FE),
    ("00 01..FE", b"\x00" + _R01_FE, b"\x01\xff" + _R01_FE),
    ("01..FF", _R01_FF, b"\xff" + _R01_FE + b"\x02\xff"),
    ("02..FF 00", _R02_FF + b"\x00", b"\xff" + _R02_FF + b"\x01\x01"),
    ("03..FF 00 01", _R03_FF + b"\x00\x01", b"\xfe" + _R03_FF + b"\x02\x01"),
    ("empty", b"", b"\x01"),
]


@pytest.mark.parametrize("name,data,encoded", VECTORS, ids=[v[0] for v in VECTORS])
def test_cobs_known_vectors(name, data, encoded):
    assert cobs_encode(data) == encoded
    assert cobs_decode(encoded) == data


def _random_data(rng: random.Random, n: int, zero_share: float) -> bytes:
    return bytes(0 if rng.random() < zero_share else rng.randrange(1, 256) for _ in range(n))


@pytest.mark.parametrize("zero_share", [0.0, 0.02, 0.5, 1.0])
def test_cobs_round_trip_matches_independent_encoder(zero_share):
    rng = random.Random(7)
    lengths = list(range(0, 40)) + [253, 254, 255, 256, 507, 508, 509, 1000]
    for n in lengths:
        data = _random_data(rng, n, zero_share)
        enc = cobs_encode(data)
        assert b"\x00" not in enc
        assert len(enc) <= n + n // 254 + 1
        assert enc == wire_spec.cobs_stuff(data), n
        assert cobs_decode(enc) == data
        if data:
            assert wire_spec.cobs_unstuff(enc) == data


@pytest.mark.parametrize(
    "frame,why",
    [
        (b"", "empty"),
        (b"\x03\x11\x00\x22", "zero byte"),
        (b"\x05\x11\x22", "runs past"),
        (b"\x02\x11\x04\x01", "runs past"),
        (b"\xff" + bytes(range(1, 100)), "runs past"),
    ],
)
def test_cobs_decode_rejects_malformed(frame, why):
    with pytest.raises(CobsError, match=why):
        cobs_decode(frame)
    assert issubclass(CobsError, ProtocolError)


def test_crc_check_value():
    # The catalogued check value of CRC-16/CCITT-FALSE.
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert wire_spec.crc_bitwise(b"123456789") == 0x29B1


def test_crc_matches_bitwise_definition():
    rng = random.Random(3)
    assert crc16_ccitt_false(b"") == 0xFFFF
    for n in (1, 2, 7, 16, 43, 300):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert crc16_ccitt_false(data) == wire_spec.crc_bitwise(data)
