"""The MCU receiver (mcu/edgerange_proto.c) built for the host as a shared library and called
through ctypes, for tests and benchmarks/fuzz_wire.py: the C decoder on exactly the inputs the
Python decoder gets. :func:`build` returns ``None`` when there is no C compiler."""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path
from typing import Optional, Sequence

MCU = Path(__file__).resolve().parents[1] / "mcu"
SOURCES = (MCU / "edgerange_proto.c", MCU / "host" / "er_host.c")
ER_PACKET = 1
ER_RESULTS = {1: "packet", -1: "cobs", -2: "crc", -3: "version", -4: "type", -5: "length",
              -6: "too_many", -7: "overflow"}


def compiler() -> Optional[str]:
    return shutil.which("gcc") or shutil.which("cc")


class HostDecoder:
    """ctypes wrapper of mcu/host/er_host.c."""

    def __init__(self, lib_path: Path) -> None:
        lib = ctypes.CDLL(str(lib_path))
        lib.er_host_feed.restype = ctypes.c_long
        lib.er_host_feed.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.POINTER(ctypes.c_int64),
                                     ctypes.c_size_t, ctypes.POINTER(ctypes.c_uint32)]
        lib.er_host_fuzz.restype = ctypes.c_int
        lib.er_host_fuzz.argtypes = [ctypes.c_char_p, ctypes.POINTER(ctypes.c_uint32), ctypes.c_size_t,
                                     ctypes.c_char_p, ctypes.c_size_t, ctypes.POINTER(ctypes.c_uint64)]
        lib.er_host_packet_size.restype = ctypes.c_size_t
        lib.er_host_decode_into.restype = ctypes.c_int
        lib.er_host_decode_into.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_char_p]
        self._lib = lib
        self.packet_size = lib.er_host_packet_size()

    def decode_into(self, frame: bytes, packet_bytes: bytes) -> tuple[int, bytes]:
        """er_decode_frame on a struct holding ``packet_bytes``: its result and the struct after."""
        buf = ctypes.create_string_buffer(bytes(packet_bytes), self.packet_size)
        r = self._lib.er_host_decode_into(frame, len(frame), buf)
        return r, buf.raw

    def feed(self, data: bytes) -> tuple[list[tuple], int, int]:
        """The receiver's events for a byte stream: ``(code,)`` for a dropped frame, ``(1,
        version, type, seq, t_ms, ...fields)`` for a packet; and its packets and errors counters."""
        cap = 64 + 100 * len(data)
        out = (ctypes.c_int64 * cap)()
        stats = (ctypes.c_uint32 * 2)()
        n = self._lib.er_host_feed(data, len(data), out, cap, stats)
        if n < 0:
            raise RuntimeError("er_host_feed: output buffer too small")
        events, i = [], 0
        while i < n:
            code = out[i]
            if code == ER_PACKET:
                k = out[i + 1]
                events.append((code,) + tuple(out[i + 2:i + 2 + k]))
                i += 2 + k
            else:
                events.append((code,))
                i += 1
        return events, stats[0], stats[1]

    def fuzz(self, inputs: Sequence[bytes], ref_frame: bytes) -> tuple[int, int, int, int]:
        """``(inputs, packets equal to ref, packets changed, inputs yielding nothing)`` for frames
        each fed with a 0x00 to a fresh receiver (see er_host_fuzz)."""
        lens = (ctypes.c_uint32 * len(inputs))(*map(len, inputs))
        counts = (ctypes.c_uint64 * 4)()
        if self._lib.er_host_fuzz(b"".join(inputs), lens, len(inputs), ref_frame, len(ref_frame), counts):
            raise ValueError("the reference frame does not decode")
        return tuple(counts)  # type: ignore[return-value]


def build(out_dir: Path, *, defines: Sequence[str] = ()) -> Optional[HostDecoder]:
    """Compile the receiver and its harness into ``out_dir``; ``None`` without a C compiler.
    Warnings are errors (the same flags the Makefile's host test uses)."""
    cc = compiler()
    if cc is None:
        return None
    lib = Path(out_dir) / "er_host.so"
    run = subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-shared", "-fPIC",
                          *[f"-D{d}" for d in defines], "-o", str(lib), *map(str, SOURCES)],
                         capture_output=True, text=True, timeout=120)
    if run.returncode:
        raise RuntimeError(f"building the host receiver failed:\n{run.stderr}")
    return HostDecoder(lib)


def python_fields(packet) -> tuple:
    """A Python-decoded packet as the harness's fields without the version: ``(type, seq, t_ms,
    ...)``, unknowns as 0xFFFF as on the wire."""
    from edge.protocol.packets import TargetsPacket

    if isinstance(packet, TargetsPacket):
        fields = [1, packet.seq, packet.t_ms, len(packet.targets)]
        for t in packet.targets:
            fields += [t.track_id, t.class_id, t.confidence_u8, t.x_mm, t.y_mm, t.z_mm,
                       0xFFFF if t.range_mm is None else t.range_mm,
                       0xFFFF if t.sigma_mm is None else t.sigma_mm, t.method_code, t.flags]
        return tuple(fields)
    return (2, packet.seq, packet.t_ms, packet.status, packet.fps_x10, packet.latency_ms,
            packet.dropped_frames)
