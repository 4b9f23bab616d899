"""CLI plumbing: logging fit for journald, usage errors, quiet exit on a closed pipe."""

from __future__ import annotations

import logging
import subprocess
import sys

import pytest

from edge import cli


@pytest.fixture
def restore_logging():
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def _emit(capsys, env_on: bool, monkeypatch) -> str:
    if env_on:
        monkeypatch.setenv("JOURNAL_STREAM", "8:12345")
    else:
        monkeypatch.delenv("JOURNAL_STREAM", raising=False)
        monkeypatch.delenv("INVOCATION_ID", raising=False)
    cli.setup_logging("DEBUG")
    log = logging.getLogger("edge.test")
    log.warning("camera %s lost", "/dev/video0")
    log.debug("detail")
    return capsys.readouterr().err


def test_journald_lines_carry_syslog_priorities_and_no_colour(capsys, monkeypatch, restore_logging):
    err = _emit(capsys, True, monkeypatch)
    lines = err.splitlines()
    assert lines == ["<4>WARNING edge.test: camera /dev/video0 lost", "<7>DEBUG edge.test: detail"]
    assert "\x1b[" not in err


def test_terminal_lines_have_timestamps(capsys, monkeypatch, restore_logging):
    err = _emit(capsys, False, monkeypatch)
    first = err.splitlines()[0]
    assert first.endswith("WARNING edge.test: camera /dev/video0 lost") and first[:4].isdigit()


def test_unknown_command_is_a_usage_error():
    with pytest.raises(SystemExit) as exc:
        cli.main(["frobnicate"])
    assert exc.value.code == 2


def test_check_config_bad_file_exits_2(tmp_path, capsys):
    p = tmp_path / "robot.yaml"
    p.write_text("detector:\n  confidence: 1.7\n")
    assert cli.main(["check-config", str(p)]) == 2
    assert "robot.yaml: detector.confidence: 1.7 is not between 0 and 1" in capsys.readouterr().err


def test_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "edge", "--help"], capture_output=True, text=True, check=True).stdout
    for command in ("run", "measure", "monitor", "bench", "eval", "check-config", "calibrate", "service"):
        assert command in out


def test_a_ranging_setup_that_cannot_work_fails_before_the_loop(tmp_path, capsys):
    # Valid YAML and schema, but a camera looking straight down has no heading on the floor for
    # the row curve: `edge run` must say so and exit 2, not skip every frame forever.
    p = tmp_path / "robot.yaml"
    p.write_text(
        "source: {url: 'sim://warehouse?fps=0'}\n"
        "camera: {mount: {z_m: 1.0, pitch_deg: 90}}\n"
        "ranging:\n"
        "  box: {method: row_curve, row_curve: {model: poly3, coeffs: [1, 0.01, 0, 0], valid_rows: [100, 400], rms_m: 0.01}}\n"
    )
    assert cli.main(["run", "--config", str(p), "--frames", "1"]) == 2
    err = capsys.readouterr().err
    assert "robot.yaml: ranging.box: row_curve" in err and "straight down" in err


def test_log_level_may_follow_the_command():
    args = cli.build_parser().parse_args(["run", "--frames", "3", "--log-level", "DEBUG"])
    assert args.log_level == "DEBUG" and args.frames == 3
    assert cli.build_parser().parse_args(["--log-level", "ERROR", "run"]).log_level == "ERROR"
    assert cli.build_parser().parse_args(["run"]).log_level is None


def test_the_cli_waits_for_a_camera_thread_that_is_still_closing_but_not_for_a_stuck_one():
    import threading
    import time

    done = threading.Event()

    def closing(seconds: float) -> None:
        time.sleep(seconds)
        done.set()

    t = threading.Thread(target=closing, args=(0.4,), name="capture:slow", daemon=True)
    t.start()
    t0 = time.monotonic()
    assert cli.await_native_threads(3.0) and done.is_set() and not t.is_alive()
    assert time.monotonic() - t0 < 2.0
    release = threading.Event()
    other = threading.Thread(target=release.wait, args=(5.0,), name="someone-else", daemon=True)
    other.start()
    t0 = time.monotonic()
    assert cli.await_native_threads(3.0) and time.monotonic() - t0 < 0.5  # not a camera's: not waited for
    stuck = threading.Thread(target=release.wait, args=(5.0,), name="close:stuck", daemon=True)
    stuck.start()
    try:
        assert cli.await_native_threads(3.0, before=frozenset({stuck}))  # running before the command: not its own
        t0 = time.monotonic()
        assert not cli.await_native_threads(0.3)  # gives up on a stuck camera after the timeout
        assert 0.25 < time.monotonic() - t0 < 1.0
    finally:
        release.set()
