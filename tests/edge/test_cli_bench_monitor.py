"""`edge bench` prints its stage table; `edge monitor` prints the packets a peer sends."""

from __future__ import annotations

import re
import socket
import threading
from pathlib import Path

import yaml

from edge import cli
from edge.protocol.binary import encode_heartbeat, encode_targets
from edge.types import Target
from tests.detectors.onnx_builders import build_random_conv_yolo

REPO = Path(__file__).resolve().parents[2]


def test_bench_prints_every_stage_and_the_overhead_ratio(tmp_path, capsys):
    model = tmp_path / "m.onnx"
    build_random_conv_yolo(model, input_hw=(256, 320), nc=3, seed=2, names=["tomato", "label", "box"], score_bias=0.0)
    cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    cfg["camera"]["intrinsics"] = str(REPO / "config" / "sim_camera.yaml")
    cfg["detector"]["model"] = str(model)
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert cli.main(["bench", "--config", str(path), "--frames", "8", "--warmup", "2"]) == 0
    out = capsys.readouterr().out
    for stage in ("session.run", "letterbox + blob", "decode + NMS", "range", "encode", "frame processing"):
        row = next(line for line in out.splitlines() if line.strip().startswith(stage))
        median, p90 = (float(v) for v in row.split()[-2:])
        assert 0 <= median <= p90
    assert "model input (256, 320)" in out
    m = re.search(r"loop rate: ([\d.]+) frames/s \((\d+) frames", out)
    assert m and int(m.group(2)) == 8 and float(m.group(1)) > 0
    m = re.search(r"loop period: median ([\d.]+) ms = session.run \+ (-?[\d.]+) % \(loop period / session.run: ([\d.]+)\)", out)
    assert m, out
    run = float(next(line for line in out.splitlines() if line.strip().startswith("session.run")).split()[-2])
    period, ratio = float(m.group(1)), float(m.group(3))
    assert abs(period / run - ratio) <= 0.01 * ratio + 0.002  # printed values are rounded
    assert abs(100 * (ratio - 1) - float(m.group(2))) < 0.2
    assert re.search(r"work outside session.run: median [\d.]+ ms per frame = [\d.]+ % of the median session.run", out)
    assert "loop mode: overlapped" in out  # the default config


def test_monitor_prints_decoded_packets_from_a_socket_peer(capsys):
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    packets = [
        encode_targets(7, 1234, [Target("box", 2, 0.5, (0, 0, 1, 1), (0, 0, 2), (2.0, -0.25, 0.3), 2.0, 0.05, "ground_plane")]),
        encode_heartbeat(8, 1500, 0b1111, 14.9, 42, 3),
    ]

    def serve():
        conn, _ = srv.accept()
        with conn:
            # pyserial's socket:// discards what is waiting when it opens: send once it is open.
            threading.Event().wait(0.5)
            conn.sendall(b"".join(packets))
            threading.Event().wait(0.5)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        rc = cli.main(["monitor", f"socket://127.0.0.1:{port}", "--count", "2", "--timeout", "5"])
    finally:
        t.join(5)
        srv.close()
    out = capsys.readouterr().out.splitlines()
    assert rc == 0
    assert out[0].startswith("TARGETS seq=7 t=1234ms n=1") and "xyz=(2000,-250,300)mm" in out[0] and "range=2.000m" in out[0]
    assert out[1] == "HEARTBEAT seq=8 t=1500ms status=camera,detector,link,calibrated fps=14.9 latency=42ms dropped=3"


def test_bench_warms_up_through_a_cached_sim_scenes_first_period():
    # a cached scene renders its first period (period x 15 frames at fps=0) and replays it after
    assert cli._bench_warmup(None, "sim://greenhouse?period=4&cache=1") == 4 * 15 + 10
    assert cli._bench_warmup(None, "sim://warehouse?period=2&fps=30&cache=1") == 2 * 30 + 10
    assert cli._bench_warmup(None, "sim://warehouse") == 10  # not cached: every frame costs the same
    assert cli._bench_warmup(None, "/dev/video0") == 10
    assert cli._bench_warmup(3, "sim://greenhouse?period=4&cache=1") == 3  # given: kept


def test_cpu_summary_names_the_simd_and_int8_dot_product_support(tmp_path):
    from edge.bench import cpu_summary

    zen2 = tmp_path / "zen2"
    zen2.write_text("processor\t: 0\nmodel name\t: AMD EPYC 7B12\nflags\t\t: sse2 avx avx2 fma\n\n"
                    "processor\t: 1\nmodel name\t: AMD EPYC 7B12\nflags\t\t: sse2 avx avx2 fma\n")
    line = cpu_summary(zen2)
    assert line.startswith("CPU: AMD EPYC 7B12, 2 logical CPUs, AVX2; int8 dot product: none")
    zen4 = tmp_path / "zen4"
    zen4.write_text("processor\t: 0\nmodel name\t: AMD EPYC 9B14\nflags\t\t: avx2 avx512f avx512_vnni avx512_bf16\n")
    assert cpu_summary(zen4) == "CPU: AMD EPYC 9B14, 1 logical CPUs, AVX512; int8 dot product: AVX512-VNNI"
    pi5 = tmp_path / "pi5"
    pi5.write_text("processor\t: 0\nFeatures\t: fp asimd asimddp\nprocessor\t: 1\nFeatures\t: fp asimd asimddp\n")
    assert cpu_summary(pi5).endswith("2 logical CPUs, NEON; int8 dot product: Arm dot product")
    assert "no " in cpu_summary(tmp_path / "missing")


def test_monitor_on_the_wrong_protocol_says_bytes_came_but_no_packet():
    import io

    from edge.monitor import monitor

    class Feed:
        def __init__(self, url, baudrate):
            self.chunks = [b"$HB,8,1500,15,14.9,42,3*1A2B\r\n" * 3]

        def read(self, n, timeout_s):
            return self.chunks.pop() if self.chunks else b""

        def close(self):
            pass

    out = io.StringIO()
    assert monitor("loop://", out, protocol="binary", timeout_s=0.5, link_factory=Feed) == 1
    last = out.getvalue().splitlines()[-1]
    assert last.startswith("# 90 bytes arrived but no binary packet: does the sender use another protocol") and "text" in last

    # a monitor left running (no timeout, no packet limit) says it as soon as a few packets' worth
    # of bytes came without one, not only when it stops
    class Endless(Feed):
        def __init__(self, url, baudrate):
            self.lines = 0

        def read(self, n, timeout_s):
            self.lines += 1
            if self.lines > 200:
                raise KeyboardInterrupt  # the user's Ctrl-C, long after the hint
            return b"$HB,8,1500,15,14.9,42,3*1A2B\r\n"

    out = io.StringIO()
    monitor("loop://", out, protocol="binary", link_factory=Endless)
    lines = out.getvalue().splitlines()
    hint = next(i for i, line in enumerate(lines) if "no binary packet" in line)
    assert hint < len(lines) - 1 and sum("no binary packet" in line for line in lines) == 1
    assert "1050 bytes arrived" in lines[hint]  # said after 35 lines (1 KiB), not at the 200th

    class Good(Feed):
        def __init__(self, url, baudrate):
            self.chunks = [encode_heartbeat(8, 1500, 0b1111, 14.9, 42, 3)]

    out = io.StringIO()
    assert monitor("loop://", out, protocol="binary", max_packets=1, timeout_s=2.0, link_factory=Good) == 0
    assert "arrived but no" not in out.getvalue()


def test_eval_plot_given_before_the_data_set_leaves_the_data_set_to_eval(monkeypatch, capsys):
    import edge.cli_eval

    seen = {}
    monkeypatch.setattr(edge.cli_eval, "eval_main", lambda args: seen.update(data=args.data, plot=args.plot) or 0)
    assert cli.main(["eval", "--plot", "tomato/val", "--limit", "2"]) == 0
    assert seen == {"data": "tomato/val", "plot": "pr_curve.png"}
    assert cli.main(["eval", "tomato/val", "--plot", "curve.png"]) == 0
    assert seen == {"data": "tomato/val", "plot": "curve.png"}
    for argv in (["eval"], ["eval", "--plot", "curve.png"]):
        assert cli.main(argv) == 2
        assert "eval: give the data set to evaluate" in capsys.readouterr().err
