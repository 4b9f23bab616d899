"""Wire formats: binary v1 (COBS + CRC-16, :mod:`edge.protocol.binary`) and text lines
(NMEA-style ``*HH``, :mod:`edge.protocol.text`). Both carry the records of
:mod:`edge.protocol.packets`; docs/protocol.md is the reference."""

from edge.protocol.binary import Packetizer, decode_packet, encode_heartbeat, encode_targets
from edge.protocol.packets import (
    STATUS_CAMERA_OK,
    STATUS_DETECTOR_OK,
    STATUS_LINK_OK,
    STATUS_RANGING_CALIBRATED,
    HeartbeatPacket,
    TargetsPacket,
    WireTarget,
)
from edge.protocol.text import LineSplitter, encode_heartbeat_line, encode_targets_line, parse_line

__all__ = [
    "Packetizer",
    "decode_packet",
    "encode_heartbeat",
    "encode_targets",
    "LineSplitter",
    "encode_heartbeat_line",
    "encode_targets_line",
    "parse_line",
    "STATUS_CAMERA_OK",
    "STATUS_DETECTOR_OK",
    "STATUS_LINK_OK",
    "STATUS_RANGING_CALIBRATED",
    "HeartbeatPacket",
    "TargetsPacket",
    "WireTarget",
]
