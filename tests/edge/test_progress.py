"""The live line on a terminal (status of `edge run`, progress of long commands) and log lines:
a log record erases the live line first, so it starts at column 0; progress off a terminal is
a plain line every tenth of the work."""

from __future__ import annotations

import io
import logging
from types import SimpleNamespace

import pytest

from edge import cli, progress


class FakeTTY(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def tty(monkeypatch):
    """A terminal as stderr (set in the test itself: pytest's capture resets sys.stderr after set-up)."""
    stream = FakeTTY()
    yield lambda: monkeypatch.setattr("sys.stderr", stream) or stream
    logging.getLogger().handlers[:] = []
    progress.enable(None)


def _fake_pipeline():
    # the attributes the status line reads; the link is one that reads nothing from the far end
    return SimpleNamespace(fps=lambda: 42.0, latency_ms=lambda: 12.5, stats=SimpleNamespace(methods_disagree=0),
                           link=SimpleNamespace())


def test_a_log_line_erases_the_status_line_before_it_is_written(tty, monkeypatch):
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    monkeypatch.delenv("INVOCATION_ID", raising=False)
    tty = tty()
    cli.setup_logging("INFO")
    status = cli._StatusLine(tty)
    status.update(_fake_pipeline(), SimpleNamespace(targets=()))
    logging.getLogger("edge.test").info("status summary")
    text = tty.getvalue()
    status_at = text.index("42.0 fps")
    log_at = text.index("INFO edge.test: status summary")
    between = text[status_at:log_at]
    # The status text, then carriage return + erase-line, then the log line from column 0.
    assert "\r\x1b[K" in between
    line_start = text.rindex("\r\x1b[K", 0, log_at) + len("\r\x1b[K")
    assert "fps" not in text[line_start:log_at]
    # The next update redraws the status line after the log line.
    status._last = 0.0
    status.update(_fake_pipeline(), SimpleNamespace(targets=()))
    assert tty.getvalue().rindex("42.0 fps") > log_at


def test_progress_on_a_terminal_is_one_line_erased_by_logging(tty, monkeypatch):
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    monkeypatch.delenv("INVOCATION_ID", raising=False)
    tty = tty()
    cli.setup_logging("INFO")
    p = progress.Progress("board search", 3, stream=tty, min_interval_s=0.0)
    p.step("a.png: found")
    logging.getLogger("edge.test").warning("a.png: blurred")
    p.step()
    p.step()
    p.close()
    text = tty.getvalue()
    assert "board search: 1/3 a.png: found\r\x1b[K" in text
    assert "board search: 3/3" in text and text.endswith("\n")


def test_progress_off_a_terminal_prints_a_line_every_tenth_and_at_the_end():
    out = io.StringIO()
    p = progress.Progress("eval", 25, stream=out)
    for _ in range(25):
        p.step()
    p.close()
    assert out.getvalue().splitlines() == [f"eval: {i}/25" for i in (2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 25)]


def test_track_reports_nothing_until_enabled():
    out = io.StringIO()
    assert list(progress.track([1, 2, 3], "quiet")) == [1, 2, 3]
    progress.enable(out)
    try:
        assert list(progress.track([1, 2, 3], "loud")) == [1, 2, 3]
    finally:
        progress.enable(None)
    assert out.getvalue().splitlines() == ["loud: 1/3", "loud: 2/3", "loud: 3/3"]
