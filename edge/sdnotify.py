"""sd_notify for ``Type=notify`` services, without a dependency: one datagram per message to
``$NOTIFY_SOCKET`` (``@`` meaning the abstract namespace), and the watchdog interval systemd
asks for (``$WATCHDOG_USEC``, ``$WATCHDOG_PID``). :mod:`edge.service` says what is sent when."""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from typing import Mapping, Optional

log = logging.getLogger(__name__)

__all__ = ["Notifier", "watchdog_interval_s"]


def _socket_address(address: str) -> str:
    """``@name`` is a socket in the abstract namespace (a leading NUL byte on the wire)."""
    return "\0" + address[1:] if address.startswith("@") else address


class Notifier:
    """Sends sd_notify messages to ``address`` (``$NOTIFY_SOCKET``); a no-op without one.

    Send errors are logged once and never raised: the service must keep running when the
    manager's socket goes away.
    """

    def __init__(self, address: Optional[str] = None) -> None:
        self.address = address or None
        self._sock: Optional[socket.socket] = None
        self._warned = False
        self._lock = threading.Lock()

    @classmethod
    def from_env(cls, env: Mapping[str, str] = os.environ) -> "Notifier":
        return cls(env.get("NOTIFY_SOCKET"))

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, message: str) -> bool:
        """Send one message (``KEY=value`` lines); True when it went out."""
        if self.address is None:
            return False
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(message.encode("utf-8"), _socket_address(self.address))
                return True
            except OSError as exc:
                if not self._warned:
                    self._warned = True
                    log.warning("sd_notify to %s failed: %s", self.address, exc)
                return False

    def ready(self, status: Optional[str] = None) -> bool:
        return self.send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={text}")

    def reloading(self) -> bool:
        return self.send(f"RELOADING=1\nMONOTONIC_USEC={time.monotonic_ns() // 1000}")

    def stopping(self) -> bool:
        return self.send("STOPPING=1")

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


def watchdog_interval_s(env: Mapping[str, str] = os.environ, pid: Optional[int] = None) -> Optional[float]:
    """Half of ``$WATCHDOG_USEC`` in seconds (systemd's advice), or None when the watchdog is off
    or meant for another process (``$WATCHDOG_PID``)."""
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    wpid = env.get("WATCHDOG_PID")
    if wpid and wpid.strip() != str(os.getpid() if pid is None else pid):
        return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("WATCHDOG_USEC=%r is not an integer; no watchdog pings", usec)
        return None
    return value / 2e6 if value > 0 else None
