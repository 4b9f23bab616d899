"""The CRCs of the binary wire format: CRC-16/CCITT-FALSE (binary v1, text lines) and CRC-32C
(Castagnoli, binary v2). docs/protocol.md gives both as bitwise C loops with their check values.
"""

from __future__ import annotations

import binascii

__all__ = ["crc16_ccitt_false", "crc32c"]

_CRC32C_POLY_REFLECTED = 0x82F63B78


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.

    Check value: ``crc16_ccitt_false(b"123456789") == 0x29B1``.
    """
    return binascii.crc_hqx(data, 0xFFFF)


def _crc32c_table() -> tuple[int, ...]:
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ _CRC32C_POLY_REFLECTED if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


_CRC32C_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli): poly 0x1EDC6F41 (reflected 0x82F63B78), init 0xFFFFFFFF, input and
    output reflected, final xor 0xFFFFFFFF.

    Check value: ``crc32c(b"123456789") == 0xE3069283``.
    """
    crc = 0xFFFFFFFF
    table = _CRC32C_TABLE
    for b in data:
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc ^ 0xFFFFFFFF
