"""A TCP port that waits for the link to connect: the reading end of ``socket://`` links.

``edge run`` with ``link.url: socket://HOST:PORT`` is a TCP client, as pyserial's ``socket://``
is; ``edge monitor --listen HOST:PORT`` reads through a :class:`ListenLink`, which accepts one
connection at a time and, when the sender goes away, waits for the next one (a restarted
``edge run`` reconnects to it).
"""

from __future__ import annotations

import select
import socket
import time
from typing import Optional

from edge.errors import LinkError


def parse_host_port(text: str, what: str = "--listen") -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:5760`` for IPv6; ``:5760`` for every interface) as (host, port)."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise LinkError(f"{what}: expected HOST:PORT (e.g. 127.0.0.1:5760), got {text!r}")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    return host or "0.0.0.0", int(port)


class ListenLink:
    """Listens on ``host:port``; :meth:`read` takes bytes from the connected sender."""

    def __init__(self, host: str, port: int) -> None:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._server = socket.socket(family, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._server.bind((host, port))
        except OSError as exc:
            self._server.close()
            raise LinkError(f"--listen {host}:{port}: cannot listen there: {exc}") from exc
        self._server.listen(1)
        self._conn: Optional[socket.socket] = None
        self.address = self._server.getsockname()[:2]

    @property
    def port(self) -> int:
        return int(self.address[1])

    def read(self, n: int = 4096, timeout_s: float = 0.1) -> bytes:
        """Up to ``n`` bytes within about ``timeout_s`` (accepting a sender first if none is
        connected); ``b""`` when nothing came."""
        deadline = time.monotonic() + timeout_s
        if self._conn is None:
            ready, _, _ = select.select([self._server], [], [], max(0.0, timeout_s))
            if not ready:
                return b""
            self._conn, _ = self._server.accept()
        left = max(0.0, deadline - time.monotonic())
        ready, _, _ = select.select([self._conn], [], [], left)
        if not ready:
            return b""
        try:
            data = self._conn.recv(n)
        except OSError:
            data = b""
        if not data:  # the sender closed: wait for the next one
            self._conn.close()
            self._conn = None
        return data

    def close(self) -> None:
        for s in (self._conn, self._server):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self._conn = None
