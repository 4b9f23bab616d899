"""The unit's hardening: `systemd-analyze security --offline=yes` rates the shipped and generated
units at most 2.9 ("OK"), the settings that give that score are there, and none of them takes away
what the service needs: the device classes of cameras, serial ports and an OAK, the groups that
own them, the socket families, and every system call an `edge run` makes (traced with strace,
checked against systemd's own definition of the allowed sets), with no writable-and-executable
memory (MemoryDenyWriteExecute)."""

from __future__ import annotations

import argparse
import functools
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from edge.install import add_service_parser, verify_unit
from tests.edge.unit_text import unit_values as settings

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "systemd" / "edge.service"
MAX_EXPOSURE = 2.9

needs_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                   reason="systemd-analyze not installed (apt-get install systemd)")


def score(unit: Path) -> float:
    proc = subprocess.run(["systemd-analyze", "security", "--offline=yes", "--no-pager", str(unit)],
                          capture_output=True, text=True, check=False)
    found = re.search(r"Overall exposure level for \S+:\s*([0-9.]+)", proc.stdout + proc.stderr)
    if found is None:
        pytest.skip(f"this systemd-analyze gives no offline score: {(proc.stdout + proc.stderr).strip()[-200:]}")
    return float(found.group(1))


@needs_analyze
def test_shipped_unit_scores_ok():
    assert score(UNIT) <= MAX_EXPOSURE


@needs_analyze
def test_a_generated_unit_with_network_peers_scores_ok(tmp_path):
    from edge.unit import render_unit

    unit = tmp_path / "edge.service"
    unit.write_text(render_unit("/srv/robot", "/etc/edgerange/config.yaml", ["192.168.7.20", "fd00::5"]))
    assert score(unit) <= MAX_EXPOSURE
    assert "IPAddressAllow=localhost 192.168.7.20 fd00::5\n" in unit.read_text()
    assert verify_unit(unit) == (0, "")


@needs_analyze
def test_verify_fails_a_unit_over_the_exposure_limit(tmp_path, capsys):
    p = argparse.ArgumentParser(prog="edge")
    add_service_parser(p.add_subparsers(dest="command", required=True))
    weak = tmp_path / "edge.service"
    weak.write_text("\n".join(line for line in UNIT.read_text().splitlines()
                              if not line.startswith(("SystemCall", "Capability", "PrivateUsers", "IPAddress"))) + "\n")
    args = p.parse_args(["service", "verify", str(weak)])
    assert args.func(args) == 1
    out = capsys.readouterr().out
    assert "exposure" in out and "FAILED" in out
    args = p.parse_args(["service", "verify", str(UNIT)])
    assert args.func(args) == 0


def test_hardening_settings_are_in_the_unit():
    v = settings(UNIT.read_text())
    want = {"SystemCallArchitectures": ["native"], "CapabilityBoundingSet": [""], "AmbientCapabilities": [""],
            "ProtectProc": ["invisible"], "ProcSubset": ["pid"], "PrivateUsers": ["yes"],
            "MemoryDenyWriteExecute": ["yes"], "UMask": ["0077"], "IPAddressDeny": ["any"],
            "IPAddressAllow": ["localhost"], "DevicePolicy": ["closed"], "NoNewPrivileges": ["yes"]}
    for key, value in want.items():
        assert v.get(key) == value, key
    assert v["SystemCallFilter"][0] == "@system-service" and "~@privileged" in v["SystemCallFilter"]


def test_the_hardening_keeps_the_devices_the_service_opens():
    v = settings(UNIT.read_text())
    # PrivateDevices=yes would hide /dev/video*, /dev/tty* and /dev/bus/usb altogether.
    assert v.get("PrivateDevices", ["no"]) == ["no"]
    assert {"char-video4linux rw", "char-ttyACM rw", "char-ttyUSB rw", "char-usb_device rw"} <= set(v["DeviceAllow"])
    # The device nodes' groups (video, dialout, plugdev for the OAK's udev rule) stay the process's.
    assert set(v["SupplementaryGroups"][0].split()) == {"video", "dialout", "plugdev"}
    # journald/sd_notify, socket:// links, and libusb's hotplug monitor for the OAK.
    assert set(v["RestrictAddressFamilies"][0].split()) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}
    assert 'GROUP="plugdev"' in (REPO / "systemd" / "99-edgerange.rules").read_text()


@functools.lru_cache(maxsize=None)
def syscall_set(name: str) -> frozenset[str]:
    """The system calls of a systemd set (``@name``), recursively, as ``systemd-analyze`` lists them."""
    out = subprocess.run(["systemd-analyze", "syscall-filter", "--no-pager", name], capture_output=True, text=True,
                         check=True).stdout
    calls: set[str] = set()
    for line in out.splitlines()[1:]:
        item = line.strip()
        if item and not item.startswith("#"):
            calls |= syscall_set(item) if item.startswith("@") else {item}
    return frozenset(calls)


def allowed_syscalls() -> frozenset[str]:
    allowed: set[str] = set()
    for entry in settings(UNIT.read_text())["SystemCallFilter"]:
        deny = entry.startswith("~")
        names = set().union(*(syscall_set(n) if n.startswith("@") else {n} for n in entry.lstrip("~").split()))
        allowed = allowed - names if deny else allowed | names
    return frozenset(allowed)


# What V4L2 capture, termios serial ports, libusb (usbfs ioctls, netlink hotplug) and sd_notify use.
DEVICE_CALLS = {"openat", "ioctl", "read", "write", "poll", "ppoll", "select", "pselect6", "epoll_wait",
                "epoll_ctl", "mmap", "munmap", "socket", "bind", "connect", "sendmsg", "recvmsg", "getsockopt",
                "setsockopt", "eventfd2", "timerfd_create", "timerfd_settime", "pipe2", "fcntl", "flock",
                "clock_nanosleep", "futex", "clone3", "sched_getaffinity"}


@needs_analyze
def test_the_system_call_filter_allows_what_device_access_needs():
    assert DEVICE_CALLS - allowed_syscalls() == set()


def strace_works() -> bool:
    """strace is installed and may trace here (a container may forbid ptrace)."""
    return shutil.which("strace") is not None and subprocess.run(
        ["strace", "-f", "-qq", "-o", "/dev/null", sys.executable, "-c", "pass"], capture_output=True, check=False).returncode == 0


@needs_analyze
@pytest.mark.skipif(not strace_works(), reason="strace not installed (apt-get install strace) or not allowed to trace here")
def test_an_edge_run_makes_only_allowed_system_calls_and_no_writable_executable_memory(tmp_path):
    trace = tmp_path / "trace"
    proc = subprocess.run(["strace", "-f", "-qq", "-o", str(trace), sys.executable, "-m", "edge", "run", "--frames", "5"],
                          cwd=REPO, capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = trace.read_text()
    made = set(re.findall(r"^\d+\s+([a-z0-9_]+)\(", text, flags=re.M))
    assert {"openat", "mmap", "futex"} <= made  # the trace is of the run
    # Refused calls are answered with EPERM (SystemCallErrorNumber=EPERM); these the run tolerates.
    tolerated = {"fchown"}  # onnxruntime's usage-statistics database in $HOME
    assert made - allowed_syscalls() - tolerated == set()
    # MemoryDenyWriteExecute refuses memory that is writable and executable at once, and (with the
    # kernel's PR_SET_MDWE) memory that becomes executable later: the run maps code only from files.
    wx = [line for line in text.splitlines()
          if re.search(r"\b(mmap|mprotect|pkey_mprotect)\(.*PROT_WRITE\|PROT_EXEC", line)
          or re.search(r"\b(mprotect|pkey_mprotect)\(.*PROT_EXEC", line)
          or re.search(r"\bmmap\(.*PROT_EXEC.*MAP_ANONYMOUS", line)]
    assert wx == []
