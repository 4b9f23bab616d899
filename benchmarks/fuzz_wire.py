"""Corrupt frames against both binary decoders: how many damaged frames are accepted with
changed contents (the MCU would act on wrong data), for wire versions 1 and 2.

    python benchmarks/fuzz_wire.py [--frames 4] [--edits 10000000] [--versions 1,2] [--decoders python,c] [--seed 1]

Frames: real TARGETS packets recorded by the golden runs (tests/golden/*.json: the bundled model
on simulator scenes), re-encoded in each wire version. Inputs, the same for both decoders:
every 1-bit and every 2-bit flip of each frame, and ``--edits`` random edits (1 to 4 of: flip a
bit, replace a byte, insert a byte, delete a byte; a zero byte that appears splits the frame
as it would on the wire). Each input is fed, with its 0x00 delimiter, to a fresh stream decoder:
the Python Packetizer and the C receiver of mcu/ (built for the host with gcc, called through
ctypes; skipped without a compiler).

Printed per version, kind of input and decoder: inputs tried, packets accepted with changed
contents (must be 0 for v2), packets accepted unchanged, crashes (an exception other than
ProtocolError in Python; a crash of the C decoder ends the run), and the time taken.
"""

from __future__ import annotations

import argparse
import itertools
import json
import random
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge.protocol.binary import Packetizer, decode_packet, encode_wire_targets  # noqa: E402
from edge.protocol.packets import WireTarget  # noqa: E402
from tests import mcu_host  # noqa: E402

CHUNK = 20000


def recorded_records() -> list[list[WireTarget]]:
    """The records of every TARGETS packet kept in the binary golden files."""
    out = []
    for path in sorted((REPO / "tests" / "golden").glob("*.json")):
        golden = json.loads(path.read_text())
        if golden["protocol"] != "binary":
            continue
        for hex_body in golden["wire"]:
            body = bytes.fromhex(hex_body)  # header and payload; the CRC is not kept
            payload = body[{1: 8, 2: 10}[body[0]]:]
            records = []
            for i in range(payload[0]):
                r = payload[1 + 16 * i: 17 + 16 * i]
                rng_mm, sig_mm = int.from_bytes(r[10:12], "little"), int.from_bytes(r[12:14], "little")
                records.append(WireTarget(
                    int.from_bytes(r[0:2], "little"), r[2], r[3],
                    *(int.from_bytes(r[k:k + 2], "little", signed=True) for k in (4, 6, 8)),
                    None if rng_mm == 0xFFFF else rng_mm, None if sig_mm == 0xFFFF else sig_mm,
                    r[14], r[15]))
            out.append(records)
    return out


def bit_flips(frame: bytes, nbits: int):
    bits = len(frame) * 8
    for combo in itertools.combinations(range(bits), nbits):
        bad = bytearray(frame)
        for b in combo:
            bad[b >> 3] ^= 1 << (b & 7)
        yield bytes(bad)


def random_edits(frame: bytes, n: int, rng: random.Random):
    for _ in range(n):
        bad = bytearray(frame)
        for _ in range(rng.randint(1, 4)):
            kind = rng.randrange(4)
            i = rng.randrange(len(bad)) if bad else 0
            if kind == 0 and bad:
                bad[i] ^= 1 << rng.randrange(8)
            elif kind == 1 and bad:
                bad[i] = (bad[i] + rng.randrange(1, 256)) & 0xFF
            elif kind == 2:
                bad.insert(i, rng.randrange(256))
            elif bad:
                del bad[i]
        yield bytes(bad)


class Tally:
    def __init__(self) -> None:
        self.inputs = self.changed = self.same = self.crashes = 0
        self.seconds = 0.0


def python_chunk(chunk: list[bytes], ref, tally: Tally) -> None:
    t0 = time.perf_counter()
    for data in chunk:
        try:
            for packet in Packetizer().feed(data + b"\x00"):
                if packet == ref:
                    tally.same += 1
                else:
                    tally.changed += 1
        except Exception:  # noqa: BLE001 - counting anything but ProtocolError (caught inside) as a crash
            tally.crashes += 1
    tally.inputs += len(chunk)
    tally.seconds += time.perf_counter() - t0


def c_chunk(host, chunk: list[bytes], frame: bytes, tally: Tally) -> None:
    t0 = time.perf_counter()
    inputs, same, changed, _ = host.fuzz(chunk, frame)
    tally.inputs += inputs
    tally.same += same
    tally.changed += changed
    tally.seconds += time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=4, help="recorded frames whose every 1- and 2-bit flip is tried")
    ap.add_argument("--edits", type=int, default=10_000_000, help="random edits, spread over all recorded frames")
    ap.add_argument("--versions", default="1,2")
    ap.add_argument("--decoders", default="python,c", help="python, c or both")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    versions = [int(v) for v in args.versions.split(",")]
    decoders = set(args.decoders.split(","))
    if not decoders or decoders - {"python", "c"}:
        ap.error(f"--decoders: python, c or python,c, not {args.decoders!r}")

    records = recorded_records()
    # The flip sets use frames of several sizes: the --frames records spread over the recording.
    step = max(1, len(records) // max(1, args.frames))
    flip_records = sorted(records, key=len)[::step][: args.frames]
    with tempfile.TemporaryDirectory() as tmp:
        host = mcu_host.build(Path(tmp)) if "c" in decoders else None
        if host is None and "c" in decoders:
            print("C decoder: no C compiler (gcc/cc): only the Python decoder is fuzzed")
        print(f"recorded frames: {len(records)} TARGETS packets from tests/golden "
              f"({min(map(len, records))}..{max(map(len, records))} targets); "
              f"{len(flip_records)} of them for the exhaustive flips")
        print(f"{'version':>7} {'inputs':>12} {'decoder':>7} {'tried':>10} {'changed':>8} {'same':>9} "
              f"{'crashes':>7} {'seconds':>8}")
        for version in versions:
            frames = [encode_wire_targets(1000 + i, 66 * i, r, version=version)[:-1]
                      for i, r in enumerate(records)]
            flip_frames = [encode_wire_targets(1000 + i, 66 * i, r, version=version)[:-1]
                           for i, r in enumerate(flip_records)]
            rng = random.Random(args.seed)
            per_frame = args.edits // len(frames)
            jobs = [("1-bit", [(f, bit_flips(f, 1)) for f in flip_frames]),
                    ("2-bit", [(f, bit_flips(f, 2)) for f in flip_frames]),
                    ("edits", [(f, random_edits(f, per_frame + (i < args.edits % len(frames)), rng))
                               for i, f in enumerate(frames)])]
            for kind, sources in jobs:
                py, c = Tally(), Tally()
                for frame, gen in sources:
                    ref = decode_packet(frame)
                    while True:
                        chunk = list(itertools.islice(gen, CHUNK))
                        if not chunk:
                            break
                        if "python" in decoders:
                            python_chunk(chunk, ref, py)
                        if host is not None:
                            c_chunk(host, chunk, frame, c)
                for name, t in (("python", py), ("c", c)):
                    if (name == "c" and host is None) or name not in decoders:
                        continue
                    print(f"{'v%d' % version:>7} {kind:>12} {name:>7} {t.inputs:>10} {t.changed:>8} "
                          f"{t.same:>9} {t.crashes:>7} {t.seconds:>8.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
