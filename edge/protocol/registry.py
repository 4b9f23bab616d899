"""The registry of wire formats: ``WIRE_FORMATS[name]`` is what ``link.protocol: NAME`` sends and
what ``edge monitor --protocol NAME`` reads.

Each format names its two encoders (TARGETS and HEARTBEAT packets, complete with framing), the
stream decoder that turns received bytes back into packets, the preamble written after every
(re)open of the link (it ends any frame the receiver had half-received), and the decoder's error
counters for the monitor's summary line. Adding a format is one module in edge/protocol plus one
:class:`WireFormat` entry here; the configuration's ``link.protocol`` choices and the CLI's
``--protocol`` choices are read from this table.
"""

from __future__ import annotations

import functools
import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Optional, Sequence

if TYPE_CHECKING:
    from edge.types import Target

__all__ = ["WIRE_FORMATS", "PacketEncoder", "WireFormat", "wire_format"]


@dataclass(frozen=True)
class WireFormat:
    """One wire format, implemented by the functions ``targets``, ``heartbeat`` and the class
    ``decoder_class`` of ``module`` (imported when first used, so that the CLI can list the
    formats without loading them). :attr:`encode_targets` ``(seq, t_ms, targets, max_targets=)``
    and :attr:`encode_heartbeat` ``(seq, t_ms, status, fps, latency_ms, dropped_frames)``
    return complete packets; :meth:`decoder` makes a fresh stream decoder (``feed(bytes) ->
    packets``, ``errors``, ``packets``, and ``bytes_decoded``, ``bytes_discarded``, ``bytes_idle``,
    ``bytes_pending``, which add up to the bytes fed); ``counters`` pairs each error
    kind's label with the decoder's attribute that counts it. ``versions`` are the wire versions
    its encoders take as ``version=`` (``link.wire_version``); empty for a format with one."""

    name: str
    help: str
    module: str
    targets: str
    heartbeat: str
    decoder_class: str
    preamble: bytes
    counters: tuple[tuple[str, str], ...]
    #: a function of ``module`` that builds the loop's encoder from ``(link config, camera, mount)``
    #: (for a format that needs the camera's view); empty: a :class:`PacketEncoder`
    encoder_factory: str = ""
    #: a class of ``module`` that wraps the link to read what the far end sends; empty: the link
    #: discards its input
    link_wrapper: str = ""
    #: the binary versions the format can send (empty: it has no versions)
    versions: tuple[int, ...] = ()

    def _attr(self, name: str) -> Any:
        return getattr(importlib.import_module(self.module), name)

    @property
    def encode_targets(self) -> Callable[..., bytes]:
        return self._attr(self.targets)

    @property
    def encode_heartbeat(self) -> Callable[..., bytes]:
        return self._attr(self.heartbeat)

    def decoder(self) -> Any:
        """A fresh stream decoder of this format."""
        return self._attr(self.decoder_class)()

    def loop_encoder(self, link: Any, camera: Any = None, mount: Any = None) -> Any:
        """The loop's encoder for the validated ``link`` config section."""
        if self.encoder_factory:
            return self._attr(self.encoder_factory)(link, camera, mount)
        return PacketEncoder(self, max_targets=link.max_targets, version=getattr(link, "wire_version", None))

    def wrap_link(self, link: Any) -> Any:
        """``link`` as the loop uses it (wrapped to read the far end, where the format does)."""
        return self._attr(self.link_wrapper)(link) if self.link_wrapper else link


WIRE_FORMATS: dict[str, WireFormat] = {
    f.name: f
    for f in (
        WireFormat(
            "binary", "binary v2 (or v1): COBS frames with a CRC-32C (compact; for MCUs, see mcu/)",
            "edge.protocol.binary", "encode_targets", "encode_heartbeat", "Packetizer", b"\x00",
            (("cobs", "cobs_errors"), ("crc", "crc_errors"), ("format", "format_errors"), ("overflow", "overflows")),
            versions=(1, 2),
        ),
        WireFormat(
            "text", "text lines, NMEA-style with a *XXXX CRC-16 (readable in a terminal)",
            "edge.protocol.text", "encode_targets_line", "encode_heartbeat_line", "LineSplitter", b"\r\n",
            (("checksum", "checksum_errors"), ("format", "format_errors"), ("overflow", "overflows")),
        ),
        WireFormat(
            "mavlink", "MAVLink 2 for ArduPilot/PX4: HEARTBEAT, OBSTACLE_DISTANCE, DISTANCE_SENSOR (needs pymavlink)",
            "edge.protocol.mavlink", "encode_targets", "encode_heartbeat", "MavlinkDecoder", b"",
            (("crc", "crc_errors"), ("format", "format_errors")),
            encoder_factory="encoder_from_config", link_wrapper="AutopilotLink",
        ),
    )
}


def wire_format(name: str) -> WireFormat:
    """The format called ``name``; KeyError naming the known ones otherwise."""
    try:
        return WIRE_FORMATS[name]
    except KeyError:
        raise KeyError(f"unknown wire format {name!r}; known: {', '.join(WIRE_FORMATS)}") from None


class PacketEncoder:
    """Turns targets and heartbeats into complete packets of one wire format (the loop's
    Encoder), at most ``max_targets`` targets per TARGETS packet, in wire ``version`` where the
    format has versions (ignored by a format with one)."""

    def __init__(self, wire: WireFormat, max_targets: int = 8, version: Optional[int] = None) -> None:
        self.wire = wire
        self.max_targets = max_targets
        self._targets = wire.encode_targets
        self._heartbeat = wire.encode_heartbeat
        if version is not None and wire.versions:
            if version not in wire.versions:
                raise ValueError(f"wire format {wire.name!r} has versions {wire.versions}, not {version!r}")
            self._targets = functools.partial(self._targets, version=version)
            self._heartbeat = functools.partial(self._heartbeat, version=version)

    def targets(self, seq: int, t_ms: int, targets: Sequence["Target"]) -> bytes:
        return self._targets(seq, t_ms, targets, max_targets=self.max_targets)

    def heartbeat(self, seq: int, t_ms: int, status: int, fps: float, latency_ms: float, dropped_frames: int) -> bytes:
        return self._heartbeat(seq, t_ms, status, fps, latency_ms, dropped_frames)
