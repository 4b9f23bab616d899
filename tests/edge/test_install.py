"""`edge service install` into a temporary root (every file checked), the repository's unit and
rules equal to their renders, and `systemd-analyze verify` of the unit where the tool exists."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import pytest
import yaml

from edge.config import load_config
from edge.errors import ConfigError
from edge.install import add_service_parser, install_service, render_udev_rules, render_unit, verify_unit
from tests.edge.unit_text import unit_values

REPO = Path(__file__).resolve().parents[2]


def service_cli(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="edge")
    add_service_parser(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(argv)
    return args.func(args)


def test_install_into_a_root_writes_every_file(tmp_path, capsys):
    root = tmp_path / "root"
    rc = service_cli(["service", "install", "--root", str(root), "--prefix", "/opt/er", "--no-venv"])
    assert rc == 0
    printed = capsys.readouterr().out
    cfg = root / "etc/edgerange/config.yaml"
    unit = root / "etc/systemd/system/edge.service"
    rules = root / "etc/udev/rules.d/99-edgerange.rules"
    for f in (cfg, unit, rules):
        assert f.is_file() and f"wrote {f}" in printed
    assert cfg.read_text() == (REPO / "config" / "default.yaml").read_text()
    # The installed config works where it was put: the simulator's camera is packaged, no file to copy.
    assert load_config(cfg).camera.intrinsics is None
    assert not (root / "etc/edgerange/sim_camera.yaml").exists()
    values = unit_values(unit.read_text())
    assert values["ExecStart"] == ["/opt/er/venv/bin/python -m edge run --config /etc/edgerange/config.yaml"]
    assert unit.read_text() == render_unit("/opt/er")
    assert 'ATTRS{idVendor}=="03e7"' in rules.read_text()
    assert "skipped: user edgerange: not created under --root" in printed
    assert "skipped: venv /opt/er/venv: not created" in printed
    assert not (root / "opt/er/venv").exists()


def test_install_copies_relative_files_of_a_given_config(tmp_path):
    src = tmp_path / "robot"
    (src / "cal").mkdir(parents=True)
    shutil.copy(REPO / "config" / "sim_camera.yaml", src / "cal" / "cam.yaml")
    data = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    data["camera"]["intrinsics"] = "cal/cam.yaml"
    (src / "robot.yaml").write_text(yaml.safe_dump(data))
    root = tmp_path / "root"
    report = install_service(config=src / "robot.yaml", root=root, create_venv=False)
    copied = root / "etc/edgerange/cal/cam.yaml"
    assert copied in report.files and copied.read_bytes() == (src / "cal" / "cam.yaml").read_bytes()
    assert load_config(root / "etc/edgerange/config.yaml").camera.intrinsics == copied


def test_existing_config_is_kept_unless_forced(tmp_path):
    root = tmp_path / "root"
    install_service(root=root, create_venv=False)
    cfg = root / "etc/edgerange/config.yaml"
    cfg.write_text(cfg.read_text() + "# local edit\n")
    report = install_service(root=root, create_venv=False)
    assert cfg.read_text().endswith("# local edit\n") and any("exists" in s for s in report.skipped)
    install_service(root=root, create_venv=False, force=True)
    assert not cfg.read_text().endswith("# local edit\n")


def test_venv_is_made_with_the_injected_runner(tmp_path, monkeypatch):
    from edge import install as inst

    monkeypatch.setattr(inst, "_closed_to_others", lambda path: None)  # whatever folder this Python is in
    calls = []
    report = install_service(root=tmp_path / "root", prefix="/opt/x", runner=lambda cmd: calls.append(list(cmd)) or 0)
    venv = str(tmp_path / "root/opt/x/venv")
    assert calls[0][1:] == ["-m", "venv", venv]
    assert calls[1][:4] == [f"{venv}/bin/python", "-m", "pip", "install"] and calls[1][-1] == str(REPO)
    assert calls == report.commands[: len(calls)]


@pytest.mark.parametrize("kw,match", [({"config": Path("/nope/robot.yaml")}, "file not found"), ({"prefix": "opt/x"}, "absolute")])
def test_bad_arguments_are_config_errors(tmp_path, kw, match):
    with pytest.raises(ConfigError, match=match):
        install_service(root=tmp_path, create_venv=False, **kw)


def test_a_broken_config_is_refused_before_anything_is_written(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("link: {baudrat: 9600}\n")
    with pytest.raises(ConfigError, match="baudrat"):
        install_service(config=bad, root=tmp_path / "root", create_venv=False)
    assert not (tmp_path / "root/etc/systemd").exists()


def test_repository_files_are_the_renders_for_the_default_prefix():
    assert (REPO / "systemd" / "edge.service").read_text() == render_unit()
    assert (REPO / "systemd" / "99-edgerange.rules").read_text() == render_udev_rules()


def test_unit_has_the_required_settings():
    v = unit_values(render_unit())
    expected = {"Type": ["notify"], "NotifyAccess": ["main"], "Restart": ["on-failure"], "User": ["edgerange"],
                "NoNewPrivileges": ["yes"], "ProtectSystem": ["strict"], "ProtectHome": ["yes"], "PrivateTmp": ["yes"],
                "StateDirectory": ["edgerange"], "LogsDirectory": ["edgerange"], "ExecReload": ["/bin/kill -HUP $MAINPID"]}
    for key, want in expected.items():
        assert v.get(key) == want, key
    assert set(v["SupplementaryGroups"][0].split()) == {"dialout", "video", "plugdev"}
    assert "WatchdogSec" in v and {"char-ttyACM rw", "char-video4linux rw", "char-usb_device rw"} <= set(v["DeviceAllow"])


needs_systemd = pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")


@needs_systemd
def test_shipped_unit_passes_systemd_analyze_verify():
    assert verify_unit(REPO / "systemd" / "edge.service") == (0, "")


@needs_systemd
@pytest.mark.parametrize("old,new,word", [("WatchdogSec=", "WatchdogSek=", "Unknown key"), ("Type=notify", "Type=notifyy", "service type")])
def test_verify_catches_a_broken_unit(tmp_path, capsys, old, new, word):
    bad = tmp_path / "edge.service"
    bad.write_text(render_unit().replace(old, new))
    rc, out = verify_unit(bad)
    assert word in out
    assert service_cli(["service", "verify", str(bad)]) == 1
    assert "FAILED" in capsys.readouterr().out


def test_the_units_documentation_is_the_manual_the_install_puts_there(tmp_path, monkeypatch):
    from edge import install as inst

    root = tmp_path / "root"
    install_service(root=root, prefix="/opt/er", create_venv=False)
    assert unit_values((root / "etc/systemd/system/edge.service").read_text())["Documentation"] == ["file:/opt/er/INSTALL.md"]
    assert (root / "opt/er/INSTALL.md").read_text() == (REPO / "systemd" / "INSTALL.md").read_text()
    # A copy of the package without its manual writes no Documentation= that names a missing file.
    monkeypatch.setattr(inst, "__file__", str(tmp_path / "site-packages" / "edge" / "install.py"))
    install_service(root=tmp_path / "bare", prefix="/opt/er", create_venv=False)
    assert "Documentation" not in unit_values((tmp_path / "bare/etc/systemd/system/edge.service").read_text())
    assert not (tmp_path / "bare/opt/er/INSTALL.md").exists()


def test_the_manual_is_package_data(tmp_path):
    """What a wheel holds: setuptools' build_py (which bdist_wheel runs) puts the manual into the package."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", "from setuptools import setup; setup()", "-q", "build_py", "-d", str(tmp_path)],
                          cwd=REPO, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    built = tmp_path / "edge" / "data" / "INSTALL.md"
    assert not built.is_symlink() and built.read_text() == (REPO / "systemd" / "INSTALL.md").read_text()
