"""The shared wire vectors of tests/vectors/: on disk as the Python encoder makes them, and read
field by field, with the expected number of dropped frames, by the Python decoder and by the C
receiver of mcu/ (built for the host; skipped without a C compiler)."""

from __future__ import annotations

import json

import pytest

from edge.protocol.binary import Packetizer
from edge.protocol.packets import TargetsPacket
from tests import mcu_host
from tests.vectors import generate

VECTORS = sorted(p.stem for p in generate.HERE.glob("*.json"))


def _load(name: str) -> tuple[bytes, dict]:
    return (generate.HERE / f"{name}.bin").read_bytes(), json.loads((generate.HERE / f"{name}.json").read_text())


def test_the_files_are_what_the_encoder_makes():
    made = {v["name"]: v for v in generate.all_vectors()}
    assert sorted(made) == VECTORS and len(VECTORS) == 16
    for name in VECTORS:
        stream, expected = _load(name)
        assert stream == made[name]["stream"], name
        assert (generate.HERE / f"{name}.json").read_text() == generate.json_text(made[name]), name


def _python_packet(p) -> dict:
    if isinstance(p, TargetsPacket):
        return generate.targets_packet(p.seq, p.t_ms, [
            (t.track_id, t.class_id, t.confidence_u8, t.x_mm, t.y_mm, t.z_mm,
             0xFFFF if t.range_mm is None else t.range_mm, 0xFFFF if t.sigma_mm is None else t.sigma_mm,
             t.method_code, t.flags) for t in p.targets])
    return generate.heartbeat_packet(p.seq, p.t_ms, p.status, p.fps_x10, p.latency_ms, p.dropped_frames)


@pytest.mark.parametrize("name", VECTORS)
def test_python_decoder_reads_every_vector(name):
    stream, expected = _load(name)
    for chunk in (len(stream), 1, 7):  # whole, byte by byte, in odd pieces
        pk = Packetizer()
        got = [p for i in range(0, len(stream), chunk) for p in pk.feed(stream[i:i + chunk])]
        assert [_python_packet(p) for p in got] == expected["packets"]
        assert pk.errors == expected["errors"]


def _c_packet(event: tuple) -> tuple[int, dict]:
    version, ptype, seq, t_ms, *rest = event[1:]
    if ptype == 1:
        count, fields = rest[0], rest[1:]
        return version, generate.targets_packet(seq, t_ms, [tuple(fields[10 * i:10 * i + 10]) for i in range(count)])
    return version, generate.heartbeat_packet(seq, t_ms, *rest)


@pytest.fixture(scope="module", params=[8, 255], ids=["ER_MAX_TARGETS=8", "ER_MAX_TARGETS=255"])
def c_decoder(request, tmp_path_factory):
    built = mcu_host.build(tmp_path_factory.mktemp(f"vectors{request.param}"),
                           defines=[f"ER_MAX_TARGETS={request.param}"])
    if built is None:
        pytest.skip("no C compiler (gcc or cc): the C receiver is not checked against the vectors")
    return request.param, built


@pytest.mark.parametrize("name", VECTORS)
def test_c_decoder_reads_every_vector(c_decoder, name):
    max_targets, host = c_decoder
    stream, expected = _load(name)
    events, packets, errors = host.feed(stream)
    got = [_c_packet(e) for e in events if e[0] == mcu_host.ER_PACKET]
    assert all(version == expected["wire_version"] for version, _ in got)
    if expected["min_er_max_targets"] <= max_targets:
        assert [p for _, p in got] == expected["packets"]
        assert (packets, errors) == (len(expected["packets"]), expected["errors"])
    else:
        # Too many records for this build: the packet is dropped, named as such, nothing else.
        assert got == [] and [e[0] for e in events] == [-6] and (packets, errors) == (0, 1)
