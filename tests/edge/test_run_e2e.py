"""`edge run` end to end: the simulator, a real ONNX model run by onnxruntime, mono ranging, and
the binary packets read by a TCP peer over socket:// and decoded by the independent decoder
written from the wire table; the --json lines must describe the same packets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from edge import cli
from tests.detectors.onnx_builders import build_random_conv_yolo
from tests.edge.protocol import wire_spec
from tests.sim_run import sim_run_config, write_config
from tests.tcp_peer import TcpPeer

REPO = Path(__file__).resolve().parents[2]
METHODS = {"none": 0, "known_size": 1, "ground_plane": 2, "row_curve": 3, "stereo": 4, "depth_map": 5, "pnp": 6, "fused": 7}


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "random.onnx"
    build_random_conv_yolo(path, input_hw=(320, 320), nc=3, seed=1, names=["tomato", "label", "box"], score_bias=0.0)
    return path


def test_edge_run_sends_what_it_prints(tmp_path, capsys, model):
    peer = TcpPeer()
    cfg = sim_run_config("sim://warehouse?fps=0&seed=4", model, f"socket://127.0.0.1:{peer.port}")
    cfg["link"]["heartbeat_hz"] = 20.0
    path = write_config(tmp_path, cfg)
    try:
        rc = cli.main(["run", "--config", str(path), "--frames", "6", "--json"])
    finally:
        peer.wait_closed(5.0)  # edge closed the link on its way out: everything sent has arrived
        peer.stop()
    assert rc == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(lines) == 6
    packets = [wire_spec.decode(f + b"\x00") for f in wire_spec.split_frames(peer.received())]
    targets = {p["seq"]: p for p in packets if p["type"] == 1}
    assert any(p["type"] == 2 for p in packets)  # heartbeats too
    seqs = [p["seq"] for p in packets]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    n_ranged = 0
    for line in lines:
        assert set(line) == {"seq", "t_ms", "source", "targets"} and line["source"].startswith("sim://warehouse")
        pkt = targets[line["seq"]]  # every printed frame went out as its own TARGETS packet
        assert pkt["t_ms"] == line["t_ms"]
        assert pkt["count"] == min(len(line["targets"]), 8)
        ranges = [t["range_m"] for t in line["targets"]]
        known = [r for r in ranges if r is not None]
        assert known == sorted(known) and ranges[: len(known)] == known  # nearest first, unknown last
        for t, rec in zip(line["targets"], pkt["records"]):
            assert set(t) == {"track_id", "class", "class_id", "confidence", "box_xyxy", "xyz_cam_m", "xyz_robot_m",
                              "range_m", "sigma_m", "method", "status"}
            assert rec["class_id"] == t["class_id"] and rec["method"] == METHODS[t["method"]]
            assert rec["conf_u8"] == pytest.approx(t["confidence"] * 255, abs=0.6)
            if t["range_m"] is None:
                assert rec["range_mm"] == 0xFFFF and (rec["x_mm"], rec["y_mm"], rec["z_mm"]) == (0, 0, 0)
                assert t["status"] != "ok"
            else:
                n_ranged += 1
                assert rec["range_mm"] == pytest.approx(t["range_m"] * 1000, abs=1.0)
                np.testing.assert_allclose([rec["x_mm"], rec["y_mm"], rec["z_mm"]],
                                           np.array(t["xyz_robot_m"]) * 1000, atol=1.0)
                assert t["range_m"] == pytest.approx(float(np.linalg.norm(t["xyz_cam_m"])), abs=2e-4)
    assert n_ranged > 0


def test_edge_run_says_plainly_when_the_model_is_missing(tmp_path, capsys):
    cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    cfg["camera"]["intrinsics"] = str(REPO / "config" / "sim_camera.yaml")
    cfg["detector"]["model"] = str(tmp_path / "missing.onnx")
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert cli.main(["run", "--config", str(path), "--frames", "1"]) == 2
    err = capsys.readouterr().err
    assert "missing.onnx" in err and "file not found" in err
