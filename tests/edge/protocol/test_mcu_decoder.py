"""The C receiver in mcu/ decodes the same stream as the independent Python reading of the table.

Built with the host's ``cc`` (skipped without one) and fed a stream of Python-encoded packets,
damaged packets and garbage."""

from __future__ import annotations

import random
import shutil
import subprocess
from pathlib import Path

import pytest
import wire_spec

from edge.protocol.binary import Packetizer, encode_heartbeat, encode_targets
from edge.types import Target

MCU = Path(__file__).resolve().parents[3] / "mcu"


@pytest.fixture(scope="module")
def decoder(tmp_path_factory) -> Path:
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (cc) on this machine")
    exe = tmp_path_factory.mktemp("mcu") / "test_decoder"
    subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic",
                    "-o", str(exe), str(MCU / "edgerange_proto.c"), str(MCU / "test_decoder.c")],
                   check=True, capture_output=True, timeout=60)
    return exe


def _expected_line(packet: bytes) -> str:
    d = wire_spec.decode(packet)
    if d["type"] == 2:
        return "H {seq} {t_ms} {status} {fps_x10} {latency_ms} {dropped}".format(**d)
    fields = [str(v) for r in d["records"] for v in (r[k] for k in wire_spec.RECORD_KEYS)]
    return " ".join(["T", str(d["seq"]), str(d["t_ms"]), str(d["count"])] + fields)


def _random_target(rng: random.Random) -> Target:
    known = rng.random() < 0.8
    return Target("o", rng.randrange(256), rng.random(), (0, 0, 1, 1), None,
                  tuple(rng.uniform(-40, 40) for _ in range(3)) if known else None,
                  rng.uniform(0, 70) if known else None, rng.choice([None, 0.05]),
                  rng.choice(list(wire_spec.METHODS)), track_id=rng.randrange(65536),
                  flags=rng.randrange(4))


def test_c_decoder_matches_the_spec(decoder):
    rng = random.Random(12)
    stream = bytearray(b"\x00")
    expected = []
    for seq in range(300):
        if seq % 7 == 3:
            packet = encode_heartbeat(seq, seq * 33, rng.randrange(16), rng.uniform(0, 60),
                                      rng.uniform(0, 200), seq * 1000)
        else:
            packet = encode_targets(seq * 250, 2**32 - 500 + seq * 33,
                                    [_random_target(rng) for _ in range(rng.randrange(9))])
        if rng.random() < 0.2:
            bad = bytearray(packet[:-1])
            i = rng.randrange(len(bad))
            bad[i] = (bad[i] + rng.randrange(1, 256)) % 256
            stream += bytes(bad) + b"\x00"
        else:
            stream += packet
            expected.append(_expected_line(packet))
        if rng.random() < 0.05:
            stream += bytes(rng.randrange(1, 256) for _ in range(rng.randrange(1, 400))) + b"\x00"
    run = subprocess.run([str(decoder)], input=stream.hex().encode(), capture_output=True,
                         check=True, timeout=30)
    lines = run.stdout.decode().splitlines()
    packets = [x for x in lines if x[0] in "TH"]
    errors = [x for x in lines if x.startswith("E ")]
    assert packets == expected
    py = Packetizer()
    py.feed(bytes(stream))
    assert len(errors) == py.errors > 0
    assert lines[-1] == f"# packets={len(expected)} errors={py.errors}"
