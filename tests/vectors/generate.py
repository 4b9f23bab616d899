"""Writes the shared wire test vectors: ``NAME.bin`` (a byte stream, exactly what the Python
encoder sends) and ``NAME.json`` (what a decoder must read from it, field by field).

    python tests/vectors/generate.py [--check]

Every vector is given here as the encoder's inputs and the expected wire fields, written by hand
(rounding, clamping and unknowns as docs/protocol.md says); before a vector is written its bytes
are read back with the independent decoder of tests/edge/protocol/wire_spec.py and must give
those fields. ``--check`` only compares the files on disk with what would be written (exit 1 on
a difference). The Python decoder, the C receiver of mcu/ and the sketch of mcu/examples/ are
tested against these files (tests/edge/protocol/test_vectors.py).

JSON: ``{"name", "description", "wire_version", "min_er_max_targets", "errors", "packets": [...]}``
where each packet is ``{"type": "TARGETS", "seq", "t_ms", "targets": [{track_id, class_id,
confidence, x_mm, y_mm, z_mm, range_mm, sigma_mm, method, flags}]}`` or ``{"type": "HEARTBEAT",
"seq", "t_ms", "status", "fps_x10", "latency_ms", "dropped_frames"}``; unknown range and sigma are
65535 as on the wire; ``errors`` is how many frames of the stream a decoder must drop;
``min_er_max_targets`` the smallest ER_MAX_TARGETS of the C receiver that keeps every packet.
"""

from __future__ import annotations

import argparse
import struct
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests" / "edge" / "protocol"))

import wire_spec  # noqa: E402

from edge.protocol.binary import encode_heartbeat, encode_targets, encode_wire_targets  # noqa: E402
from edge.protocol.packets import WireTarget  # noqa: E402
from edge.types import FLAG_CLAMPED, FLAG_PREDICTED, Target  # noqa: E402

U = 0xFFFF
KEYS = ("track_id", "class_id", "confidence", "x_mm", "y_mm", "z_mm", "range_mm", "sigma_mm", "method", "flags")


def tgt(xyz, range_m, sigma_m, *, conf=0.9, cls=0, method="known_size", track_id=0, flags=0) -> Target:
    return Target("obj", cls, conf, (0.0, 0.0, 1.0, 1.0), None, xyz, range_m, sigma_m, method,
                  track_id=track_id, flags=flags)


def targets_packet(seq, t_ms, records):
    return {"type": "TARGETS", "seq": seq, "t_ms": t_ms, "targets": [dict(zip(KEYS, r)) for r in records]}


def heartbeat_packet(seq, t_ms, status, fps_x10, latency_ms, dropped):
    return {"type": "HEARTBEAT", "seq": seq, "t_ms": t_ms, "status": status, "fps_x10": fps_x10,
            "latency_ms": latency_ms, "dropped_frames": dropped}


def _record(i: int) -> WireTarget:
    return WireTarget(i + 1, i % 3, 100 + i % 100, 1000 + 10 * i, -500 + 3 * i, 20 + i, 1200 + 10 * i, 15 + i, 2, 0)


def _as_tuple(r: WireTarget) -> tuple:
    return (r.track_id, r.class_id, r.confidence_u8, r.x_mm, r.y_mm, r.z_mm, U if r.range_mm is None else r.range_mm,
            U if r.sigma_mm is None else r.sigma_mm, r.method_code, r.flags)


def vectors(version: int) -> list[dict]:
    """The vectors of one wire version: stream bytes and expected packets."""
    v = {"version": version}
    out = []

    def add(name, description, chunks, packets, *, errors=0, min_targets=None):
        counts = [len(p["targets"]) for p in packets if p["type"] == "TARGETS"]
        out.append({"name": f"v{version}_{name}", "description": description, "wire_version": version,
                    "min_er_max_targets": min_targets if min_targets is not None else max(counts, default=0),
                    "errors": errors, "stream": b"".join(chunks), "packets": packets})

    add("zero_targets", "a TARGETS packet with count 0, then a HEARTBEAT",
        [encode_targets(1, 100, [], **v), encode_heartbeat(2, 150, 15, 29.8, 31, 0, **v)],
        [targets_packet(1, 100, []), heartbeat_packet(2, 150, 15, 298, 31, 0)])

    eight = [_record(i) for i in range(8)]
    add("eight_targets", "8 records (link.max_targets' default and ER_MAX_TARGETS' default)",
        [encode_wire_targets(7, 700, eight, **v)], [targets_packet(7, 700, [_as_tuple(r) for r in eight])])

    most = [_record(i) for i in range(255)]
    add("max_targets", "255 records, the most a packet holds (a C receiver built with ER_MAX_TARGETS "
        "below 255 drops it as ER_ERR_TOO_MANY)",
        [encode_wire_targets(8, 800, most, **v)], [targets_packet(8, 800, [_as_tuple(r) for r in most])])

    add("zeros_everywhere", "0x00 in every field: seq 0, t_ms 0, a record of zeros (range 0 mm is a "
        "real range), a HEARTBEAT of zeros",
        [encode_targets(0, 0, [tgt((0.0, 0.0, 0.0), 0.0, 0.0, conf=0.0, method="none")], **v),
         encode_heartbeat(0, 0, 0, 0.0, 0.0, 0, **v)],
        [targets_packet(0, 0, [(0, 0, 0, 0, 0, 0, 0, 0, 0, 0)]), heartbeat_packet(0, 0, 0, 0, 0, 0)])

    add("seq_wrap", "seq 65534, 65535, 0 (65536), 1 (65537) and t_ms across 2^32",
        [encode_heartbeat(65534, 2**32 - 2, 3, 10.0, 5, 1, **v),
         encode_targets(65535, 2**32 - 1, [], **v),
         encode_heartbeat(65536, 2**32, 3, 10.0, 5, 65537, **v),
         encode_targets(65537, 2**32 + 1, [], **v)],
        [heartbeat_packet(65534, 2**32 - 2, 3, 100, 5, 1), targets_packet(65535, 2**32 - 1, []),
         heartbeat_packet(0, 0, 3, 100, 5, 1), targets_packet(1, 1, [])])

    add("clamped_and_unknown", "clamped x/y/range (flag bit0), a saturated sigma, unknown sigma, no "
        "position (range and sigma 65535, x/y/z 0), a predicted target, a track id past 65535, "
        "confidence over 1; nearest first, unranged last",
        [encode_targets(42, 4200, [
            tgt(None, None, None, conf=0.5, cls=1, method="known_size", track_id=3),
            tgt((40.0, -33.0, 0.5), 70.0, 1.0, cls=2, method="ground_plane", track_id=70000),
            tgt((1.0, 0.0, 0.25), 1.031, 80.0, conf=1.2, cls=0, method="stereo"),
            tgt((2.0, 1.0, 0.0), 2.236, None, cls=0, method="fused", flags=FLAG_PREDICTED, track_id=65535),
        ], **v)],
        [targets_packet(42, 4200, [
            (0, 0, 255, 1000, 0, 250, 1031, 65534, 4, 0),
            (65535, 0, 230, 2000, 1000, 0, 2236, U, 7, FLAG_PREDICTED),
            (4465, 2, 230, 32767, -32768, 500, 65534, 1000, 2, FLAG_CLAMPED),
            (3, 1, 128, 0, 0, 0, U, U, 1, 0),
        ])])

    add("unknown_codes", "a method code and flag bits this decoder has no name for, HEARTBEAT status "
        "bits beyond the four defined, unknown latency: passed through as numbers",
        [encode_wire_targets(9, 900, [WireTarget(5, 255, 1, -1, -2, -3, 65534, 65534, 200, 0xF8)], **v),
         encode_heartbeat(10, 950, 0xFFF0, 6553.5, None, 65535, **v)],
        [targets_packet(9, 900, [(5, 255, 1, -1, -2, -3, 65534, 65534, 200, 0xF8)]),
         heartbeat_packet(10, 950, 0xFFF0, 65535, 65535, 65535)])

    good = encode_heartbeat(20, 2000, 15, 30.0, 20, 0, **v)
    corrupt = bytearray(encode_targets(21, 2033, [tgt((1.0, 0.0, 0.0), 1.0, 0.01)], **v))
    corrupt[5] ^= 0x10
    add("damaged_stream", "garbage, a corrupted frame, an empty frame and a frame cut by a reconnect "
        "between good packets: the good ones come out, 3 frames are dropped",
        [b"\x13\x37garbage\x00", good, bytes(corrupt), b"\x00",
         encode_targets(22, 2066, [], **v)[:7], b"\x00", encode_targets(23, 2100, [], **v)],
        [heartbeat_packet(20, 2000, 15, 300, 20, 0), targets_packet(23, 2100, [])], errors=3)
    return out


def check_against_spec(vector: dict) -> None:
    """The stream read with the independent decoder gives the vector's packets and error count."""
    got, errors = [], 0
    for frame in vector["stream"].split(b"\x00")[:-1]:
        if not frame:
            continue
        try:
            d = wire_spec.decode(frame + b"\x00")
        except (ValueError, IndexError, KeyError, struct.error):
            errors += 1
            continue
        assert d["version"] == vector["wire_version"], vector["name"]
        if d["type"] == 1:
            got.append(targets_packet(d["seq"], d["t_ms"], [tuple(r[k] for k in wire_spec.RECORD_KEYS)
                                                            for r in d["records"]]))
        else:
            got.append(heartbeat_packet(d["seq"], d["t_ms"], d["status"], d["fps_x10"], d["latency_ms"], d["dropped"]))
    if got != vector["packets"] or errors != vector["errors"]:
        raise AssertionError(f"{vector['name']}: the independent decoder reads {got} with {errors} errors")


def all_vectors() -> list[dict]:
    found = vectors(2) + vectors(1)
    for vector in found:
        check_against_spec(vector)
    return found


def json_text(vector: dict) -> str:
    return json.dumps({k: v for k, v in vector.items() if k != "stream"}, indent=1) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="compare with the files instead of writing them")
    args = ap.parse_args()
    stale = []
    for vector in all_vectors():
        bin_path, json_path = HERE / f"{vector['name']}.bin", HERE / f"{vector['name']}.json"
        if args.check:
            if (not bin_path.exists() or bin_path.read_bytes() != vector["stream"]
                    or not json_path.exists() or json_path.read_text() != json_text(vector)):
                stale.append(vector["name"])
            continue
        bin_path.write_bytes(vector["stream"])
        json_path.write_text(json_text(vector))
        print(f"{bin_path.name}: {len(vector['stream'])} bytes, {len(vector['packets'])} packets, "
              f"{vector['errors']} errors")
    if stale:
        print("out of date: " + ", ".join(stale) + " (run python tests/vectors/generate.py)")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
