"""Hand-built JPEG EXIF blocks for tests: an APP1 ``Exif`` segment with an EXIF sub-IFD holding
the given focal-length tags, in either byte order (written from the TIFF 6.0 / EXIF 2.3 layout)."""

from __future__ import annotations

import struct

SHORT, LONG, RATIONAL = 3, 4, 5


def tiff_block(tags: dict[int, tuple[int, object]], order: str = "<") -> bytes:
    """A TIFF block: IFD0 with only the EXIF-IFD pointer, then the sub-IFD with ``tags``
    (tag -> (type, value); a RATIONAL value is (numerator, denominator))."""
    head = (b"II" if order == "<" else b"MM") + struct.pack(order + "HI", 42, 8)
    ifd0 = struct.pack(order + "H", 1)
    sub_at = 8 + 2 + 12 + 4
    ifd0 += struct.pack(order + "HHII", 0x8769, LONG, 1, sub_at) + struct.pack(order + "I", 0)
    n = len(tags)
    data_at = sub_at + 2 + 12 * n + 4
    entries, data = b"", b""
    for tag, (typ, value) in sorted(tags.items()):
        if typ == RATIONAL:
            entries += struct.pack(order + "HHII", tag, typ, 1, data_at + len(data))
            data += struct.pack(order + "II", *value)
        elif typ == SHORT:
            entries += struct.pack(order + "HHIH", tag, typ, 1, value) + b"\0\0"
        else:
            entries += struct.pack(order + "HHII", tag, typ, 1, value)
    sub = struct.pack(order + "H", n) + entries + struct.pack(order + "I", 0) + data
    return head + ifd0 + sub


def with_exif(jpeg: bytes, tags: dict[int, tuple[int, object]], order: str = "<") -> bytes:
    """``jpeg`` (starting with SOI) with an APP1 Exif segment inserted after its SOI marker."""
    assert jpeg[:2] == b"\xff\xd8"
    body = b"Exif\0\0" + tiff_block(tags, order)
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body + jpeg[2:]
