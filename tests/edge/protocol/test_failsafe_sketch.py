"""The reference sketch of mcu/examples/failsafe, built for the host (its HAL replays a recorded
stream on a simulated 1 ms clock), against streams with gaps, garbage, corrupted and repeated
frames and an unhealthy heartbeat: the motor-enable line is high only within the timeout of the
last fresh packet while the last heartbeat was healthy, and drops exactly when that stops. The
packets that count are the ones the Python decoder accepts from the same bytes. The AVR build
compiles where avr-gcc is installed, and prints its flash and RAM use."""

from __future__ import annotations

import random
import shutil
import subprocess
from pathlib import Path

import pytest

from edge.protocol.binary import Packetizer, encode_heartbeat, encode_targets
from edge.protocol.packets import HeartbeatPacket
from edge.types import Target
from tests.vectors import generate

SKETCH = Path(__file__).resolve().parents[3] / "mcu" / "examples" / "failsafe"
TIMEOUT_MS = 250
BYTES_PER_MS = 11  # 115200 baud
HEALTHY = 0x000F
CAMERA_DOWN = 0x000E


@pytest.fixture(scope="module")
def sketch(tmp_path_factory) -> Path:
    cxx = shutil.which("g++") or shutil.which("c++")
    cc = shutil.which("gcc") or shutil.which("cc")
    if cxx is None or cc is None or shutil.which("make") is None:
        pytest.skip("no C/C++ compiler or make: the sketch's host build is not tested")
    build = tmp_path_factory.mktemp("sketch")
    run = subprocess.run(["make", "-C", str(SKETCH), "host", f"BUILD={build}", f"CC={cc}", f"CXX={cxx}",
                          f"FAILSAFE_TIMEOUT_MS={TIMEOUT_MS}"], capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stdout + run.stderr
    return build / "failsafe_host"


class Wire:
    """Bytes put on a 115200-baud wire: each chunk starts when the wire is free, BYTES_PER_MS a ms."""

    def __init__(self) -> None:
        self.lines: list[tuple[int, bytes]] = []
        self.free_ms = 0

    def send(self, t_ms: int, data: bytes) -> None:
        t = max(t_ms, self.free_ms)
        for i in range(0, len(data), BYTES_PER_MS):
            self.lines.append((t, data[i:i + BYTES_PER_MS]))
            t += 1
        self.free_ms = t

    def script(self, end_ms: int) -> str:
        return "".join(f"{t} {d.hex()}\n" for t, d in self.lines) + f"END {end_ms}\n"


def _target(rng: random.Random) -> Target:
    r = rng.uniform(0.3, 8.0)
    return Target("obj", rng.randrange(3), 0.8, (0, 0, 1, 1), None, (r, 0.0, 0.0), r, 0.05, "known_size",
                  track_id=rng.randrange(1, 50))


def _run(sketch: Path, wire: Wire, end_ms: int) -> list[str]:
    run = subprocess.run([str(sketch)], input=wire.script(end_ms), capture_output=True, text=True,
                         timeout=120, check=True)
    return run.stdout.splitlines()


def _good_packets(wire: Wire) -> list[tuple[int, object]]:
    """(arrival ms, packet) of every packet the Python decoder accepts, in order."""
    pk, out = Packetizer(), []
    for t, data in wire.lines:
        out += [(t, p) for p in pk.feed(data)]
    return out


def _expected_motor(good: list[tuple[int, object]], end_ms: int) -> list[tuple[int, int]]:
    """The failsafe rule of mcu/examples/failsafe/failsafe.h, ms by ms: (time, level) changes."""
    changes, level, i = [], None, 0
    have_fresh, last_fresh, last_seq, healthy = False, 0, None, False
    for now in range(end_ms + 1):
        while i < len(good) and good[i][0] <= now:
            _, p = good[i]
            i += 1
            fresh = not have_fresh or p.seq != last_seq
            last_seq = p.seq
            if fresh:
                have_fresh, last_fresh = True, now
                if isinstance(p, HeartbeatPacket):
                    healthy = (p.status & 3) == 3
        alive = have_fresh and now - last_fresh < TIMEOUT_MS
        if not alive:
            healthy = False
        on = int(alive and healthy)
        if on != level:
            changes.append((now, on))
            level = on
    return changes


def _motor(lines: list[str]) -> list[tuple[int, int]]:
    return [(int(t), int(v)) for t, kind, v in (x.split()[:3] for x in lines if " MOTOR " in x)]


def _scenario(rng: random.Random) -> tuple[Wire, int, dict]:
    """30 fps TARGETS and 2 Hz heartbeats for 8 s, with the faults at known times."""
    wire, seq, marks = Wire(), 0, {}
    end_ms = 8000
    repeated = None
    for t in range(0, end_ms - 300, 33):
        if 1000 <= t < 1400:
            continue  # a gap: nothing on the wire for 400 ms
        if 2000 <= t < 2200:
            continue  # a gap shorter than the timeout
        if 2600 <= t < 3000:
            wire.send(t, bytes(rng.randrange(1, 256) for _ in range(30)) + b"\x00")  # garbage only
            continue
        if t % 500 < 33:
            status = CAMERA_DOWN if 4000 <= t < 4600 else HEALTHY
            wire.send(t, encode_heartbeat(seq, t, status, 30.0, 20.0, 0))
            if status == CAMERA_DOWN:
                marks.setdefault("camera_down_sent", t)
            seq += 1
        packet = encode_targets(seq, t, [_target(rng) for _ in range(rng.randrange(4))])
        if 5000 <= t < 5400:
            bad = bytearray(packet)
            i = rng.randrange(len(bad) - 1)
            bad[i] ^= 1 << rng.randrange(8)
            wire.send(t, bytes(bad))  # every frame corrupted for 400 ms
        elif 6000 <= t < 6400:
            repeated = repeated or packet
            wire.send(t, repeated)  # the same packet over and over: not fresh
        else:
            wire.send(t, packet)
        seq = (seq + 1) & 0xFFFF
    return wire, end_ms, marks


def test_motor_line_follows_the_failsafe_rule(sketch):
    for seed in range(3):
        rng = random.Random(seed)
        wire, end_ms, marks = _scenario(rng)
        lines = _run(sketch, wire, end_ms)
        good = _good_packets(wire)
        motor = _motor(lines)
        assert motor == _expected_motor(good, end_ms)
        # The headline property, directly: high only within TIMEOUT_MS of the last good packet,
        # and never between an unhealthy heartbeat and the next healthy one.
        arrivals = [t for t, _ in good]
        level, k = 0, 0
        changes = dict(motor)
        for now in range(end_ms + 1):
            level = changes.get(now, level)
            while k < len(arrivals) and arrivals[k] <= now:
                k += 1
            if level:
                assert k and now - arrivals[k - 1] < TIMEOUT_MS, (seed, now)
        # Each fault dropped the line (gap, garbage, corruption, repeats, camera down), and it came
        # back after each.
        drops = [t for t, v in motor if v == 0 and t > 0]
        for start in (1000, 2600, 5000, 6000):
            assert any(start < t <= start + TIMEOUT_MS + 40 for t in drops), (seed, start, drops)
        camera_down_arrival = min(t for t, p in good if isinstance(p, HeartbeatPacket) and p.status == CAMERA_DOWN)
        assert camera_down_arrival in drops and camera_down_arrival >= marks["camera_down_sent"]
        assert len([v for _, v in motor if v == 1]) >= 5
        # The 200 ms gap is shorter than the timeout: the line stays high through it.
        assert not any(2000 < t < 2200 + TIMEOUT_MS and v == 0 for t, v in motor)


def test_nearest_target_per_class(sketch):
    wire = Wire()
    wire.send(0, encode_heartbeat(0, 0, HEALTHY, 30.0, 20.0, 0))
    mk = lambda cls, r, tid: Target("o", cls, 0.9, (0, 0, 1, 1), None, (r, 0.0, 0.0), r, 0.05, "known_size",  # noqa: E731
                                    track_id=tid)
    wire.send(10, encode_targets(1, 10, [mk(0, 3.0, 1), mk(0, 1.5, 2), mk(1, 2.0, 3), mk(2, 9.0, 4), mk(0, 2.0, 5),
                                         Target("o", 1, 0.9, (0, 0, 1, 1), method="known_size", track_id=6),
                                         mk(200, 0.5, 7)]))
    lines = _run(sketch, wire, 100)
    nearest = [x.split()[2:] for x in lines if " NEAREST " in x]
    assert nearest == [["0", "2", "1500"], ["1", "3", "2000"], ["2", "4", "9000"]]


@pytest.mark.parametrize("name", sorted(p.stem for p in generate.HERE.glob("*.json")))
def test_sketch_decodes_the_shared_vectors(sketch, name):
    import json

    expected = json.loads((generate.HERE / f"{name}.json").read_text())
    wire = Wire()
    wire.send(0, (generate.HERE / f"{name}.bin").read_bytes())
    lines = _run(sketch, wire, wire.free_ms + 1)
    got = []
    for x in lines:
        f = x.split()
        if f[1] == "T":
            seq, t_ms, count, *rest = map(int, f[2:])
            got.append(generate.targets_packet(seq, t_ms, [tuple(rest[10 * i:10 * i + 10]) for i in range(count)]))
        elif f[1] == "H":
            got.append(generate.heartbeat_packet(*map(int, f[2:])))
    if expected["min_er_max_targets"] <= 8:  # the sketch keeps the receiver's default ER_MAX_TARGETS
        assert got == expected["packets"]
    else:
        assert got == []


def test_avr_build_compiles_and_prints_its_size(tmp_path):
    if shutil.which("avr-g++") is None or shutil.which("avr-gcc") is None:
        pytest.skip("avr-gcc/avr-g++ not installed (apt-get install gcc-avr avr-libc): AVR build not checked")
    run = subprocess.run(["make", "-C", str(SKETCH), "avr", f"BUILD={tmp_path}"], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    print(run.stdout[run.stdout.find("AVR Memory Usage"):])
    flash = int(run.stdout.split("Program:")[1].split()[0])
    ram = int(run.stdout.split("Data:")[1].split()[0])
    assert 0 < flash <= 32768 - 512 and 0 < ram <= 2048 - 256  # fits an ATmega328P with a bootloader and stack
