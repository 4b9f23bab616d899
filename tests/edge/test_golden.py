"""Golden end-to-end runs: recorded simulator frames through the bundled model, ranging, tracking
and the encoder, compared with the JSON targets and wire bytes kept in ``tests/golden/``.

The tracker's filter weighs frames by the time between them, so the frames are stamped on the
scene's clock (seq / 15 s, as the simulator renders them at ``fps=0``) instead of the wall clock of
their rendering: the outputs are a function of the frames alone.

A refactor that changes any output fails here loudly. When an output changes on purpose (a new
model, a ranging fix), regenerate the files and review the diff::

    EDGE_REGEN_GOLDEN=1 python -m pytest tests/edge/test_golden.py

The wire bytes are the unstuffed bodies of every TARGETS packet as a TCP peer received them, with
``seq`` and ``t_ms`` zeroed (heartbeats on wall time take sequence numbers between frames) and the CRC checked and dropped
(the header keeps its version byte and, in v2, the body length); text lines
lose them and the checksum over them. Numbers are
compared with the slack that int8 kernels of another CPU may need (a confidence step, a
millimetre, a hundredth of a pixel); counts, classes, track ids, methods, statuses and flags must
match exactly.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import struct
from pathlib import Path

import pytest
import yaml

from drivers.source import ThreadedSource
from edge import cli
from tests.edge.protocol import wire_spec
from tests.tcp_peer import TcpPeer

REPO = Path(__file__).resolve().parents[2]
GOLDEN = REPO / "tests" / "golden"
MODEL = REPO / "detectors" / "models" / "edgerange-n.onnx"
REGEN = os.environ.get("EDGE_REGEN_GOLDEN") == "1"

# name -> (source URL, ranging overrides, link protocol, frames)
SCENARIOS = {
    "greenhouse_known_size": ("sim://greenhouse?fps=0&seed=2", {}, "binary", 8),
    "warehouse_ground_plane": ("sim://warehouse?fps=0&seed=4", {}, "binary", 8),
    "greenhouse_stereo": ("sim://greenhouse?stereo=0.06&fps=0&seed=2",
                          {"tomato": {"method": "stereo"}}, "binary", 5),
    "warehouse_text": ("sim://warehouse?fps=0&seed=7", {}, "text", 5),
}


def _model_sha() -> str:
    return hashlib.sha256(MODEL.read_bytes()).hexdigest()[:16]


SCENE_FRAME_NS = round(1e9 / 15)  # the simulator's clock at fps=0


def _stamp_on_the_scene_clock(monkeypatch) -> None:
    """Frames stamped ``seq / 15`` s after a base a second before the first one was grabbed (so
    that every stamp lies in the past, as a capture time does)."""
    make_frame = ThreadedSource._make_frame
    base: list[int] = []

    def stamped(self, image, extras):
        frame = make_frame(self, image, extras)
        if not base:
            base.append(frame.t_mono_ns - 1_000_000_000)
        return dataclasses.replace(frame, t_mono_ns=base[0] + frame.seq * SCENE_FRAME_NS)

    monkeypatch.setattr(ThreadedSource, "_make_frame", stamped)


def _run(tmp_path: Path, capsys, monkeypatch, name: str) -> dict:
    url, ranging, protocol, frames = SCENARIOS[name]
    _stamp_on_the_scene_clock(monkeypatch)
    cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    cfg["source"]["url"] = url
    cfg["camera"]["intrinsics"] = str(REPO / "config" / "sim_camera.yaml")
    for cls, override in ranging.items():
        cfg["ranging"][cls] = override
    cfg["pipeline"]["overlap"] = False  # every frame in order: the outputs are a function of the frames
    peer = TcpPeer()
    cfg["link"]["url"] = f"socket://127.0.0.1:{peer.port}"
    cfg["link"]["protocol"] = protocol
    cfg["link"]["heartbeat_hz"] = 0.5
    # on a loaded CPU a packet can wait for the connection or the writer longer than the default
    # 0.5 s and be dropped as stale (tests/drivers test that); here every frame's packet counts
    cfg["link"]["max_age_s"] = 60.0
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    try:
        rc = cli.main(["run", "--config", str(path), "--frames", str(frames), "--json"])
    finally:
        peer.wait_closed(5.0)
        peer.stop()
    assert rc == 0
    lines = []
    for line in capsys.readouterr().out.splitlines():
        obj = json.loads(line)
        obj.pop("t_ms")
        obj.pop("seq")  # heartbeats, sent on wall time, take numbers between frames
        lines.append(obj)
    assert len(lines) == frames
    wire = []
    if protocol == "binary":
        for frame in wire_spec.split_frames(peer.received()):
            body = wire_spec.body_of(frame + b"\x00")  # checks the CRC
            if body[1] != 1:
                continue  # heartbeats carry wall-clock rates
            crc_len = wire_spec.LAYOUT[body[0]][1]
            wire.append((body[:2] + b"\x00" * 6 + body[8:-crc_len]).hex())
    else:
        for text in peer.received().decode("ascii").splitlines():
            fields = text.split("*")[0].split(",")  # the checksum covers t_ms: dropped with it
            if fields[0] != "$EDGT":
                continue
            fields[1] = fields[2] = ""
            wire.append(",".join(fields))
    return {"model_sha256_16": _model_sha(), "url": url, "protocol": protocol, "frames": lines, "wire": wire}


def _close(a, b, path: str) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{path}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{path}: {len(a)} items != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        tol = 0.006 if path.endswith("confidence") else 2e-3 if "_m" in path else 0.02
        assert a is not None and b is not None and abs(a - b) <= tol, f"{path}: {a} != {b}"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def _records(hex_body: str) -> tuple[tuple, list[tuple]]:
    body = bytes.fromhex(hex_body)
    head_len = wire_spec.LAYOUT[body[0]][0]
    header = struct.unpack_from(wire_spec.HEADER_FMT, body, 0) + (body[8:head_len].hex(),)
    count = body[head_len]
    recs = [struct.unpack_from(wire_spec.RECORD_FMT, body, head_len + 1 + 16 * i) for i in range(count)]
    return header, recs


def _wire_close(got: list[str], want: list[str], protocol: str) -> None:
    assert len(got) == len(want), f"wire: {len(got)} TARGETS packets != {len(want)}"
    for i, (g, w) in enumerate(zip(got, want)):
        if g == w:
            continue
        if protocol == "binary":
            (gh, gr), (wh, wr) = _records(g), _records(w)
            assert gh == wh and len(gr) == len(wr), f"wire[{i}]: header {gh} != {wh} or count"
            for j, (a, b) in enumerate(zip(gr, wr)):
                for key, x, y in zip(wire_spec.RECORD_KEYS, a, b):
                    slack = 2 if key in ("conf_u8", "x_mm", "y_mm", "z_mm", "range_mm", "sigma_mm") else 0
                    assert abs(x - y) <= slack, f"wire[{i}].records[{j}].{key}: {x} != {y}"
        else:
            gf, wf = g.split(","), w.split(",")
            assert len(gf) == len(wf), f"wire[{i}]: {g!r} != {w!r}"
            for a, b in zip(gf, wf):
                if a.lstrip("-").isdigit() and b.lstrip("-").isdigit():
                    assert abs(int(a) - int(b)) <= 2, f"wire[{i}]: {g!r} != {w!r}"
                else:
                    assert a == b, f"wire[{i}]: {g!r} != {w!r}"


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_outputs_match_the_golden_files(tmp_path, capsys, monkeypatch, name):
    got = _run(tmp_path, capsys, monkeypatch, name)
    path = GOLDEN / f"{name}.json"
    if REGEN:
        GOLDEN.mkdir(exist_ok=True)
        path.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        return
    assert path.exists(), f"{path} is missing: run with EDGE_REGEN_GOLDEN=1 and review it"
    want = json.loads(path.read_text())
    assert got["model_sha256_16"] == want["model_sha256_16"], (
        "the bundled model changed: regenerate the golden files (EDGE_REGEN_GOLDEN=1) and review the diff")
    assert sum(len(f["targets"]) for f in want["frames"]) > 0, "a golden run without targets proves nothing"
    _close(got["frames"], want["frames"], "frames")
    _wire_close(got["wire"], want["wire"], want["protocol"])
