"""``edge service install | verify``: put edgerange on a robot as a systemd service.

``install`` creates the ``edgerange`` system user (in ``dialout``, ``video`` and ``plugdev``),
a virtual environment at ``PREFIX/venv`` with this package installed, ``/etc/edgerange/config.yaml``
(with the calibration, model and curve files it names by relative path copied alongside), the
unit ``/etc/systemd/system/edge.service`` and the udev rules ``/etc/udev/rules.d/99-edgerange.rules``.
Every path is under ``--root`` (default ``/``), so tests and packagers install into a tree.
Commands (useradd, pip, systemctl) go through an injectable runner; under ``--root`` other than
``/`` or when not run as root, the user is not created (logged).

The unit and the rules are rendered here (:func:`render_unit`, :func:`render_udev_rules`);
``systemd/edge.service`` and ``systemd/99-edgerange.rules`` in the repository are the renders
for the default prefix (a test keeps them equal).
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

from edge.errors import ConfigError, EdgeError

log = logging.getLogger(__name__)

__all__ = ["InstallReport", "add_service_parser", "install_service", "render_udev_rules", "render_unit", "verify_unit"]

USER = "edgerange"
GROUPS = ("dialout", "video", "plugdev")
DEFAULT_PREFIX = "/opt/edgerange"
CONFIG_DIR = "/etc/edgerange"
UNIT_PATH = "/etc/systemd/system/edge.service"
RULES_PATH = "/etc/udev/rules.d/99-edgerange.rules"
WATCHDOG_S = 10

Runner = Callable[[Sequence[str]], int]


def render_unit(prefix: str = DEFAULT_PREFIX, config_path: str = f"{CONFIG_DIR}/config.yaml") -> str:
    """The systemd unit for an install at ``prefix`` reading ``config_path``."""
    return f"""\
# edgerange: capture, detect, range and send targets to the robot's MCU.
# Installed by `edge service install`; see systemd/INSTALL.md.
[Unit]
Description=edgerange edge ranging service
Documentation=file:{prefix}/INSTALL.md
After=network.target systemd-udev-settle.service
Wants=network.target
StartLimitIntervalSec=0

[Service]
Type=notify
NotifyAccess=main
ExecStart={prefix}/venv/bin/edge run --config {config_path}
ExecReload=/bin/kill -HUP $MAINPID
# READY=1 comes after the first frame went out; model loading on a small board can take a while.
TimeoutStartSec=90
TimeoutStopSec=5
# WATCHDOG=1 is sent only while frames are processed (or the camera is being reopened).
WatchdogSec={WATCHDOG_S}s
Restart=on-failure
RestartSec=3s
User={USER}
Group={USER}
SupplementaryGroups={' '.join(GROUPS)}
Environment=PYTHONUNBUFFERED=1
Environment=HOME=/var/lib/edgerange
WorkingDirectory=/var/lib/edgerange
StateDirectory=edgerange
LogsDirectory=edgerange
CacheDirectory=edgerange
# Hardening: read-only system, no home directories, private /tmp, no privilege gain.
NoNewPrivileges=yes
ProtectSystem=strict
ProtectHome=yes
PrivateTmp=yes
ProtectKernelTunables=yes
ProtectKernelModules=yes
ProtectKernelLogs=yes
ProtectControlGroups=yes
ProtectHostname=yes
ProtectClock=yes
RestrictSUIDSGID=yes
RestrictRealtime=yes
RestrictNamespaces=yes
LockPersonality=yes
RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK
# Devices: serial ports (USB CDC, USB serial, UARTs), V4L2 cameras, raw USB (Luxonis OAK).
DevicePolicy=closed
DeviceAllow=char-ttyACM rw
DeviceAllow=char-ttyUSB rw
DeviceAllow=char-ttyS rw
DeviceAllow=char-ttyAMA rw
DeviceAllow=char-video4linux rw
DeviceAllow=char-usb_device rw
DeviceAllow=/dev/bus/usb rw

[Install]
WantedBy=multi-user.target
"""


def render_udev_rules() -> str:
    """udev rules: Luxonis OAK devices readable by plugdev, and an example stable MCU symlink."""
    return """\
# edgerange udev rules (installed by `edge service install` as /etc/udev/rules.d/99-edgerange.rules).
# Reload after editing: sudo udevadm control --reload-rules && sudo udevadm trigger

# Luxonis OAK cameras (Movidius MyriadX, USB vendor 03e7; boot-loader and booted states).
SUBSYSTEM=="usb", ATTRS{idVendor}=="03e7", MODE="0660", GROUP="plugdev"

# Example: a stable name for the MCU's serial port, /dev/edgerange-mcu, whatever ttyACM number
# it gets. Find your board's ids with `udevadm info -a -n /dev/ttyACM0 | grep -E 'idVendor|idProduct|serial'`,
# put them here (0483:5740 is an STM32 virtual COM port), uncomment, and set link.url: /dev/edgerange-mcu.
#SUBSYSTEM=="tty", ATTRS{idVendor}=="0483", ATTRS{idProduct}=="5740", SYMLINK+="edgerange-mcu", GROUP="dialout", MODE="0660"
"""


# ----- installing ------------------------------------------------------------------------------
@dataclass
class InstallReport:
    """What an install did: files written, commands run, steps skipped and why."""

    files: list[Path] = field(default_factory=list)
    commands: list[list[str]] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


def _subprocess_runner(cmd: Sequence[str]) -> int:
    log.info("running: %s", " ".join(cmd))
    return subprocess.run(list(cmd), check=False).returncode


def _under(root: Path, absolute: str) -> Path:
    return root / absolute.lstrip("/")


def _source_tree() -> Optional[Path]:
    """The checkout this package runs from (it has pyproject.toml), or None for an installed wheel."""
    here = Path(__file__).resolve().parents[1]
    return here if (here / "pyproject.toml").is_file() else None


def _relative_files(raw: dict) -> list[str]:
    """Relative paths the config names (calibration, stereo calibration, model, curve files)."""
    def get(*keys):
        node = raw
        for k in keys:
            node = node.get(k) if isinstance(node, dict) else None
        return node

    found = [get("camera", "intrinsics"), get("camera", "stereo", "calibration"), get("detector", "model")]
    ranging = raw.get("ranging") if isinstance(raw.get("ranging"), dict) else {}
    found += [e.get("curve_file") for e in ranging.values() if isinstance(e, dict)]
    return [p for p in found if isinstance(p, str) and not os.path.isabs(os.path.expanduser(p))]


def _install_config(src: Path, etc_dir: Path, report: InstallReport, force: bool) -> Path:
    import yaml

    from edge.config import load_config

    load_config(src)  # refuse a broken config now (ConfigError, exit 2), not at the first start
    dest = etc_dir / "config.yaml"
    if dest.exists() and not force:
        report.skipped.append(f"{dest} exists (kept; --force replaces it)")
        return dest
    raw = yaml.safe_load(src.read_text(encoding="utf-8")) or {}
    etc_dir.mkdir(parents=True, exist_ok=True)
    for rel in _relative_files(raw):
        target = etc_dir / rel
        if os.path.normpath(rel).startswith(".."):
            report.skipped.append(f"{rel}: outside the config's folder, not copied; give an absolute path")
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src.parent / rel, target)
        report.files.append(target)
    shutil.copy2(src, dest)
    report.files.append(dest)
    return dest


def _write(path: Path, text: str, report: InstallReport, mode: int = 0o644) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    path.chmod(mode)
    report.files.append(path)


def _create_user(run: Runner, report: InstallReport) -> None:
    import grp
    import pwd

    for g in GROUPS:
        try:
            grp.getgrnam(g)
        except KeyError:
            report.commands.append(["groupadd", "--system", g])
            run(["groupadd", "--system", g])
    try:
        pwd.getpwnam(USER)
    except KeyError:
        cmd = ["useradd", "--system", "--user-group", "--home-dir", "/var/lib/edgerange", "--no-create-home",
               "--shell", "/usr/sbin/nologin", "--comment", "edgerange service", USER]
        report.commands.append(cmd)
        if run(cmd) != 0:
            raise EdgeError(f"useradd {USER} failed; create the user by hand (see systemd/INSTALL.md)")
    cmd = ["usermod", "--append", "--groups", ",".join(GROUPS), USER]
    report.commands.append(cmd)
    run(cmd)


def _create_venv(venv: Path, run: Runner, report: InstallReport, wheel: Optional[Path]) -> None:
    what = str(wheel) if wheel is not None else (str(_source_tree()) if _source_tree() else None)
    if what is None:
        from importlib.metadata import version

        what = f"edgerange=={version('edgerange')}"
    for cmd in ([sys.executable, "-m", "venv", str(venv)], [str(venv / "bin" / "python"), "-m", "pip", "install", "--upgrade", what]):
        report.commands.append(cmd)
        if run(cmd) != 0:
            raise EdgeError(f"`{' '.join(cmd)}` failed; fix the error above (or use --no-venv and install by hand)")


def install_service(
    *,
    prefix: str = DEFAULT_PREFIX,
    config: Optional[Path] = None,
    root: Path = Path("/"),
    create_user: bool = True,
    create_venv: bool = True,
    wheel: Optional[Path] = None,
    enable: bool = False,
    force: bool = False,
    runner: Optional[Runner] = None,
) -> InstallReport:
    """Install the service under ``root``; see the module docstring. Raises EdgeError."""
    from edge.config import default_config_path

    if not prefix.startswith("/"):
        raise ConfigError(f"--prefix {prefix!r}: must be an absolute path (e.g. {DEFAULT_PREFIX})")
    run = runner or _subprocess_runner
    root = Path(root)
    real = root.resolve() == Path("/")
    report = InstallReport()
    src = Path(config) if config is not None else default_config_path()
    if not src.is_file():
        raise ConfigError(f"--config {src}: file not found")
    if create_user and not real:
        report.skipped.append(f"user {USER}: not created under --root {root} (create it on the robot)")
    elif create_user and os.geteuid() != 0:
        report.skipped.append(f"user {USER}: not created (needs root; run with sudo)")
    elif create_user:
        _create_user(run, report)
    prefix_dir = _under(root, prefix)
    if create_venv:
        _create_venv(prefix_dir / "venv", run, report, wheel)
    else:
        report.skipped.append(f"venv {prefix}/venv: not created (--no-venv)")
    config_dest = _install_config(src, _under(root, CONFIG_DIR), report, force)
    _write(_under(root, UNIT_PATH), render_unit(prefix, f"{CONFIG_DIR}/config.yaml"), report)
    _write(_under(root, RULES_PATH), render_udev_rules(), report)
    notes = Path(__file__).resolve().parents[1] / "systemd" / "INSTALL.md"
    if notes.is_file():
        prefix_dir.mkdir(parents=True, exist_ok=True)
        shutil.copy2(notes, prefix_dir / "INSTALL.md")
        report.files.append(prefix_dir / "INSTALL.md")
    follow = [["systemctl", "daemon-reload"], ["udevadm", "control", "--reload-rules"], ["udevadm", "trigger"]]
    if enable:
        follow.append(["systemctl", "enable", "--now", "edge.service"])
    if real and os.geteuid() == 0:
        for cmd in follow:
            report.commands.append(cmd)
            run(cmd)
    else:
        report.skipped += [f"not run here: {' '.join(c)}" for c in follow]
    log.info("installed: config %s, unit %s", config_dest, _under(root, UNIT_PATH))
    return report


# ----- verifying -----------------------------------------------------------------------------
def verify_unit(unit: Path, *, runner: Optional[Callable[..., subprocess.CompletedProcess]] = None) -> tuple[int, str]:
    """``systemd-analyze verify`` of ``unit`` in a scratch root holding the host's unit folders
    and a stand-in for the ExecStart program, so a unit can be checked before it is installed.
    Returns (exit code, output): a clean unit gives ``(0, "")``; unknown keys and bad values are
    only warnings (exit 0 with output). Raises FileNotFoundError when systemd-analyze is missing."""
    tool = shutil.which("systemd-analyze")
    if tool is None:
        raise FileNotFoundError("systemd-analyze not found (apt-get install systemd)")
    text = Path(unit).read_text(encoding="utf-8")
    exes = [line.split("=", 1)[1].lstrip("-@:+!").split()[0] for line in text.splitlines()
            if line.startswith("Exec") and "=" in line and line.split("=", 1)[1].strip()]
    run = runner or subprocess.run
    with tempfile.TemporaryDirectory(prefix="edge-verify-") as tmp:
        scratch = Path(tmp)
        for d in ("/usr/lib/systemd/system", "/lib/systemd/system", "/etc/systemd/system"):
            if Path(d).is_dir() and not Path(d).is_symlink():
                shutil.copytree(d, _under(scratch, d), symlinks=True, dirs_exist_ok=True,
                                ignore=lambda _d, names: [n for n in names if n == Path(unit).name])
        for exe in exes:  # stand-ins for the programs the unit runs (ExecStart=, ExecReload=, ...)
            if exe.startswith("/"):
                stub = _under(scratch, exe)
                stub.parent.mkdir(parents=True, exist_ok=True)
                stub.write_text("#!/bin/sh\n")
                stub.chmod(0o755)
        dest = _under(scratch, f"/etc/systemd/system/{Path(unit).name}")
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(text, encoding="utf-8")
        proc = run([tool, "verify", f"--root={scratch}", f"/etc/systemd/system/{Path(unit).name}"],
                   capture_output=True, text=True, check=False)
    out = ((proc.stdout or "") + (proc.stderr or "")).replace(str(scratch), "")
    return proc.returncode, out.strip()


# ----- CLI -------------------------------------------------------------------------------------
def _cmd_install(args) -> int:
    report = install_service(
        prefix=args.prefix, config=Path(args.config) if args.config else None, root=Path(args.root),
        create_user=not args.no_user, create_venv=not args.no_venv, wheel=Path(args.wheel) if args.wheel else None,
        enable=args.enable, force=args.force,
    )
    for f in report.files:
        print(f"wrote {f}")
    for s in report.skipped:
        print(f"skipped: {s}")
    if not args.enable:
        print("next: sudo systemctl daemon-reload && sudo systemctl enable --now edge.service; "
              "logs: journalctl -u edge -f")
    return 0


def _cmd_verify(args) -> int:
    try:
        rc, out = verify_unit(Path(args.unit))
    except FileNotFoundError as exc:
        print(f"edge service verify: {exc}; skipped", file=sys.stderr)
        return 0 if args.skip_missing else 1
    if out:
        print(out, file=sys.stderr)
    clean = rc == 0 and not out  # systemd-analyze only warns (exit 0) about unknown keys and bad values
    print(f"{args.unit}: {'OK' if clean else 'FAILED'}")
    return 0 if clean else 1


def add_service_parser(subparsers) -> argparse.ArgumentParser:
    """``edge service install|verify`` on the CLI's subparsers."""
    sp = subparsers.add_parser("service", help="install or check the systemd service")
    sub = sp.add_subparsers(dest="service_command", required=True, metavar="ACTION")
    i = sub.add_parser("install", help="user, venv, /etc/edgerange/config.yaml, unit and udev rules")
    i.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"install folder (default {DEFAULT_PREFIX})")
    i.add_argument("--config", help="config to install as /etc/edgerange/config.yaml (default: the embedded default)")
    i.add_argument("--root", default="/", help="install into this tree instead of / (packaging, tests)")
    i.add_argument("--no-user", action="store_true", help=f"do not create the {USER} user")
    i.add_argument("--no-venv", action="store_true", help="do not create PREFIX/venv")
    i.add_argument("--wheel", help="install this wheel into the venv (default: this source tree)")
    i.add_argument("--enable", action="store_true", help="systemctl enable --now edge.service afterwards")
    i.add_argument("--force", action="store_true", help="replace an existing /etc/edgerange/config.yaml")
    i.set_defaults(func=_cmd_install)
    v = sub.add_parser("verify", help="systemd-analyze verify a unit file (before installing it)")
    v.add_argument("unit", nargs="?", default=str(Path(__file__).resolve().parents[1] / "systemd" / "edge.service"))
    v.add_argument("--skip-missing", action="store_true", help="exit 0 when systemd-analyze is not installed")
    v.set_defaults(func=_cmd_verify)
    return sp


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m edge.install install|verify ...``: the same as ``edge service ...``."""
    p = argparse.ArgumentParser(prog="python -m edge.install")
    add_service_parser(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["service", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args) or 0)
    except EdgeError as exc:
        print(f"edge: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
