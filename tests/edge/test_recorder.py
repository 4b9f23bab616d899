"""The recorder and the recording reader on frames made here: lossless round trips, the size
ring, the free-space margin, drops when the writer is behind, the mjpeg format, and the torn
pieces a killed recorder leaves (all checked against the frames written)."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from drivers.replay import Recording, ReplaySource
from edge.config import parse_config
from edge.errors import CameraError, ConfigError
from edge.recorder import MB, Recorder
from edge.results import FrameResult
from edge.types import Frame, Target

MANIFEST = {"format": "edgerange-recording", "version": 1, "image_format": "png", "t0_ns": 1_000_000_000,
            "source": {"url": "test://", "provides": [], "baseline_m": None}, "camera": None, "config": {}}


def _frame(i: int, shape=(240, 320), **extra) -> Frame:
    rng = np.random.default_rng(i)
    image = rng.integers(0, 256, size=(*shape, 3), dtype=np.uint8)  # noise: PNG cannot shrink it
    return Frame(image=image, t_mono_ns=1_000_000_000 + i * 66_666_667, seq=10 + i, source="test://", **extra)


def _result(i: int) -> FrameResult:
    t = Target("box", 2, 0.9, (10.0, 20.0, 30.5, 40.25), xyz_cam_m=(0.1, 0.2, 2.0), range_m=2.0124999, sigma_m=0.03,
               method="ground_plane", track_id=i + 1)
    return FrameResult(i, 66 * i, 10 + i, "test://", (t,), 0, 0, bytes([1, 2, 3, 0]))


def _record(folder: Path, frames, **kw) -> Recorder:
    manifest = dict(MANIFEST, image_format=kw.get("image_format", "png"))
    rec = Recorder(folder, manifest, **{"min_free_mb": 0, **kw})
    rec.open()
    for i, f in enumerate(frames):
        rec(f, _result(i))
    rec.close()
    return rec


def test_lossless_frames_come_back_pixel_for_pixel_with_their_times_and_targets(tmp_path):
    frames = [_frame(i, right=_frame(100 + i).image, depth_m=np.full((240, 320), 1.25 + i, np.float32)) for i in range(5)]
    frames[2].depth_m[0, :7] = np.nan
    rec = _record(tmp_path / "r", frames, segment_s=0.05)  # a segment closes once it spans 0.05 s: two frames 0.067 s apart
    assert rec.stats.frames_written == 5 and rec.stats.segments_closed == 3
    got = list(Recording(tmp_path / "r").frames())
    assert [g.n for g in got] == list(range(5))
    for f, g in zip(frames, got):
        assert np.array_equal(g.frame.image, f.image) and np.array_equal(g.frame.right, f.right)
        assert np.array_equal(g.frame.depth_m, f.depth_m, equal_nan=True) and g.frame.depth_m.dtype == np.float32
        assert (g.frame.t_mono_ns, g.frame.seq, g.frame.source) == (f.t_mono_ns, f.seq, f.source)
    r = got[3].record
    assert r["result"]["targets"][0]["range_m"] == 2.0124999 and r["result"]["targets"][0]["track_id"] == 4
    assert r["packet"] == "01020300" and r["result"]["t_ms"] == 198


def test_the_ring_keeps_the_newest_segments_below_max_mb(tmp_path):
    frames = [_frame(i) for i in range(30)]  # ~230 kB each; 1 MiB segments of ~5 frames
    rec = _record(tmp_path / "r", frames, max_mb=3, segment_s=1e9)
    segs = sorted((tmp_path / "r").glob("seg-*.tar"))
    assert sum(p.stat().st_size for p in segs) <= 3 * MB
    assert rec.stats.segments_deleted >= 3 and rec.stats.segments_deleted + len(segs) == rec.stats.segments_closed
    got = list(Recording(tmp_path / "r").frames())
    assert got and got[-1].n == 29 and [g.n for g in got] == list(range(30 - len(got), 30))  # the newest, in order
    assert all(np.array_equal(g.frame.image, frames[g.n].image) for g in got)


def test_the_ring_spans_the_recordings_under_record_dir(tmp_path):
    root = tmp_path / "root"
    old = _record(root / "20260101T000000Z", [_frame(i) for i in range(10)], root=root, max_mb=3, segment_s=1e9)
    assert old.stats.segments_deleted == 0
    _record(root / "20260102T000000Z", [_frame(i) for i in range(15)], root=root, max_mb=3, segment_s=1e9)
    total = sum(p.stat().st_size for p in root.glob("*/seg-*.tar"))
    assert total <= 3 * MB
    assert not (root / "20260101T000000Z").exists()  # its segments went first, then its folder


def test_below_the_free_space_margin_frames_are_dropped_until_space_comes_back(tmp_path):
    free_mb = shutil.disk_usage(tmp_path).free / MB
    rec = Recorder(tmp_path / "r", dict(MANIFEST), min_free_mb=free_mb + 1000)
    rec.open()
    for i in range(3):
        rec(_frame(i), _result(i))
    while rec.stats.dropped_disk < 3:  # the writer thread works through the queue
        threading.Event().wait(0.01)
    assert rec.stats.frames_written == 0
    rec.min_free_bytes = 0  # space is back
    rec(_frame(3), _result(3))
    rec.close()
    assert rec.stats.frames_written == 1
    assert [g.n for g in Recording(tmp_path / "r").frames()] == [0]


def test_a_writer_behind_drops_and_counts_frames_without_blocking_the_caller(tmp_path, monkeypatch):
    frame_mb = _frame(0).image.nbytes / MB
    rec = Recorder(tmp_path / "r", dict(MANIFEST), min_free_mb=0, queue_mb=1.5 * frame_mb)  # room for one frame
    entered, release = threading.Event(), threading.Event()
    write = rec._write

    def slow_write(frame, result):
        entered.set()
        release.wait(10)
        write(frame, result)

    monkeypatch.setattr(rec, "_write", slow_write)
    rec.open()
    rec(_frame(0), _result(0))
    assert entered.wait(10)  # the writer holds frame 0
    for i in range(1, 5):
        rec(_frame(i), _result(i))  # frame 1 waits in the queue, 2..4 find no room
    assert rec.stats.dropped_queue == 3
    release.set()
    rec.close()
    assert rec.stats.frames_written == 2
    assert [g.frame.seq for g in Recording(tmp_path / "r").frames()] == [10, 11]


def test_mjpeg_keeps_jpeg_images_and_depth_to_the_millimetre(tmp_path):
    yy, xx = np.mgrid[0:240, 0:320]
    smooth = np.stack([xx * 0.7, yy, (xx + yy) * 0.4], axis=-1).astype(np.uint8)
    depth = (1.0 + xx / 320.0).astype(np.float32)
    depth[:10] = np.nan
    frame = Frame(image=smooth, t_mono_ns=5, seq=0, depth_m=depth, source="test://")
    _record(tmp_path / "r", [frame], image_format="jpeg")
    with_names = list(Recording(tmp_path / "r").frames())
    g = with_names[0]
    assert set(g.record["images"].values()) == {"00000000.left.jpg", "00000000.depth.png"}
    assert np.abs(g.frame.image.astype(int) - smooth).mean() < 3
    assert np.isnan(g.frame.depth_m[:10]).all()
    assert np.nanmax(np.abs(g.frame.depth_m - depth)) <= 0.0005 + 1e-6


def test_a_reader_skips_the_torn_pieces_of_a_killed_recorder_and_segments_the_ring_deleted(tmp_path):
    folder = tmp_path / "r"
    _record(folder, [_frame(i) for i in range(6)], segment_s=0.05)  # segments of frames 0-1, 2-3, 4-5
    (folder / "seg-00000003.tar.part").write_bytes(b"half a tar")
    with open(folder / "index.jsonl", "a") as f:
        f.write('{"segment": "seg-00000003.tar", "fra')
    assert [g.n for g in Recording(folder).frames()] == list(range(6))
    (folder / "seg-00000001.tar").unlink()
    assert [g.n for g in Recording(folder).frames()] == [0, 1, 4, 5]


def test_the_recorder_records_the_frame_as_the_source_gave_it(tmp_path):
    raw = _frame(0, right=_frame(1).image)
    prepared = Frame(image=raw.image[::-1].copy(), t_mono_ns=raw.t_mono_ns, seq=raw.seq, right=raw.right[::-1].copy(),
                     source=raw.source, raw=raw)  # a rectified pair made from the raw one
    _record(tmp_path / "r", [prepared])
    g = next(Recording(tmp_path / "r").frames())
    assert np.array_equal(g.frame.image, raw.image) and np.array_equal(g.frame.right, raw.right)


def test_a_folder_holding_a_recording_is_not_recorded_over(tmp_path):
    _record(tmp_path / "r", [_frame(0)])
    with pytest.raises(ConfigError, match="already holds a recording"):
        Recorder(tmp_path / "r", dict(MANIFEST)).open()


def test_the_replay_source_delivers_every_frame_then_ends(tmp_path):
    _record(tmp_path / "r", [_frame(i) for i in range(4)], segment_s=0.1)
    src = ReplaySource(f"replay://{tmp_path / 'r'}?speed=max")
    with src:
        seqs = []
        while (f := src.read(0.1)) is not None:
            seqs.append(f.seq)
        assert src.ended and seqs == [10, 11, 12, 13]
    with pytest.raises(CameraError, match="speed='fast' is not one of recorded, max"):
        ReplaySource(f"replay://{tmp_path / 'r'}?speed=fast")


@pytest.mark.parametrize("record, message", [
    ({"max_mb": 5}, "record.max_mb: 5 is not >= 16"),
    ({"format": "h264"}, "record.format: 'h264' is not one of lossless, mjpeg"),
    ({"min_free_mb": -1}, "record.min_free_mb: -1 is not >= 0"),
    ({"dri": "x"}, "record.dri: unknown key (did you mean dir?)"),
])
def test_bad_record_settings_name_the_key(tmp_path, record, message):
    with pytest.raises(ConfigError, match="^robot.yaml: " + message.replace("(", r"\(").replace(")", r"\)").replace("?", r"\?")):
        parse_config({"record": record}, source="robot.yaml", base_dir=tmp_path)


def test_record_dir_resolves_against_the_config_folder(tmp_path):
    cfg = parse_config({"record": {"dir": "recordings", "format": "mjpeg"}}, source="robot.yaml", base_dir=tmp_path)
    assert cfg.record.dir == tmp_path / "recordings" and cfg.record.format == "mjpeg"
    assert json.loads(json.dumps(cfg.to_dict()))["record"]["dir"] == str(tmp_path / "recordings")


def test_at_recorded_speed_a_frame_is_not_delivered_before_its_time(tmp_path):
    frames = [Frame(image=_frame(i).image, t_mono_ns=i * 5_000_000_000, seq=i, source="test://") for i in range(2)]
    _record(tmp_path / "r", frames)  # captured 5 s apart
    with ReplaySource(f"replay://{tmp_path / 'r'}") as src:
        assert src.speed == "recorded" and src.read(0.0).seq == 0  # the first frame at once
        assert src.read(0.05) is None and not src.ended  # the second is due 5 s later
    with ReplaySource(f"replay://{tmp_path / 'r'}?speed=max") as src:
        assert [src.read(0.0).seq, src.read(0.0).seq] == [0, 1] and src.ended


def test_a_damaged_segment_ends_the_replay_there_without_an_exception(tmp_path):
    folder = tmp_path / "r"
    _record(folder, [_frame(i) for i in range(6)], segment_s=0.05)  # segments of frames 0-1, 2-3, 4-5
    seg = folder / "seg-00000001.tar"
    data = bytearray(seg.read_bytes())
    data[600:700] = b"\xff" * 100  # inside the first member's data: its JSON does not parse
    seg.write_bytes(bytes(data))
    with ReplaySource(f"replay://{folder}?speed=max") as src:
        seqs = []
        while (f := src.read(0.0)) is not None:
            seqs.append(f.seq)
        assert seqs == [10, 11] and src.ended
