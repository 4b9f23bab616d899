"""`edge service verify` with no path checks the installed unit, or where there is none the unit
`edge service install` writes (rendered by the package, so an installed wheel has it too); a path
that is not a readable unit file is an error naming it, exit 2."""

from __future__ import annotations

import shutil

import pytest

from edge import install as inst
from edge.unit import render_unit

needs_systemd = pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")


@needs_systemd
def test_without_a_path_the_unit_install_writes_is_verified_where_none_is_installed(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(inst, "UNIT_PATH", str(tmp_path / "etc/systemd/system/edge.service"))
    monkeypatch.setattr(inst, "__file__", str(tmp_path / "site-packages/edge/install.py"))  # no checkout beside it
    assert inst.main(["verify"]) == 0
    out = capsys.readouterr().out
    assert "verifying the unit `edge service install` writes for /opt/edgerange" in out
    assert "edge.service (generated): OK" in out


@needs_systemd
def test_without_a_path_the_installed_unit_is_verified(tmp_path, monkeypatch, capsys):
    installed = tmp_path / "edge.service"
    installed.write_text(render_unit().replace("WatchdogSec=", "WatchdogSek="))
    monkeypatch.setattr(inst, "UNIT_PATH", str(installed))
    assert inst.main(["verify"]) == 1
    cap = capsys.readouterr()
    assert f"verifying the installed unit {installed}" in cap.out and f"{installed}: FAILED" in cap.out
    assert "Unknown key" in cap.err


@pytest.mark.parametrize("make,words", [
    (lambda p: p / "missing.service", "no such file"),
    (lambda p: p, "not a file"),
    (lambda p: (p / "edge.service").write_bytes(b"\xff\xfe[Unit]\n") and p / "edge.service", "not a unit file (not UTF-8"),
])
def test_a_path_that_is_not_a_unit_file_is_an_error_naming_it(tmp_path, capsys, make, words):
    path = make(tmp_path)
    assert inst.main(["verify", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"edge: error: {path}: {words}") and "Errno" not in err and "Traceback" not in err
