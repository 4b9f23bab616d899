"""Wire formats: binary v2 and v1 (COBS + CRC-32C or CRC-16, :mod:`edge.protocol.binary`) and
text lines (NMEA-style with a CRC-16 ``*XXXX``, :mod:`edge.protocol.text`), registered in :mod:`edge.protocol.registry`.
Both carry the records of :mod:`edge.protocol.packets`; docs/protocol.md is the reference.
MAVLink 2 for autopilots (:mod:`edge.protocol.mavlink`, needs pymavlink) is registered beside them.

The package imports its modules when a name is first used (``from edge.protocol import
Packetizer``), so that listing the formats (``edge --help``) loads none of them."""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Packetizer": "binary",
    "decode_packet": "binary",
    "encode_heartbeat": "binary",
    "encode_targets": "binary",
    "LineSplitter": "text",
    "encode_heartbeat_line": "text",
    "encode_targets_line": "text",
    "parse_line": "text",
    "STATUS_CAMERA_OK": "packets",
    "STATUS_DETECTOR_OK": "packets",
    "STATUS_LINK_OK": "packets",
    "STATUS_RANGING_CALIBRATED": "packets",
    "HeartbeatPacket": "packets",
    "TargetsPacket": "packets",
    "WireTarget": "packets",
    "WIRE_FORMATS": "registry",
    "WireFormat": "registry",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'edge.protocol' has no attribute {name!r}")
    return getattr(importlib.import_module(f"edge.protocol.{module}"), name)
