"""A client of the live preview for the tests: strict JSON, the parts of a multipart stream, JPEG
checks."""

from __future__ import annotations

import numpy as np

from edge.preview.server import BOUNDARY


def no_nan(name):
    """``json.loads(..., parse_constant=no_nan)``: NaN or Infinity in the text fail the test."""
    raise ValueError(f"not strict JSON: {name}")


def read_parts(resp, n):
    """``n`` parts of a multipart/x-mixed-replace response: (headers, body) each."""
    parts = []
    for _ in range(n):
        line = resp.readline()
        while line in (b"\r\n", b"\n"):
            line = resp.readline()
        assert line == f"--{BOUNDARY}\r\n".encode(), line
        headers = {}
        while True:
            line = resp.readline()
            if line in (b"\r\n", b"\n"):
                break
            k, _, v = line.decode().partition(":")
            headers[k.strip().lower()] = v.strip()
        body = resp.read(int(headers["content-length"]))
        parts.append((headers, body))
    return parts


def jpeg_image(body):
    """The image of a whole JPEG (start and end markers, decodable)."""
    assert body[:2] == b"\xff\xd8" and body[-2:] == b"\xff\xd9"  # SOI ... EOI
    import cv2

    img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img
