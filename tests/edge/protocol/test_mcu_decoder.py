"""The C receiver in mcu/ decodes the same stream as the independent Python reading of the tables,
and the same inputs as the Python decoder.

Built with the host's ``cc`` (skipped without one) and fed streams of Python-encoded packets of
both wire versions, damaged packets and garbage; through ctypes (tests/mcu_host.py) for the
struct-level checks and a bounded fuzz against the Python Packetizer."""

from __future__ import annotations

import random
import shutil
import subprocess
from pathlib import Path

import pytest
import wire_spec

from edge.protocol.binary import Packetizer, encode_heartbeat, encode_targets, encode_wire_targets
from edge.protocol.packets import WireTarget
from edge.types import Target
from tests import mcu_host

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
        version = rng.choice([1, 2])
        if seq % 7 == 3:
            packet = encode_heartbeat(seq, seq * 33, rng.randrange(16), rng.uniform(0, 60),
                                      rng.uniform(0, 200), seq * 1000, version=version)
        else:
            packet = encode_targets(seq * 250, 2**32 - 500 + seq * 33,
                                    [_random_target(rng) for _ in range(rng.randrange(9))], version=version)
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


@pytest.fixture(scope="module")
def host(tmp_path_factory) -> mcu_host.HostDecoder:
    built = mcu_host.build(tmp_path_factory.mktemp("mcu_host"))
    if built is None:
        pytest.skip("no C compiler (gcc or cc) on this machine: the C decoder is not tested")
    return built


def test_makefile_host_test_passes(tmp_path):
    if shutil.which("make") is None or mcu_host.compiler() is None:
        pytest.skip("make or a C compiler is missing: the mcu/ Makefile's host test is not run")
    run = subprocess.run(["make", "-C", str(MCU), "test", f"BUILD={tmp_path}", f"CC={mcu_host.compiler()}"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "mcu host test: OK" in run.stdout


def _record(i: int) -> WireTarget:
    return WireTarget(i + 1, 2, 200, 1000 + i, -i, 5, 1500 + i, 30, 2, 0)


@pytest.mark.parametrize("version", [1, 2])
def test_too_many_targets_is_reported_as_such(host, version):
    for count, want in ((8, mcu_host.ER_PACKET), (9, -6), (255, -6)):
        packet = encode_wire_targets(5, 6, [_record(i) for i in range(count)], version=version)
        (event,), packets, errors = host.feed(b"\x00" + packet)
        assert event[0] == want, (count, event)
        assert (packets, errors) == ((1, 0) if want == mcu_host.ER_PACKET else (0, 1))
        r, _ = host.decode_into(packet[:-1], bytes(host.packet_size))
        assert r == want


def test_a_rejected_frame_leaves_the_callers_packet_untouched(host):
    pattern = bytes((i * 37 + 11) & 0xFF for i in range(host.packet_size))
    payload = wire_spec.targets_payload([(7, 2, 232, 1200, -300, 150, 1240, 30, 2, 0)])
    for version in (1, 2):
        good = wire_spec.build(1, 9, 99, payload, version=version)[:-1]
        r, after = host.decode_into(good, pattern)
        assert r == mcu_host.ER_PACKET and after != pattern
        # Valid CRCs, wrong contents: each must be refused without a byte of the struct changing.
        for frame, want in (
            (wire_spec.build(3, 9, 99, payload, version=version), -4),  # unknown type
            (wire_spec.build(2, 9, 99, payload, version=version), -5),  # heartbeat of the wrong size
            (wire_spec.build(1, 9, 99, payload + b"\x01", version=version), -5),  # count and length disagree
            (wire_spec.build(1, 9, 99, b"", version=version), -5),  # no count byte
            (wire_spec.build(1, 9, 99, bytes([9]) + bytes(16 * 9), version=version), -6),
            (wire_spec.build(1, 9, 99, payload, version=version, crc_xor=1), -2),
        ):
            r, after = host.decode_into(frame[:-1], pattern)
            assert (r, after) == (want, pattern)
    r, after = host.decode_into(wire_spec.build(1, 9, 99, payload, version=2, length_delta=2)[:-1], pattern)
    assert (r, after) == (-5, pattern)


def test_crc_check_values_in_c(host, tmp_path):
    src = tmp_path / "crc.c"
    src.write_text('#include "edgerange_proto.h"\n#include <stdio.h>\n'
                   'int main(void) { const uint8_t d[] = "123456789";\n'
                   '  printf("%04x %08lx\\n", er_crc16(d, 9), (unsigned long)er_crc32c(d, 9)); return 0; }\n')
    exe = tmp_path / "crc"
    subprocess.run([mcu_host.compiler(), "-std=c99", "-Wall", "-Werror", f"-I{MCU}", "-o", str(exe), str(src),
                    str(MCU / "edgerange_proto.c")], check=True, capture_output=True, timeout=60)
    assert subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout == "29b1 e3069283\n"


def _python_events(stream: bytes) -> tuple[list[tuple], int]:
    py = Packetizer()
    return [mcu_host.python_fields(p) for p in py.feed(stream)], py.errors


def _mutations(rng: random.Random, frame: bytes):
    """A damaged copy of a frame: bit flips, replaced, inserted or deleted bytes (zeros included)."""
    bad = bytearray(frame)
    for _ in range(rng.randint(1, 4)):
        kind, i = rng.randrange(4), rng.randrange(len(bad) or 1)
        if kind == 0 and bad:
            bad[i] ^= 1 << rng.randrange(8)
        elif kind == 1 and bad:
            bad[i] = rng.randrange(256)
        elif kind == 2:
            bad.insert(i, rng.randrange(256))
        elif bad:
            del bad[i]
    return bytes(bad)


def test_c_and_python_decoders_agree_on_every_fuzzed_input(host):
    """A bounded fuzz (CI-sized; benchmarks/fuzz_wire.py runs millions): both decoders get the
    same inputs, and yield the same packets, field by field, and the same number of errors."""
    rng = random.Random(2024)
    frames = []
    for seq in range(40):
        version = 1 + seq % 2
        if seq % 5 == 0:
            frames.append(encode_heartbeat(seq, seq * 7, rng.randrange(16), 30.0, 12.0, seq, version=version))
        else:
            frames.append(encode_targets(seq, seq * 7, [_random_target(rng) for _ in range(rng.randrange(9))],
                                         version=version))
    for _ in range(3000):
        frame = rng.choice(frames)
        stream = _mutations(rng, frame[:-1]) + b"\x00"
        if rng.random() < 0.1:
            stream = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))) + b"\x00"
        events, packets, errors = host.feed(stream)
        c_packets = [e[2:] for e in events if e[0] == mcu_host.ER_PACKET]
        py_packets, py_errors = _python_events(stream)
        assert c_packets == py_packets, stream.hex()
        assert (packets, errors) == (len(py_packets), py_errors), stream.hex()
    # And on one long stream of everything, intact frames included.
    stream = b"".join(rng.choice([f, _mutations(rng, f[:-1]) + b"\x00"]) for f in frames * 20)
    events, packets, errors = host.feed(stream)
    py_packets, py_errors = _python_events(stream)
    assert [e[2:] for e in events if e[0] == mcu_host.ER_PACKET] == py_packets
    assert (packets, errors) == (len(py_packets), py_errors) and packets > 100 and errors > 100


def test_c_decoder_is_clean_under_address_and_undefined_behaviour_sanitizers(tmp_path):
    cc = mcu_host.compiler()
    if cc is None:
        pytest.skip("no C compiler (gcc or cc) on this machine")
    exe = tmp_path / "test_decoder_san"
    build = subprocess.run([cc, "-std=c99", "-O1", "-g", "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
                            "-o", str(exe), str(MCU / "edgerange_proto.c"), str(MCU / "test_decoder.c")],
                           capture_output=True, text=True, timeout=120)
    if build.returncode:
        pytest.skip(f"this compiler cannot build with sanitizers: {build.stderr[-300:]}")
    rng = random.Random(77)
    stream = bytearray()
    for seq in range(400):
        version = 1 + seq % 2
        packet = encode_targets(seq, seq, [_random_target(rng) for _ in range(rng.randrange(12))], version=version)
        stream += packet if rng.random() < 0.5 else _mutations(rng, packet[:-1]) + b"\x00"
        if rng.random() < 0.1:
            stream += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 5000)))  # overflows too
    run = subprocess.run([str(exe)], input=stream.hex().encode(), capture_output=True, timeout=120)
    assert run.returncode == 0 and b"runtime error" not in run.stderr and b"Sanitizer" not in run.stderr, run.stderr[-2000:]
    py = Packetizer()
    packets = py.feed(bytes(stream))
    assert run.stdout.decode().splitlines()[-1] == f"# packets={len(packets)} errors={py.errors}"


def test_c_decoder_on_a_16_bit_int_cpu_matches_the_host(decoder, tmp_path):
    """The receiver built for the ATmega328P (int is 16 bits there) with the undefined-behaviour
    checks trapping (a shift out of int's range, a signed overflow: the program stops) and run in
    simavr decodes the shared vectors and a damaged stream exactly as the host build does."""
    import re

    if shutil.which("avr-gcc") is None or shutil.which("simavr") is None:
        pytest.skip("avr-gcc or simavr not installed (apt-get install gcc-avr avr-libc simavr)")
    from tests.vectors import generate

    rng = random.Random(5)
    stream = bytearray()
    for path in sorted(generate.HERE.glob("*.bin")):
        if "max_targets" not in path.name:  # 4 kB each; the receiver drops them as too many anyway
            stream += path.read_bytes()
    for seq in range(60):
        packet = encode_targets(seq * 999, 2**32 - 40 + seq, [_random_target(rng) for _ in range(rng.randrange(9))],
                                version=1 + seq % 2)
        stream += packet if seq % 3 else _mutations(rng, packet[:-1]) + b"\x00"
    (tmp_path / "stream.h").write_text(
        "#include <avr/pgmspace.h>\nconst uint8_t er_stream[] PROGMEM = {" + ",".join(map(str, stream)) + "};\n"
        f"const uint16_t er_stream_len = {len(stream)};\n")
    elf = tmp_path / "avr_sim_decoder.elf"
    subprocess.run(["avr-gcc", "-mmcu=atmega328p", "-std=c99", "-Os", "-Wall", "-Wextra", "-Werror", f"-I{tmp_path}",
                    "-fsanitize=undefined", "-fsanitize-undefined-trap-on-error",
                    "-o", str(elf), str(MCU / "host" / "avr_sim_decoder.c"), str(MCU / "edgerange_proto.c")],
                   check=True, capture_output=True, timeout=120)
    try:
        sim = subprocess.run(["simavr", "-m", "atmega328p", "-f", "16000000", str(elf)], capture_output=True,
                             text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("the AVR build never finished: an undefined-behaviour check trapped (or it hung)")
    # simavr prints the UART output on stderr, coloured, in pieces of at most 255 characters, each
    # newline of the program shown as '.' (the program prints no other '.').
    avr_lines, piece = [], ""
    for x in re.sub(r"\x1b\[[0-9;]*m", "", sim.stderr).splitlines():
        piece += x
        if piece.endswith("."):
            avr_lines.append(piece[:-1])
            piece = ""
    host = subprocess.run([str(decoder)], input=stream.hex().encode(), capture_output=True, check=True, timeout=30)
    host_lines = host.stdout.decode().splitlines()
    assert avr_lines == host_lines
    assert len([x for x in host_lines if x[0] in "TH"]) > 30 and any(x.startswith("E ") for x in host_lines)
