"""The service under a fake systemd: sd_notify datagrams read from a real socket, READY after
the first frame, watchdog pings only while the loop makes progress, STATUS, STOPPING, SIGTERM/
SIGINT stops, SIGHUP reloads (a bad config is rejected, the old one keeps running).

The stages are fakes passed in through ``builder`` (a camera rig that fails on demand, a
detector that can raise or hang, a recording link); the config is a real YAML file."""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time

import pytest

from edge.service import Notifier, Service, run_service, watchdog_interval_s
from tests.edge.service_harness import RecordingNotifier, ServiceThread, Stages, write_config
from tests.fakes import wait_for


@pytest.fixture
def stages() -> Stages:
    return Stages()


def make_service(tmp_path, stages, notifier=None, watchdog_s=0.05, **cfg) -> Service:
    return Service(write_config(tmp_path / "robot.yaml", **cfg), notifier=notifier or RecordingNotifier(stages.events),
                   watchdog_s=watchdog_s, builder=stages)


# ----- sd_notify on a real datagram socket -----------------------------------------------------
@pytest.fixture(params=["path", "abstract"])
def notify_socket(request, tmp_path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        addr = str(tmp_path / "notify.sock")
        sock.bind(addr)
    else:
        name = f"edgerange-test-{os.getpid()}-{time.monotonic_ns()}"
        sock.bind("\0" + name)
        addr = "@" + name
    sock.settimeout(2.0)
    yield addr, sock
    sock.close()


def recv_all(sock, until: str, timeout_s: float = 3.0) -> list[str]:
    got = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            got.append(sock.recv(4096).decode())
        except socket.timeout:
            break
        if any(until in m.splitlines() for m in got):
            break
    return got


def test_notifier_sends_datagrams_to_path_and_abstract_sockets(notify_socket):
    addr, sock = notify_socket
    n = Notifier.from_env({"NOTIFY_SOCKET": addr})
    assert n.enabled
    assert n.ready("1.0 fps") and n.watchdog() and n.status("x y") and n.stopping()
    msgs = [sock.recv(4096).decode() for _ in range(4)]
    assert msgs == ["READY=1\nSTATUS=1.0 fps", "WATCHDOG=1", "STATUS=x y", "STOPPING=1"]
    n.close()


def test_notifier_without_socket_is_a_no_op_and_a_dead_socket_does_not_raise(tmp_path, caplog):
    assert not Notifier.from_env({}).enabled and Notifier.from_env({}).watchdog() is False
    dead = Notifier(str(tmp_path / "nobody.sock"))
    with caplog.at_level(logging.WARNING, logger="edge.service"):
        assert dead.watchdog() is False and dead.watchdog() is False
    dead.close()
    assert sum("sd_notify" in r.getMessage() for r in caplog.records) == 1  # logged once


@pytest.mark.parametrize(
    "env,pid,expected",
    [({}, 7, None), ({"WATCHDOG_USEC": "10000000"}, 7, 5.0), ({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "7"}, 7, 1.5),
     ({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "8"}, 7, None), ({"WATCHDOG_USEC": "0"}, 7, None),
     ({"WATCHDOG_USEC": "ten"}, 7, None)],
)
def test_watchdog_interval_is_half_of_watchdog_usec_for_this_pid(env, pid, expected):
    assert watchdog_interval_s(env, pid=pid) == expected


def test_service_talks_to_notify_socket_ready_watchdog_status_stopping(tmp_path, stages, notify_socket):
    addr, sock = notify_socket
    svc = make_service(tmp_path, stages, notifier=Notifier(addr))
    with ServiceThread(svc):
        got = recv_all(sock, "READY=1")
        assert wait_for(lambda: svc.pipeline.stats.frames >= 1)
        got += recv_all(sock, "WATCHDOG=1")
        got += recv_all(sock, "STATUS", timeout_s=1.0)
    got += recv_all(sock, "STOPPING=1")
    svc.notifier.close()
    lines = [line for m in got for line in m.splitlines()]
    assert "READY=1" in lines and "WATCHDOG=1" in lines and "STOPPING=1" in lines
    status = [line for line in lines if line.startswith("STATUS=")]
    assert status and "fps" in status[-1] and "targets" in status[-1]


# ----- READY, watchdog and stall --------------------------------------------------------------
def test_ready_only_after_the_first_frame_was_sent_end_to_end(tmp_path, stages):
    stages.rig.period_s = 0.2  # slow camera: a few heartbeats before the first frame
    notifier = RecordingNotifier(stages.events)
    svc = make_service(tmp_path, stages, notifier=notifier)
    with ServiceThread(svc):
        assert wait_for(lambda: notifier.count("READY=1") == 1)
    first_targets = stages.events.index(("link", "targets"))
    ready = next(i for i, e in enumerate(stages.events) if e[0] == "notify" and "READY=1" in e[1].splitlines())
    assert ready > first_targets
    assert notifier.count("READY=1") == 1 and notifier.messages[-1][1] == "STOPPING=1"


def test_watchdog_pings_are_rate_limited_to_the_interval(tmp_path, stages):
    notifier = RecordingNotifier(stages.events)
    svc = make_service(tmp_path, stages, notifier=notifier, watchdog_s=0.1)
    with ServiceThread(svc):
        assert wait_for(lambda: notifier.count("WATCHDOG=1") >= 3)
        t0 = time.monotonic()
        time.sleep(0.5)
        pings = notifier.count("WATCHDOG=1", since_s=t0)
    assert 2 <= pings <= 6  # about one per 0.1 s, never one per frame (100 fps)


@pytest.mark.parametrize("overlap", [True, False])
def test_hung_inference_stops_the_pings_and_they_resume_after(tmp_path, stages, overlap):
    notifier = RecordingNotifier(stages.events)
    svc = make_service(tmp_path, stages, notifier=notifier, stall=0.3, overlap=overlap)
    with ServiceThread(svc):
        assert wait_for(lambda: notifier.count("WATCHDOG=1") >= 2)
        stages.detector.mode = "hang"
        assert wait_for(lambda: stages.detector.calls > 0 and svc.pipeline.stats.frames > 0)
        # The one-thread loop is stuck in detect() itself; the overlapped loop keeps ticking
        # but processes nothing, so the stall timer stops the pings.
        assert wait_for(lambda: svc._t.stalled if overlap else True, timeout_s=2.0)
        time.sleep(0.1)
        t_hung = time.monotonic()
        time.sleep(0.4)
        assert notifier.count("WATCHDOG=1", since_s=t_hung) == 0
        stages.detector.mode = "ok"
        stages.detector.release.set()
        t_back = time.monotonic()
        assert wait_for(lambda: notifier.count("WATCHDOG=1", since_s=t_back) >= 1)


def test_detector_failing_on_every_frame_stops_the_pings_after_stall_s(tmp_path, stages, caplog):
    notifier = RecordingNotifier(stages.events)
    svc = make_service(tmp_path, stages, notifier=notifier, stall=0.3)
    with caplog.at_level(logging.INFO), ServiceThread(svc):
        assert wait_for(lambda: svc.ready)
        stages.detector.mode = "raise"
        t_fail = time.monotonic()
        assert wait_for(lambda: svc._t.stalled, timeout_s=2.0)
        t_stall = time.monotonic()
        time.sleep(0.3)
        assert notifier.count("WATCHDOG=1", since_s=t_stall) == 0
        assert notifier.count("WATCHDOG=1", since_s=t_fail) >= 1  # pinged on until stall_s ran out
        assert svc.pipeline.stats.faults["detector_exception"] > 10
        stages.detector.mode = "ok"
        t_ok = time.monotonic()
        assert wait_for(lambda: notifier.count("WATCHDOG=1", since_s=t_ok) >= 1)
    messages = [r.getMessage() for r in caplog.records]
    assert sum("watchdog pings stop" in m for m in messages) == 1
    assert sum("detector failed" in m for m in messages) == 1  # rate limited: once per kind


def test_camera_being_reopened_keeps_the_pings_going(tmp_path, stages):
    notifier = RecordingNotifier(stages.events)
    svc = make_service(tmp_path, stages, notifier=notifier, stall=0.3)
    with ServiceThread(svc):
        assert wait_for(lambda: svc.ready)
        stages.rig.plugged = False
        assert wait_for(lambda: svc.pipeline.source.state == "reconnecting")
        t_down = time.monotonic()
        time.sleep(0.6)  # twice stall_s without a frame
        assert notifier.count("WATCHDOG=1", since_s=t_down) >= 3
        assert not svc._t.stalled


def test_watchdog_off_in_config_sends_no_pings(tmp_path, stages):
    cfg = write_config(tmp_path / "robot.yaml")
    cfg.write_text(cfg.read_text().replace("service: {", "service: {watchdog: false, "))
    notifier = RecordingNotifier(stages.events)
    svc = Service(cfg, notifier=notifier, watchdog_s=0.05, builder=stages)
    with ServiceThread(svc):
        assert wait_for(lambda: svc.pipeline.stats.frames >= 20)
    assert notifier.count("WATCHDOG=1") == 0 and notifier.count("READY=1") == 1


def test_periodic_summary_is_logged_at_info(tmp_path, stages, caplog):
    svc = make_service(tmp_path, stages)
    with caplog.at_level(logging.INFO, logger="edge.service"), ServiceThread(svc):
        assert wait_for(lambda: any(r.getMessage().startswith("status: ") for r in caplog.records))
    line = next(r for r in caplog.records if r.getMessage().startswith("status: "))
    assert line.levelno == logging.INFO
    for word in ("fps", "latency", "frames", "camera drops", "link up", "methods disagree 0", "faults"):
        assert word in line.getMessage()


def test_max_frames_runs_that_many_and_returns(tmp_path, stages):
    svc = make_service(tmp_path, stages)
    assert svc.run(max_frames=7) == 7
    assert svc.exit_reason == "frames" and stages.link.closed >= 1


# ----- signals, stop and reload (real signals: run_service in the main thread) ----------------
def _in_thread_after(cond, action, timeout_s: float = 5.0) -> threading.Thread:
    def go():
        if wait_for(cond, timeout_s):
            action()

    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_stop_cleanly_within_a_second(tmp_path, stages, sig):
    notifier = RecordingNotifier(stages.events)
    cfg = write_config(tmp_path / "robot.yaml")
    sent = []

    def kill():
        sent.append(time.monotonic())
        os.kill(os.getpid(), sig)

    previous = signal.getsignal(sig)
    helper = _in_thread_after(lambda: notifier.count("READY=1") == 1, kill)
    rc = run_service(cfg, notifier=notifier, builder=stages)
    stop_s = time.monotonic() - sent[0]
    helper.join(1.0)
    assert rc == 0 and sent
    assert stop_s < 1.0, f"stopped {stop_s:.2f} s after the signal"
    assert notifier.messages[-1][1] == "STOPPING=1" and stages.link.closed >= 1
    assert signal.getsignal(sig) is previous  # handlers restored


def test_sighup_with_a_bad_config_is_rejected_and_the_old_one_keeps_running(tmp_path, stages, caplog):
    notifier = RecordingNotifier(stages.events)
    cfg = write_config(tmp_path / "robot.yaml", hz=20.0)
    state = {}

    def break_and_hup():
        state["frames"] = stages.detector.calls
        cfg.write_text("link:\n  heartbeat_hz: 500\n  baudrat: 9600\n")
        os.kill(os.getpid(), signal.SIGHUP)
        if wait_for(lambda: notifier.count("RELOADING=1") == 1 and notifier.count("READY=1") == 2):
            t = time.monotonic()
            wait_for(lambda: stages.detector.calls > state["frames"] + 20)
            state["hb_after"] = sum(1 for ts, k, _ in stages.link.packets if k == "heartbeat" and ts >= t)
            state["t_after"] = time.monotonic() - t
        os.kill(os.getpid(), signal.SIGTERM)

    helper = _in_thread_after(lambda: notifier.count("READY=1") == 1, break_and_hup)
    with caplog.at_level(logging.ERROR, logger="edge.service"):
        assert run_service(cfg, notifier=notifier, builder=stages) == 0
    helper.join(2.0)
    errors = [r.getMessage() for r in caplog.records]
    assert any("reload rejected" in m and "robot.yaml: link.baudrat: unknown key" in m for m in errors)
    assert any("reload rejected" in m and "link.heartbeat_hz: 500" in m for m in errors)
    assert len(stages.configs) == 1  # never rebuilt
    assert stages.detector.calls > state["frames"] + 20  # kept running
    assert "hb_after" in state


def test_sighup_with_a_good_config_swaps_it_keeping_seq_and_counters(tmp_path, stages):
    notifier = RecordingNotifier(stages.events)
    cfg = write_config(tmp_path / "robot.yaml", hz=2.0)
    seen = {}

    def change_and_hup():
        seen["frames_before"] = stages.link.spec_decoded()[-1]["seq"]
        write_config(cfg, hz=50.0)
        os.kill(os.getpid(), signal.SIGHUP)
        if wait_for(lambda: len(stages.configs) == 2 and notifier.count("READY=1") == 2):
            t = time.monotonic()
            time.sleep(1.0)
            seen["hb"] = sum(1 for ts, k, _ in stages.link.packets if k == "heartbeat" and ts >= t)
        os.kill(os.getpid(), signal.SIGTERM)

    helper = _in_thread_after(lambda: stages.detector.calls > 10, change_and_hup)
    assert run_service(cfg, notifier=notifier, builder=stages) == 0
    helper.join(3.0)
    assert len(stages.configs) == 2 and stages.configs[1].link.heartbeat_hz == 50.0
    # 50 Hz now: about 50 in the second (2 Hz before would give at most 3); the margin is for a
    # loaded machine, where the sending thread gets the CPU late (8 in 0.4 s was seen)
    assert seen["hb"] >= 12
    seqs = [d["seq"] for d in stages.link.spec_decoded()]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # one unbroken packet sequence
    assert len(stages.rig.made) >= 2 and stages.rig.made[0].state == "closed"


def test_reload_with_the_same_config_changes_nothing(tmp_path, stages):
    svc = make_service(tmp_path, stages)
    svc.start()
    assert svc.reload() is True and len(stages.configs) == 1
    svc.close()


def test_reload_rejected_when_the_new_app_cannot_be_built(tmp_path, stages, caplog):
    from edge.errors import ModelError

    svc = make_service(tmp_path, stages, hz=20.0)
    svc.start()
    write_config(svc.config_path, hz=10.0)
    stages.fail_with = ModelError("/models/new.onnx: model file does not exist")
    with caplog.at_level(logging.ERROR, logger="edge.service"):
        assert svc.reload() is False
    assert svc.config.link.heartbeat_hz == 20.0 and svc.reloads_rejected == 1
    assert any("/models/new.onnx" in r.getMessage() for r in caplog.records)
    svc.close()


def test_a_sighup_while_edge_run_starts_is_a_reload_once_it_runs(tmp_path, stages, monkeypatch):
    # `edge run` holds SIGHUP from its first step: one that comes while the app is being built
    # (the model loading, the camera opening) would otherwise end the process, its default action
    import edge.service
    from edge import cli

    notifier = RecordingNotifier(stages.events)
    cfg = write_config(tmp_path / "robot.yaml", hz=20.0)

    def build(config):
        if not stages.configs:  # the user edits the config and reloads while the service starts
            write_config(cfg, hz=50.0)
            os.kill(os.getpid(), signal.SIGHUP)
        return stages(config)

    real = edge.service.run_service
    monkeypatch.setattr(edge.service, "run_service",
                        lambda *a, **kw: real(*a, builder=build, notifier=notifier, **kw))
    got = []
    # without the CLI's own handler the signal lands here and nothing reloads (the test fails, the
    # test process lives)
    previous = signal.signal(signal.SIGHUP, lambda *_: got.append("test"))
    try:
        helper = _in_thread_after(lambda: len(stages.configs) == 2 and notifier.count("READY=1") == 2,
                                  lambda: os.kill(os.getpid(), signal.SIGTERM), timeout_s=10.0)
        killer = threading.Timer(12.0, lambda: os.kill(os.getpid(), signal.SIGTERM))
        killer.start()
        try:
            assert cli.main(["run", "--config", str(cfg)]) == 0
        finally:
            killer.cancel()
        helper.join(2.0)
        assert got == [] and len(stages.configs) == 2  # built, then reloaded with the edit
        assert stages.configs[0].link.heartbeat_hz == 20.0 and stages.configs[1].link.heartbeat_hz == 50.0
        assert notifier.count("RELOADING=1") == 1
    finally:
        signal.signal(signal.SIGHUP, previous)
