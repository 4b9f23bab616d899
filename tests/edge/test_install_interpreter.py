"""The interpreter the service runs is the one the install's venv links to: one under a home folder
gets a unit with ProtectHome=read-only (which `edge service verify` accepts) and a warning saying
how to keep ProtectHome=yes; one in a folder other users may not enter is refused before anything
is written. The install's report prints notes as notes, warnings on stderr, and next steps that
fit where it installed."""

from __future__ import annotations

import shutil

import pytest

from edge import install as inst
from edge.unit import MAX_EXPOSURE, exposure, render_unit
from tests.edge.unit_text import unit_values

PYENV_HOME = "/run/user/1000/pyenv/versions/3.11.7/bin/python3.11"  # a pyenv in a folder ProtectHome=yes hides


@pytest.fixture
def no_commands(monkeypatch):
    """The install's commands (venv, pip, compileall) recorded instead of run."""
    calls: list = []
    monkeypatch.setattr(inst, "_subprocess_runner", lambda cmd: calls.append(list(cmd)) or 0)
    return calls


def test_an_interpreter_under_home_gets_protect_home_read_only_and_a_warning(tmp_path, monkeypatch, capsys, no_commands):
    monkeypatch.setattr(inst, "_base_interpreter", lambda: PYENV_HOME)
    stage = tmp_path / "stage"
    assert inst.main(["install", "--root", str(stage)]) == 0
    cap = capsys.readouterr()
    unit = (stage / "etc/systemd/system/edge.service").read_text()
    assert unit_values(unit)["ProtectHome"] == ["read-only"]
    assert unit == render_unit(protect_home="read-only")
    warning = next(line for line in cap.err.splitlines() if "ProtectHome" in line)
    assert warning.startswith("edge service install: warning: ") and PYENV_HOME in warning
    assert "ProtectHome=read-only" in warning and "/usr/bin/python3" in warning
    assert "ProtectHome" not in cap.out
    # The relocation is a step done, noted; the next steps start with copying the tree onto the robot.
    assert "note: venv /opt/edgerange/venv: built in the staging tree and relocated" in cap.out
    assert "skipped: venv" not in cap.out
    nxt = next(line for line in cap.out.splitlines() if line.startswith("next: "))
    assert nxt.startswith(f"next: on the robot: sudo cp -a {stage}/. /")
    assert "create the user edgerange" in nxt and nxt.endswith("sudo systemctl enable --now edge.service")


def test_a_system_interpreter_keeps_protect_home_yes(tmp_path, monkeypatch, capsys, no_commands):
    monkeypatch.setattr(inst, "_base_interpreter", lambda: "/usr/bin/python3.11")
    monkeypatch.setattr(inst, "_closed_to_others", lambda path: None)
    report = inst.install_service(root=tmp_path / "stage")
    assert unit_values((tmp_path / "stage/etc/systemd/system/edge.service").read_text())["ProtectHome"] == ["yes"]
    assert report.warnings == []


def test_an_interpreter_the_service_user_cannot_reach_is_refused_before_anything_is_written(
        tmp_path, monkeypatch, capsys, no_commands):
    locked = tmp_path / "python"
    (locked / "bin").mkdir(parents=True)
    (locked / "bin/python3").write_text("")
    locked.chmod(0o700)
    monkeypatch.setattr(inst, "_base_interpreter", lambda: str(locked / "bin/python3"))
    stage = tmp_path / "stage"
    assert inst.main(["install", "--root", str(stage)]) == 2
    err = capsys.readouterr().err
    assert f"the venv's interpreter {locked}/bin/python3" in err and "(mode 0700) is closed to other users" in err
    assert "/usr/bin/python3 -m venv" in err and "Traceback" not in err
    assert not stage.exists() and no_commands == []


def test_the_first_folder_closed_to_others_is_named(tmp_path):
    assert inst._closed_to_others("/usr/bin/env") is None
    assert inst._closed_to_others("/usr/share/no-such-folder/python3") is None  # not there: nothing to judge
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o700)
    assert inst._closed_to_others(str(locked / "python3")).endswith("(mode 0700)")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_verify_accepts_the_read_only_unit(tmp_path, capsys):
    unit = tmp_path / "edge.service"
    unit.write_text(render_unit(protect_home="read-only"))
    assert inst.verify_unit(unit) == (0, "")
    try:
        score, _ = exposure(unit)
    except RuntimeError as exc:
        pytest.skip(str(exc))
    assert score <= MAX_EXPOSURE
    assert inst.main(["verify", str(unit)]) == 0 and f"{unit}: OK" in capsys.readouterr().out
