"""`edge monitor`: the summary counts every byte that arrived once (decoded, discarded, idle or in
an unfinished frame), whatever the protocols; it stops the same way on --timeout, --count, Ctrl-C
and SIGTERM (the summary, exit 1 when nothing decoded); a --timeout not over 0 is refused."""

from __future__ import annotations

import io
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from edge.cli import main
from edge.errors import ConfigError
from edge.monitor import monitor
from edge.protocol.registry import WIRE_FORMATS
from edge.types import Target

REPO = Path(__file__).resolve().parents[3]
TARGETS = [Target("box", 2, 0.91, (0, 0, 1, 1), None, (1.2, -0.3, 0.15), 1.24, 0.03, "ground_plane", track_id=0)]
SUMMARY = re.compile(r"# (\d+) packets, (\d+) bad \(.*\); (\d+) bytes arrived: (\d+) decoded, (\d+) discarded"
                     r"(?:, (\d+) idle \(empty frames\))?(?:, (\d+) in an unfinished frame)?$")


def _stream(name: str, n: int = 3) -> bytes:
    w = WIRE_FORMATS[name]
    return w.preamble + b"".join(w.encode_targets(i, 100 * i, TARGETS) + w.encode_heartbeat(i, 100 * i, 7, 29.8, 31, 0)
                                 for i in range(n))


class Chunks:
    """Hands out ``data`` in pieces of ``size`` bytes, then nothing; or raises ``then`` when done."""

    def __init__(self, data: bytes, size: int, then=None):
        self.chunks = [data[i:i + size] for i in range(0, len(data), size)]
        self.then = then

    def read(self, n, timeout_s):
        if self.chunks:
            return self.chunks.pop(0)
        if self.then is not None:
            raise self.then
        time.sleep(min(timeout_s, 0.01))
        return b""

    def close(self):
        pass


def _monitor(data: bytes, protocol: str, size: int = 37, then=None, **kw):
    out = io.StringIO()
    rc = monitor("loop://", out, protocol=protocol, link_factory=lambda url, baudrate: Chunks(data, size, then), **kw)
    return rc, out.getvalue().splitlines()


@pytest.mark.parametrize("reader", list(WIRE_FORMATS))
@pytest.mark.parametrize("sender", list(WIRE_FORMATS))
@pytest.mark.parametrize("size", [1, 37, 4096])
def test_every_byte_that_arrived_is_counted_once(sender, reader, size):
    data = b"\x00\xffjunk\r\n" + _stream(sender) + b"tail"
    rc, lines = _monitor(data, reader, size, timeout_s=0.2)
    summary = next(line for line in lines if line.startswith("# ") and "bytes arrived:" in line)
    packets, _bad, arrived, decoded, discarded, idle, pending = (int(g or 0) for g in SUMMARY.match(summary).groups())
    assert arrived == len(data)
    assert decoded + discarded + idle + pending == arrived, summary
    if sender == reader:
        assert packets >= 6 and decoded == len(_stream(sender)) - len(WIRE_FORMATS[sender].preamble)
    else:
        assert packets == 0 and decoded == 0 and rc == 1
        assert any(f"{len(data)} bytes arrived but no {reader} packet" in line for line in lines)


def test_text_read_as_binary_says_the_bytes_wait_in_an_unfinished_frame():
    data = _stream("text")  # no 0x00 in it: nothing ends a binary frame
    rc, lines = _monitor(data, "binary", timeout_s=0.2)
    assert rc == 1
    assert lines[0] == (f"# 0 packets, 0 bad (cobs=0 crc=0 format=0 overflow=0); {len(data)} bytes arrived: "
                        f"0 decoded, 0 discarded, {len(data)} in an unfinished frame")


@pytest.mark.parametrize("how", ["KeyboardInterrupt", "stop", "count", "timeout"])
@pytest.mark.parametrize("decoded", [True, False])
def test_the_exit_code_is_the_same_however_it_stops(how, decoded):
    data = _stream("binary", 1) if decoded else b""
    kw = {"count": {"max_packets": 1, "timeout_s": 0.3}, "timeout": {"timeout_s": 0.2}}.get(how, {})
    then = KeyboardInterrupt() if how == "KeyboardInterrupt" else None
    if how == "stop":  # what the CLI's SIGINT and SIGTERM handlers set
        kw["stop"] = threading.Event()
        threading.Timer(0.2, kw["stop"].set).start()
    rc, lines = _monitor(data, "binary", then=then, **kw)
    assert lines[-1].startswith("# ") and SUMMARY.match(lines[-1])
    assert rc == (0 if decoded else 1)


@pytest.mark.parametrize("timeout", [0.0, -3.0, float("nan"), float("inf")])
def test_monitor_refuses_a_timeout_not_over_zero(timeout):
    with pytest.raises(ConfigError, match="--timeout"):
        monitor("loop://", io.StringIO(), timeout_s=timeout, link_factory=lambda url, baudrate: Chunks(b"", 1))


@pytest.mark.parametrize("timeout", ["-3", "0", "nan", "soon"])
def test_cli_refuses_a_timeout_not_over_zero(timeout, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["monitor", "loop://", "--timeout", timeout])
    assert exc.value.code == 2 and "argument --timeout:" in capsys.readouterr().err


def _listening_monitor():
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "edge", "monitor", "--listen", "127.0.0.1:0", "--names", "a,b,c"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    port = int(re.search(r"listening on 127\.0\.0\.1:(\d+)", line).group(1))
    return proc, socket.create_connection(("127.0.0.1", port))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
@pytest.mark.parametrize("protocol", ["binary", "text"])
def test_a_signal_prints_the_summary_and_exits_as_a_timeout_would(sig, protocol):
    proc, conn = _listening_monitor()
    try:
        # text lines to a binary monitor: nothing decodes; it says so once a few packets' worth came
        conn.sendall(_stream(protocol, 20))
        first = proc.stdout.readline()  # the monitor is in its loop: the signal stops the loop
        assert first.startswith("TARGETS" if protocol == "binary" else "# ")
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=10)
    finally:
        conn.close()
        if proc.poll() is None:
            proc.kill()
    summary = out.splitlines()[-1]
    assert SUMMARY.match(summary), (out, err)
    assert proc.returncode == (0 if protocol == "binary" else 1), err
    assert "Traceback" not in err


def test_a_sigterm_while_the_monitor_still_starts_ends_it_with_its_summary(monkeypatch, capsys):
    # the signal comes while the class names load (the model): the monitor's own handler takes it
    from edge import cli

    monkeypatch.setattr(cli, "_monitor_names", lambda names: os.kill(os.getpid(), signal.SIGTERM) or ())
    got = []
    previous = signal.signal(signal.SIGTERM, lambda *_: got.append("test"))  # without the fix it lands here
    try:
        assert cli.main(["monitor", "loop://", "--timeout", "5"]) == 1  # nothing decoded
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert got == []
    assert "0 packets" in capsys.readouterr().out
