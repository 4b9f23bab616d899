"""A TCP peer on 127.0.0.1 for the tests that send over pyserial's ``socket://``: the MCU's end."""

from __future__ import annotations

import socket
import threading
import time
from typing import Callable, Optional


class TcpPeer:
    """Accepts one connection on ``port`` (0: any free port) and keeps every byte that arrives,
    with the time the first came. ``on_frame(t, frame)`` is called for each complete
    0x00-delimited frame (without its delimiter) as it arrives. ``stop()`` kills it like an MCU
    being unplugged; ``wait_closed()`` waits until the sender has closed its end."""

    def __init__(self, port: int = 0, on_frame: Optional[Callable[[float, bytes], None]] = None) -> None:
        self.sock = socket.create_server(("127.0.0.1", port))
        self.port = self.sock.getsockname()[1]
        self.on_frame = on_frame
        self.data = bytearray()
        self.first_data_t: Optional[float] = None
        self.conns: list[socket.socket] = []
        self.lock = threading.Lock()
        self._partial = bytearray()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        try:
            conn, _ = self.sock.accept()
        except OSError:
            return
        self.conns.append(conn)
        while True:
            try:
                chunk = conn.recv(65536)
            except OSError:
                return
            if not chunk:
                return
            now = time.monotonic()
            with self.lock:
                if self.first_data_t is None:
                    self.first_data_t = now
                self.data += chunk
            if self.on_frame is not None:
                self._partial += chunk
                *frames, rest = bytes(self._partial).split(b"\x00")
                self._partial = bytearray(rest)
                for f in frames:
                    if f:
                        self.on_frame(now, f)

    def received(self) -> bytes:
        with self.lock:
            return bytes(self.data)

    def wait_closed(self, timeout_s: float = 5.0) -> bool:
        """Wait until the sender closed the connection (everything it sent has been read)."""
        self.thread.join(timeout_s)
        return not self.thread.is_alive()

    def stop(self) -> None:
        for c in self.conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()
        self.sock.close()
        self.thread.join(2.0)
