"""`edge monitor --listen HOST:PORT` and `edge run` with a socket:// link talk to each other;
classes print by name (--names, or the bundled model's)."""

from __future__ import annotations

import socket
import threading
from pathlib import Path

import pytest
import yaml

from drivers.tcp_listen import ListenLink, parse_host_port
from edge import cli
from edge.errors import LinkError

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_edge_run_sends_to_edge_monitor_listening(tmp_path, capsys):
    port = _free_port()
    cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    cfg["source"]["url"] = "sim://greenhouse?period=1&cache=1"
    cfg["link"]["url"] = f"socket://127.0.0.1:{port}"
    cfg["link"]["heartbeat_hz"] = 0.1  # TARGETS packets fill the count, however long the scene takes to render
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(cfg))
    got: dict = {}
    mon = threading.Thread(target=lambda: got.update(rc=cli.main(
        ["monitor", "--listen", f"127.0.0.1:{port}", "--count", "20", "--timeout", "120"])), daemon=True)
    mon.start()
    assert cli.main(["run", "--config", str(path), "--frames", "40"]) == 0
    mon.join(120)
    cap = capsys.readouterr()
    assert got.get("rc") == 0, cap.err
    assert f"# listening on 127.0.0.1:{port}" in cap.err
    lines = [ln for ln in cap.out.splitlines() if not ln.startswith("#")]
    assert len(lines) == 20 and all(ln.startswith(("TARGETS", "HEARTBEAT")) for ln in lines)
    targets = [ln for ln in lines if ln.startswith("TARGETS") and "n=0" not in ln]
    assert targets and " tomato conf=" in targets[0] and "class0" not in targets[0]


def test_listen_link_reads_one_sender_after_another():
    link = ListenLink("127.0.0.1", 0)
    try:
        for payload in (b"first", b"second"):
            c = socket.create_connection(("127.0.0.1", link.port))
            c.sendall(payload)
            data = b""
            for _ in range(50):
                data += link.read(100, 0.1)
                if data == payload:
                    break
            assert data == payload
            c.close()
            for _ in range(20):  # the close is seen, and the link waits for the next sender
                if link.read(100, 0.05) == b"" and link._conn is None:
                    break
    finally:
        link.close()


def test_names_option_and_bad_listen_addresses(capsys):
    assert cli._monitor_names("tomato, label,box") == ("tomato", "label", "box")
    assert cli._monitor_names(None) == ("tomato", "label", "box")  # the bundled model's
    assert parse_host_port("[::1]:5760") == ("::1", 5760) and parse_host_port(":5760") == ("0.0.0.0", 5760)
    with pytest.raises(LinkError, match="HOST:PORT"):
        parse_host_port("localhost")
    assert cli.main(["monitor"]) == 2
    assert "--listen HOST:PORT" in capsys.readouterr().err
    assert cli.main(["monitor", "--listen", "127.0.0.1:99999"]) == 2
