"""`edge run --record` and `edge replay` end to end, as a user runs them (subprocesses of
`python -m edge`): a replay prints the live run's targets frame for frame, two replays print the
same bytes, and a recorder killed with SIGKILL leaves a recording that replays up to its last
closed segment. The truth is what the live run printed and what it recorded."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]


def _edge(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "edge", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


def _targets_mm(line: dict) -> list[tuple]:
    """What must match frame for frame: class, box (to the hundredth of a pixel JSON keeps) and
    range to the millimetre, with the track id and status."""
    return [(t["class"], t["box_xyxy"], None if t["range_m"] is None else round(t["range_m"] * 1000),
             t["track_id"], t["status"]) for t in line["targets"]]


def _recorded_records(folder: Path) -> list[dict]:
    """Every frame record of the closed segments, read with tarfile alone (the documented format)."""
    records = []
    for line in (folder / "index.jsonl").read_text().splitlines():
        try:
            seg = json.loads(line)
        except ValueError:
            continue
        with tarfile.open(folder / seg["segment"]) as tar:
            records += [json.loads(tar.extractfile(m).read()) for m in tar if m.name.endswith(".json")]
    return records


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """`edge run --frames 60 --record R --json` on the embedded default."""
    rec = tmp_path_factory.mktemp("rec") / "R"
    got = _edge("run", "--frames", "60", "--record", str(rec), "--json")
    assert got.returncode == 0, got.stderr
    lines = [json.loads(s) for s in got.stdout.splitlines()]
    assert len(lines) == 60
    return rec, lines


def test_a_replay_prints_the_live_runs_targets_and_two_replays_the_same_bytes(live_run):
    rec, live = live_run
    first = _edge("replay", str(rec), "--json", "--speed", "max")
    second = _edge("replay", str(rec), "--json", "--speed", "max")
    assert first.returncode == 0 and second.returncode == 0, first.stderr + second.stderr
    assert first.stdout == second.stdout  # byte-identical
    replayed = [json.loads(s) for s in first.stdout.splitlines()]
    assert len(replayed) == 60
    assert sum(len(line["targets"]) for line in live) > 60  # real detections, not empty frames
    for i, (a, b) in enumerate(zip(live, replayed)):
        assert _targets_mm(b) == _targets_mm(a), f"frame {i}"
        assert b["t_ms"] == a["t_ms"] and b["source"] == a["source"], f"frame {i}"
    assert [b["seq"] for b in replayed] == list(range(60))  # TARGETS only: no heartbeats in a replay


def test_the_recording_holds_what_the_live_run_sent(live_run):
    rec, live = live_run
    records = _recorded_records(rec)
    assert [r["n"] for r in records] == list(range(60))
    for line, r in zip(live, records):
        assert r["result"]["seq"] == line["seq"] and r["result"]["t_ms"] == line["t_ms"]
        # full precision in the record, 4 decimals in the JSON line
        assert [(t["class_name"], None if t["range_m"] is None else round(t["range_m"], 4))
                for t in r["result"]["targets"]] == [(t["class"], t["range_m"]) for t in line["targets"]]
        assert bytes.fromhex(r["packet"])[-1:] == b"\x00"  # a whole COBS frame, delimiter included
    manifest = json.loads((rec / "manifest.json").read_text())
    assert manifest["format"] == "edgerange-recording" and manifest["image_format"] == "png"
    assert manifest["config"]["source"]["url"] == live[0]["source"]


def test_replay_renders_a_video_and_a_png_folder(live_run, tmp_path):
    import cv2

    rec, live = live_run
    video, folder = tmp_path / "out.mp4", tmp_path / "frames"
    for out in (video, folder):
        done = _edge("replay", str(rec), "--speed", "max", "--render", str(out))
        assert done.returncode == 0 and f"rendered 60 frames to {out}" in done.stderr, done.stderr
    cap = cv2.VideoCapture(str(video))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 60
    pngs = sorted(folder.glob("*.png"))
    assert len(pngs) == 60
    # The box of the nearest ranged target of a frame is drawn in its class's colour (edge.annotate).
    from edge.annotate import class_colour

    i, t = next((i, line["targets"][0]) for i, line in enumerate(live) if line["targets"] and line["targets"][0]["range_m"])
    image = cv2.imread(str(pngs[i]))
    x1, y1, x2, y2 = (int(round(v)) for v in t["box_xyxy"])
    edge = image[(y1 + y2) // 2, max(0, x1 - 1):x1 + 2]
    assert (np.abs(edge.astype(int) - class_colour(t["class_id"])).sum(axis=1) < 60).any()


def test_replay_with_another_config_runs_it_on_the_same_frames(live_run, tmp_path):
    rec, live = live_run
    cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    cfg["camera"]["intrinsics"] = str(REPO / "config" / "sim_camera.yaml")
    cfg["detector"]["confidence"] = 0.6  # a stricter detector: a subset of the detections
    cfg["pipeline"]["tracking"]["enabled"] = False
    path = tmp_path / "strict.yaml"
    path.write_text(yaml.safe_dump(cfg))
    got = _edge("replay", str(rec), "--json", "--speed", "max", "--config", str(path))
    assert got.returncode == 0, got.stderr
    strict = [json.loads(s) for s in got.stdout.splitlines()]
    assert len(strict) == 60 and [s["t_ms"] for s in strict] == [a["t_ms"] for a in live]
    assert all(t["confidence"] >= 0.6 and t["track_id"] == 0 for s in strict for t in s["targets"])
    assert sum(len(s["targets"]) for s in strict) < sum(len(a["targets"]) for a in live)


def test_edge_run_on_a_replay_source_ends_with_the_recording(live_run, tmp_path):
    rec, lines = live_run
    cfg = tmp_path / "replay.yaml"
    cfg.write_text(f"source: {{url: 'replay://{rec}?speed=max'}}\n")
    got = _edge("run", "--config", str(cfg), "--json", timeout=300)
    assert got.returncode == 0, got.stderr
    assert len(got.stdout.splitlines()) == len(lines)  # once through: no replay of it as a lost camera
    assert "camera lost" not in got.stderr and "camera ended" in got.stderr


def test_a_recorder_killed_with_sigkill_leaves_a_recording_replayed_to_its_last_closed_segment(tmp_path):
    rec = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "edge", "run", "--record", str(rec)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            index = rec / "index.jsonl"
            if index.exists() and index.read_text().count("\n") >= 3:
                break
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    assert proc.returncode == -signal.SIGKILL
    closed = [json.loads(s) for s in (rec / "index.jsonl").read_text().splitlines() if s.endswith("}")]
    assert len(closed) >= 3
    records = _recorded_records(rec)
    assert len(records) == sum(s["frames"] for s in closed)
    got = _edge("replay", str(rec), "--json", "--speed", "max")
    assert got.returncode == 0, got.stderr
    replayed = [json.loads(s) for s in got.stdout.splitlines()]
    assert len(replayed) == len(records)
    for r, line in zip(records, replayed):
        assert line["t_ms"] == r["result"]["t_ms"]
        assert [t["class"] for t in line["targets"]] == [t["class_name"] for t in r["result"]["targets"]]


def test_replay_of_a_folder_that_is_no_recording_exits_2_with_the_reason(tmp_path):
    got = _edge("replay", str(tmp_path), "--json")
    assert got.returncode == 2
    assert "manifest.json is missing" in got.stderr and "Traceback" not in got.stderr
    got = _edge("replay", str(tmp_path / "nowhere"))
    assert got.returncode == 2 and "no such recording folder" in got.stderr


def test_recording_into_a_folder_that_holds_a_recording_exits_2(live_run):
    rec, _ = live_run
    got = _edge("run", "--frames", "1", "--record", str(rec))
    assert got.returncode == 2 and "already holds a recording" in got.stderr and "Traceback" not in got.stderr
    # found before the model and the camera are opened: no threads of theirs to outlive the exit
    assert "loaded" not in got.stderr and "capture" not in got.stderr, got.stderr
    a_file = rec.parent / "a_file"
    a_file.write_text("not a folder\n")
    for where in (a_file, a_file / "sub"):
        got = _edge("run", "--frames", "1", "--record", str(where))
        assert got.returncode == 2 and "is not a folder" in got.stderr and "loaded" not in got.stderr, got.stderr


def test_a_record_dir_that_is_a_file_exits_2_before_the_camera_opens(tmp_path):
    a_file = tmp_path / "recs"
    a_file.write_text("not a folder\n")
    cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    cfg["record"] = {"dir": str(a_file)}
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(cfg))
    got = _edge("run", "--config", str(path), "--frames", "1")
    assert got.returncode == 2 and "is not a folder" in got.stderr and "Traceback" not in got.stderr
    assert "loaded" not in got.stderr, got.stderr


@pytest.mark.parametrize("fmt", ["lossless", "mjpeg"])
def test_a_stereo_and_depth_recording_under_record_dir_replays(tmp_path, capsys, fmt):
    from edge import cli

    cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    cfg["source"]["url"] = "sim://greenhouse?stereo=0.06&depth=1&fps=0&seed=2&period=1"
    cfg["camera"]["intrinsics"] = str(REPO / "config" / "sim_camera.yaml")
    cfg["ranging"] = {"tomato": {"method": ["stereo", "depth_map"], "shape": "sphere", "width_m": 0.065}}
    cfg["record"] = {"dir": str(tmp_path / "recs"), "format": fmt}
    path = tmp_path / "stereo.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert cli.main(["run", "--config", str(path), "--frames", "8", "--json"]) == 0
    live = [json.loads(s) for s in capsys.readouterr().out.splitlines()]
    (folder,) = (tmp_path / "recs").iterdir()  # one recording folder per run, named by its UTC start
    assert len(folder.name) == len("20261221T031500Z") and folder.name.endswith("Z")
    (record, *_) = _recorded_records(folder)
    assert set(record["images"]) == {"left", "right", "depth"}
    assert cli.main(["replay", str(folder), "--json", "--speed", "max"]) == 0
    replayed = [json.loads(s) for s in capsys.readouterr().out.splitlines()]
    assert len(replayed) == 8 and [b["t_ms"] for b in replayed] == [a["t_ms"] for a in live]
    assert any(t["method"] == "fused" for a in live for t in a["targets"])  # both methods ranged
    if fmt == "lossless":
        assert [_targets_mm(b) for b in replayed] == [_targets_mm(a) for a in live]
    else:  # JPEG pixels: close to the live run, not identical
        assert [len(b["targets"]) for b in replayed] == pytest.approx([len(a["targets"]) for a in live], abs=2)
