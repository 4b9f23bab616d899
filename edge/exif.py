"""The focal length a JPEG's EXIF block records, read with the standard library only.

A photo from a phone or camera usually says which focal length took it: ``FocalLengthIn35mmFilm``
(the 35 mm-film equivalent, defined on the 43.27 mm diagonal of a 36 x 24 mm frame) or
``FocalLength`` in millimetres with the sensor's pixel density ``FocalPlaneXResolution`` (in
pixels per ``FocalPlaneResolutionUnit``). Either gives the focal length in pixels of the image as
decoded, a nominal camera that ranges to a few percent where no calibration exists.

Only the parts of the format this needs are read: the JPEG markers up to the APP1 ``Exif``
segment, the TIFF header (either byte order), IFD0 and the EXIF sub-IFD. Anything malformed gives
None, never an exception: EXIF is advisory.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)  # the 35 mm film frame the equivalent is defined on

_TAG_EXIF_IFD = 0x8769
_TAG_FOCAL_LENGTH = 0x920A
_TAG_FOCAL_35MM = 0xA405
_TAG_PLANE_X_RES = 0xA20E
_TAG_PLANE_UNIT = 0xA210
_TAG_PIXEL_X = 0xA002
_TAG_PIXEL_Y = 0xA003
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}  # inch, cm (EXIF 2.3), mm, um (seen in the wild)
_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 7: 1, 9: 4, 10: 8}


@dataclass(frozen=True)
class ExifFocal:
    """The focal-length tags of one photo (None where absent)."""

    focal_mm: Optional[float] = None
    focal_35mm: Optional[float] = None
    plane_px_per_mm: Optional[float] = None
    pixel_wh: Optional[tuple[int, int]] = None

    def fx_px(self, width: int, height: int) -> Optional[tuple[float, str]]:
        """The focal length in pixels of a ``width`` x ``height`` image of this photo, and how it was
        found; None when the tags do not give it. The physical focal length with the sensor's pixel
        density comes first (exact for an uncropped image), then the 35 mm equivalent."""
        if self.focal_mm and self.plane_px_per_mm:
            scale = 1.0
            if self.pixel_wh and max(self.pixel_wh) > 0:
                scale = max(width, height) / max(self.pixel_wh)  # resized (or rotated) on the way
            return self.focal_mm * self.plane_px_per_mm * scale, (
                f"EXIF FocalLength {self.focal_mm:g} mm x FocalPlaneXResolution {self.plane_px_per_mm:g} px/mm")
        if self.focal_35mm:
            return self.focal_35mm * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM, (
                f"EXIF FocalLengthIn35mmFilm {self.focal_35mm:g} mm")
        return None


def _tiff_values(tiff: bytes, ifd: int, order: str) -> dict[int, object]:
    """The entries of the IFD at offset ``ifd``: tag -> the first value (a float for rationals)."""
    (count,) = struct.unpack_from(order + "H", tiff, ifd)
    out: dict[int, object] = {}
    for i in range(count):
        tag, typ, n, raw = struct.unpack_from(order + "HHI4s", tiff, ifd + 2 + 12 * i)
        size = _TYPE_SIZE.get(typ)
        if size is None or n == 0:
            continue
        data = raw if size * n <= 4 else tiff[struct.unpack(order + "I", raw)[0]:][:size * n]
        if len(data) < size:
            continue
        if typ == 3:
            out[tag] = struct.unpack_from(order + "H", data)[0]
        elif typ in (4, 9):
            out[tag] = struct.unpack_from(order + ("I" if typ == 4 else "i"), data)[0]
        elif typ in (5, 10):
            num, den = struct.unpack_from(order + ("II" if typ == 5 else "ii"), data)
            out[tag] = num / den if den else None
        elif typ in (1, 7):
            out[tag] = data[0]
    return out


def _exif_segment(data: bytes) -> Optional[bytes]:
    """The TIFF block of the first APP1 ``Exif`` segment of a JPEG, or None."""
    if data[:2] != b"\xff\xd8":
        return None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no metadata after these
            return None
        if marker == 0xFF or 0xD0 <= marker <= 0xD7 or marker == 0x01:
            pos += 1 if marker == 0xFF else 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        body = data[pos + 4:pos + 2 + length]
        if marker == 0xE1 and body[:6] == b"Exif\x00\x00":
            return body[6:]
        pos += 2 + length
    return None


def read_exif_focal(source: Union[str, Path, bytes]) -> Optional[ExifFocal]:
    """The focal-length tags of a JPEG file (or its bytes); None when it has no usable EXIF."""
    try:
        if isinstance(source, bytes):
            data = source
        else:
            with open(source, "rb") as f:  # the EXIF segment sits in the first 64 KiB after SOI
                data = f.read(1 << 20)
        tiff = _exif_segment(data)
        if tiff is None or tiff[:2] not in (b"II", b"MM"):
            return None
        order = "<" if tiff[:2] == b"II" else ">"
        (ifd0,) = struct.unpack_from(order + "I", tiff, 4)
        tags = _tiff_values(tiff, ifd0, order)
        sub = tags.get(_TAG_EXIF_IFD)
        if isinstance(sub, int):
            tags.update(_tiff_values(tiff, sub, order))
    except (OSError, struct.error, IndexError):
        return None

    def positive(tag: int) -> Optional[float]:
        v = tags.get(tag)
        return float(v) if isinstance(v, (int, float)) and math.isfinite(v) and v > 0 else None

    plane = positive(_TAG_PLANE_X_RES)
    unit_mm = _UNIT_MM.get(tags.get(_TAG_PLANE_UNIT, 2))  # EXIF's default unit is the inch
    px_per_mm = plane / unit_mm if plane and unit_mm else None
    pw, ph = positive(_TAG_PIXEL_X), positive(_TAG_PIXEL_Y)
    found = ExifFocal(
        focal_mm=positive(_TAG_FOCAL_LENGTH),
        focal_35mm=positive(_TAG_FOCAL_35MM),
        plane_px_per_mm=px_per_mm,
        pixel_wh=(int(pw), int(ph)) if pw and ph else None,
    )
    return found if found.focal_mm or found.focal_35mm else None
