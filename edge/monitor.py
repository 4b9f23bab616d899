"""`edge monitor URL`: read a serial URL and print one human-readable line per decoded packet.

A debugging aid for the wire: it opens the URL with :class:`drivers.serial_link.SerialLink`
(so it reconnects like the loop does), splits the stream with the stream decoder of the wire
format (:data:`edge.protocol.registry.WIRE_FORMATS`), and counts what does not decode.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Callable, Optional, Sequence, TextIO, Union

from edge.errors import ConfigError
from edge.protocol.framing import StreamDecoder
from edge.protocol.packets import HeartbeatPacket, TargetsPacket, WireTarget
from edge.protocol.registry import WIRE_FORMATS, WireFormat

__all__ = ["format_packet", "format_target", "monitor"]

#: The wire formats the monitor reads: every registered one.
PROTOCOLS = tuple(WIRE_FORMATS)


def _fmt_m(mm: int) -> str:
    return f"{mm / 1000.0:.3f}"  # the wire carries millimetres


def format_target(t: WireTarget, class_names: Sequence[str] = ()) -> str:
    """``#7 box conf=0.91 xyz=(1200,-300,150)mm range=1.240m±0.030 ground_plane``."""
    name = class_names[t.class_id] if 0 <= t.class_id < len(class_names) else f"class{t.class_id}"
    parts = [f"#{t.track_id}", name, f"conf={t.confidence:.2f}"]
    if t.has_position:
        parts.append(f"xyz=({t.x_mm},{t.y_mm},{t.z_mm})mm")
        rng = f"range={_fmt_m(t.range_mm)}m"
        if t.sigma_mm is not None:
            rng += f"±{_fmt_m(t.sigma_mm)}"
        parts.append(rng)
    else:
        parts.append("xyz=? range=?")
    parts.append(t.method)
    if t.clamped:
        parts.append("CLAMPED")
    if t.predicted:
        parts.append("predicted")
    return " ".join(parts)


def format_packet(packet: Union[TargetsPacket, HeartbeatPacket], class_names: Sequence[str] = ()) -> str:
    """One line for one packet (no newline)."""
    if not isinstance(packet, (TargetsPacket, HeartbeatPacket)):
        from edge.protocol.mavlink import describe  # the only format with messages of its own

        return describe(packet)
    if isinstance(packet, TargetsPacket):
        head = f"TARGETS seq={packet.seq} t={packet.t_ms}ms n={len(packet.targets)}"
        return " | ".join([head] + [format_target(t, class_names) for t in packet.targets])
    status = ",".join(packet.status_names) or "none"
    extra = packet.status & ~0x000F
    if extra:
        status += f"+{extra:#06x}"
    latency = "?" if packet.latency_ms == 0xFFFF else f"{packet.latency_ms}ms"
    return (f"HEARTBEAT seq={packet.seq} t={packet.t_ms}ms status={status} fps={packet.fps:.1f} "
            f"latency={latency} dropped={packet.dropped_frames}")


# Bytes without a single packet after which the protocol is named as the likely cause (a few
# packets' worth of any of the formats).
_HINT_AFTER_BYTES = 1024


def _protocol_hint(received: int, protocol: str) -> str:
    others = ", ".join(p for p in PROTOCOLS if p != protocol)
    return (f"# {received} bytes arrived but no {protocol} packet: does the sender use another protocol "
            f"(--protocol {others.replace(', ', ' or ')})?\n")


def _summary(wire: WireFormat, splitter: StreamDecoder, received: int) -> str:
    """``# P packets, B bad (...); N bytes arrived: D decoded, X discarded[, I idle][, U in an
    unfinished frame]``: the bytes that arrived, each counted once."""
    detail = " ".join(f"{label}={getattr(splitter, attr)}" for label, attr in wire.counters)
    parts = [f"{splitter.bytes_decoded} decoded", f"{splitter.bytes_discarded} discarded"]
    if splitter.bytes_idle:
        parts.append(f"{splitter.bytes_idle} idle (empty frames)")
    if splitter.bytes_pending:
        parts.append(f"{splitter.bytes_pending} in an unfinished frame")
    return (f"# {splitter.packets} packets, {splitter.errors} bad ({detail}); "
            f"{received} bytes arrived: {', '.join(parts)}")


def monitor(
    url: str,
    out: TextIO = sys.stdout,
    *,
    protocol: str = "binary",
    baudrate: int = 115200,
    max_packets: Optional[int] = None,
    timeout_s: Optional[float] = None,
    class_names: Sequence[str] = (),
    link_factory: Optional[Callable[..., object]] = None,
    stop: Optional[threading.Event] = None,
) -> int:
    """Print every packet read from ``url`` until ``max_packets`` were printed, ``timeout_s``
    passed, ``stop`` was set (the CLI sets it on SIGINT and SIGTERM) or KeyboardInterrupt; then a
    ``# ...`` summary line with the packet and byte counts.

    Returns 0 when at least one packet decoded and no frame was bad, else 1, however it stopped.
    Raises :class:`~edge.errors.LinkError` for a bad URL. ``link_factory(url, baudrate=)``
    replaces :class:`~drivers.serial_link.SerialLink` (tests).
    """
    if protocol not in PROTOCOLS:
        raise ConfigError(f"monitor: protocol must be one of {PROTOCOLS}, got {protocol!r}")
    if max_packets is not None and max_packets < 1:
        raise ConfigError(f"monitor: max_packets must be at least 1, got {max_packets}")
    if timeout_s is not None and not (timeout_s > 0 and math.isfinite(timeout_s)):
        raise ConfigError(f"monitor: --timeout must be a positive number of seconds, got {timeout_s}")
    if link_factory is None:
        from drivers.serial_link import SerialLink

        link_factory = SerialLink
    wire = WIRE_FORMATS[protocol]
    splitter = wire.decoder()
    deadline = None if timeout_s is None else time.monotonic() + float(timeout_s)
    printed = received = 0
    hinted = False
    link = link_factory(url, baudrate=baudrate)
    try:
        while (max_packets is None or printed < max_packets) and not (stop is not None and stop.is_set()):
            wait_s = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
            if wait_s <= 0:
                break
            data = link.read(4096, wait_s)
            received += len(data)
            for packet in splitter.feed(data):
                out.write(format_packet(packet, class_names) + "\n")
                printed += 1
                if max_packets is not None and printed >= max_packets:
                    break
            if not hinted and received >= _HINT_AFTER_BYTES and not splitter.packets:
                # said while it runs: a monitor left running without a timeout would never say it
                out.write(_protocol_hint(received, protocol))
                hinted = True
            out.flush()
    except KeyboardInterrupt:
        pass
    finally:
        link.close()
    out.write(_summary(wire, splitter, received) + "\n")
    if received and not splitter.packets and not hinted:
        out.write(_protocol_hint(received, protocol))
    out.flush()
    return 1 if splitter.errors or not splitter.packets else 0
