"""The systemd unit and udev rules of the edgerange service, and the checks on what goes into them.

:func:`render_unit` writes the unit for an install prefix, hardened so that
``systemd-analyze security --offline=yes`` rates it at most :data:`MAX_EXPOSURE` while the service
can still open V4L2 cameras, serial ports, a Luxonis OAK over USB and the network peers its config
names (:func:`network_peers`). Every value that goes into the unit passes :func:`unit_path` or is
an IP address, so no input can add a line or a setting to the unit. :func:`exposure` runs
``systemd-analyze security`` on a unit file and returns its overall score.
"""

from __future__ import annotations

import ipaddress
import re
import shutil
import subprocess
from pathlib import Path
from typing import Callable, Iterable, Optional
from urllib.parse import urlsplit

from edge.errors import ConfigError

__all__ = ["MAX_EXPOSURE", "exposure", "network_peers", "render_udev_rules", "render_unit", "unit_path"]

USER = "edgerange"
GROUPS = ("dialout", "video", "plugdev")
DEFAULT_PREFIX = "/opt/edgerange"
CONFIG_DIR = "/etc/edgerange"
WATCHDOG_S = 10
#: The highest ``systemd-analyze security`` exposure the shipped and generated units may have ("OK").
MAX_EXPOSURE = 2.9

# A path in a unit: absolute, made of portable file-name characters only. Anything else (spaces,
# quotes, `%` specifiers, `$` variables, `;`, backslashes, newlines and other control characters)
# would be interpreted by systemd or could start a new setting.
_PATH_PART = re.compile(r"[A-Za-z0-9_.+@-]+")
_MAX_PATH = 200

# Source schemes that reach a host over IP, and link schemes (pyserial) that do.
_NETWORK_SOURCES = ("rtsp", "rtsps", "rtmp", "http", "https", "udp", "tcp", "srt")
_NETWORK_LINKS = ("socket", "rfc2217")
# ProtectHome= values a unit may have, and what the unit's comment says of each.
_HOME_WORDS = {"yes": "no home directories", "read-only": "home directories read-only (the venv's Python is there)"}


def unit_path(value: object, what: str) -> str:
    """``value`` if it is an absolute, normalised path of portable characters (``A-Z a-z 0-9 _ . + @ -``
    and ``/``), no ``.`` or ``..`` component, at most 200 characters; ConfigError naming ``what``
    otherwise."""
    if not isinstance(value, str):
        raise ConfigError(f"{what}: {value!r} is not a path")
    shown = repr(value[:80]) + ("..." if len(value) > 80 else "")
    if not value.startswith("/") or value == "/":
        raise ConfigError(f"{what} {shown}: must be an absolute path below / (e.g. {DEFAULT_PREFIX})")
    if len(value) > _MAX_PATH:
        raise ConfigError(f"{what} {shown}: longer than {_MAX_PATH} characters")
    parts = value[1:].split("/")
    for part in parts:
        if part in ("", ".", ".."):
            raise ConfigError(f"{what} {shown}: must be a normalised path (no empty, '.' or '..' component)")
        if not _PATH_PART.fullmatch(part):
            bad = sorted({c for c in part if not _PATH_PART.fullmatch(c)})
            raise ConfigError(f"{what} {shown}: character(s) {''.join(bad)!r} are not allowed in a unit file "
                              "(letters, digits, _ . + @ - and / only)")
    return value


def _ip(host: str, what: str) -> str:
    try:
        return str(ipaddress.ip_address(host.strip("[]")))
    except ValueError:
        raise ConfigError(
            f"{what}: the service may reach only the IP addresses its config names (IPAddressDeny=any); "
            f"give {host!r} as an IP address, or allow it in a drop-in (see systemd/INSTALL.md, 'Devices and hardening')"
        ) from None


def network_peers(raw: dict) -> list[str]:
    """The IP addresses the config's link and sources connect to (``socket://``/``rfc2217://``
    links, network stream sources, an OAK PoE by address), beyond ``localhost``. A host name is a
    ConfigError: the unit allows IP traffic only to listed addresses, and DNS is not among them."""
    def get(section: str, key: str) -> Optional[str]:
        node = raw.get(section) if isinstance(raw, dict) else None
        value = node.get(key) if isinstance(node, dict) else None
        return value if isinstance(value, str) else None

    peers: list[str] = []
    wanted = [("link.url", get("link", "url"), _NETWORK_LINKS), ("source.url", get("source", "url"), _NETWORK_SOURCES),
              ("source.right_url", get("source", "right_url"), _NETWORK_SOURCES)]
    for what, url, schemes in wanted:
        if not url or "://" not in url:
            continue
        scheme = url.split("://", 1)[0].lower()
        if scheme == "oak" and what != "link.url":
            target = url.split("://", 1)[1].split("?", 1)[0].strip("/")
            try:
                peers.append(str(ipaddress.ip_address(target)))
            except ValueError:
                pass  # a USB device id, or the first device
            continue
        if scheme not in schemes:
            continue
        try:
            host = urlsplit(url).hostname
        except ValueError as exc:
            raise ConfigError(f"{what} {url!r}: {exc}") from None
        if host and host.lower() != "localhost":
            peers.append(_ip(host, f"{what} {url}"))
    peers = [p for p in peers if not ipaddress.ip_address(p).is_loopback]  # IPAddressAllow=localhost has them
    return sorted(set(peers), key=lambda a: (ipaddress.ip_address(a).version, ipaddress.ip_address(a)))


def render_unit(prefix: str = DEFAULT_PREFIX, config_path: str = f"{CONFIG_DIR}/config.yaml",
                peers: Iterable[str] = (), *, protect_home: str = "yes", manual: bool = True) -> str:
    """The systemd unit for an install at ``prefix`` reading ``config_path``, allowed to reach
    ``localhost`` and the IP addresses ``peers`` (see :func:`network_peers`), with
    ``ProtectHome=protect_home`` ("yes": home folders hidden; "read-only", for an interpreter that
    lies under one). With ``manual`` its ``Documentation=`` and comments name ``prefix/INSTALL.md``
    (the install puts the manual there); without, it has no ``Documentation=``. ConfigError on a
    value that may not go into a unit."""
    prefix = unit_path(prefix, "--prefix")
    config_path = unit_path(config_path, "config path")
    if protect_home not in _HOME_WORDS:
        raise ConfigError(f"ProtectHome={protect_home!r}: expected one of {', '.join(_HOME_WORDS)}")
    allow = " ".join(["localhost", *(_ip(p, "IPAddressAllow") for p in peers)])
    where = f"{prefix}/INSTALL.md" if manual else "systemd/INSTALL.md in edgerange's source"
    docs = f"Documentation=file:{prefix}/INSTALL.md\n" if manual else ""
    return f"""\
# edgerange: capture, detect, range and send targets to the robot's MCU.
# Installed by `edge service install`; see {where}.
[Unit]
Description=edgerange edge ranging service
{docs}After=network.target systemd-udev-settle.service
Wants=network.target
StartLimitIntervalSec=0

[Service]
Type=notify
NotifyAccess=main
ExecStart={prefix}/venv/bin/python -m edge run --config {config_path}
ExecReload=/bin/kill -HUP $MAINPID
# READY=1 comes after the first frame went out (or once the loop runs while a missing camera is
# waited for); model loading on a small board can take a while.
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
UMask=0077
# Hardening ({where}, 'Devices and hardening', says what each allows and how to loosen it).
# Files: read-only system, {_HOME_WORDS[protect_home]}, private /tmp, own mount table.
NoNewPrivileges=yes
ProtectSystem=strict
ProtectHome={protect_home}
PrivateTmp=yes
PrivateMounts=yes
ProtectKernelTunables=yes
ProtectKernelModules=yes
ProtectKernelLogs=yes
ProtectControlGroups=yes
ProtectHostname=yes
ProtectClock=yes
# Other processes and users: only its own processes in /proc, no other /proc files, a user
# namespace that maps only root and {USER} (its groups still grant access to the devices).
ProtectProc=invisible
ProcSubset=pid
PrivateUsers=yes
RemoveIPC=yes
# No capabilities, no new ones, no SUID/SGID files, no realtime, no namespaces, no W+X memory.
CapabilityBoundingSet=
AmbientCapabilities=
RestrictSUIDSGID=yes
RestrictRealtime=yes
RestrictNamespaces=yes
LockPersonality=yes
MemoryDenyWriteExecute=yes
# System calls: those of an ordinary service, less the privileged ones (refused with EPERM).
SystemCallArchitectures=native
SystemCallFilter=@system-service
SystemCallFilter=~@privileged
SystemCallErrorNumber=EPERM
# Sockets: journald and sd_notify (AF_UNIX), socket:// links and network cameras (AF_INET,
# AF_INET6), USB hotplug events for libusb, which an OAK needs to re-enumerate (AF_NETLINK).
RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK
# IP traffic only to this machine and to the addresses the config's link and sources name.
IPAddressDeny=any
IPAddressAllow={allow}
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


_EXPOSURE = re.compile(r"Overall exposure level for \S+:\s*([0-9]+(?:\.[0-9]+)?)")


def exposure(unit: Path, *, runner: Optional[Callable[..., subprocess.CompletedProcess]] = None) -> tuple[float, str]:
    """(overall exposure, full output) of ``systemd-analyze security --offline=yes unit``.
    FileNotFoundError when systemd-analyze is missing; RuntimeError when it gives no score (a
    systemd older than 250 has no ``--offline``)."""
    tool = shutil.which("systemd-analyze")
    if tool is None:
        raise FileNotFoundError("systemd-analyze not found (apt-get install systemd)")
    proc = (runner or subprocess.run)([tool, "security", "--offline=yes", "--no-pager", str(unit)],
                                      capture_output=True, text=True, check=False)
    out = (proc.stdout or "") + (proc.stderr or "")
    found = _EXPOSURE.search(out)
    if found is None:
        raise RuntimeError(f"systemd-analyze security --offline=yes {unit} gave no score: {out.strip()[-300:]}")
    return float(found.group(1)), out
