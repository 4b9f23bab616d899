"""A serial link by URL (pyserial ``serial_for_url``) whose writes never block the caller.

``/dev/ttyACM0``, ``COM3``, ``loop://``, ``socket://host:port``, ``rfc2217://host:port`` and
``spy:///dev/ttyACM0`` (logs the traffic of a device) all work. :meth:`SerialLink.send` puts a
packet on a bounded queue and returns at once; a writer thread owns the port:

* **Queue full**: the oldest TARGETS packet in the queue is dropped (``dropped_full``); only when
  the queue holds nothing but heartbeats is the oldest heartbeat dropped. Heartbeats keep flowing.
* **Staleness**: a packet that waited longer than ``max_age_s`` (default 0.5 s) when its turn
  comes is dropped (``dropped_stale``), so the MCU never gets old positions, e.g. after a reconnect.
* **Lost port**: a write failing with ``SerialException``/``OSError`` (unplugged USB, a closed
  socket peer) closes the port (``write_errors``); the writer reopens it with exponential back-off
  from ``reconnect_min_s`` to ``reconnect_max_s`` (``open_failures``, ``reconnects``) while ``send``
  keeps queueing and dropping. A write timeout (the far end not reading) drops that packet
  (``write_timeouts``) but keeps the port.
* After every (re)open the ``preamble`` bytes are written first (binary v1: ``b"\\x00"`` ends any
  frame the receiver had half-read when the link broke; text: ``b"\\r\\n"``).
* A write that timed out or returned short may have put part of the packet on the wire; that
  packet is lost (``write_timeouts``) and the ``preamble`` is written again before the next packet
  (``resyncs``), so the receiver drops the fragment alone instead of merging it with the next good
  packet.

pyserial exceptions never escape: bad URLs and settings raise :class:`~edge.errors.LinkError` in
the constructor; runtime failures are counted in :attr:`SerialLink.stats` and logged.
"""

from __future__ import annotations

import collections
import io
import logging
import os
import re
import stat
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass
from typing import Any, Callable, Optional

import serial

from edge.errors import LinkError

__all__ = ["KINDS", "LinkUrl", "LinkStats", "SerialLink", "parse_link_url"]

logger = logging.getLogger(__name__)

KINDS = ("targets", "heartbeat")
_HOST_PORT_SCHEMES = ("socket", "rfc2217")
_WRAPPER_SCHEMES = ("spy", "alt")
_OTHER_SCHEMES = ("loop", "hwgrep", "cp2110")
_COM_RE = re.compile(r"^(\\\\\.\\)?COM[0-9]+$", re.IGNORECASE)
_PORT_ERRORS = (serial.SerialException, OSError)

SerialFactory = Callable[..., Any]

_LEVELS = ("debug", "info", "warning", "error")
# The query options pyserial's URL handlers take (serial/urlhandler/protocol_*.py): option ->
# what its value must be (None: no value). Checked here, because pyserial only parses them when
# the port opens, in the link's thread, and some of its messages about them are garbled.
_URL_OPTIONS: dict[str, dict[str, Optional[str]]] = {
    "loop": {"logging": "level"},
    "socket": {"logging": "level"},
    "rfc2217": {"logging": "level", "ign_set_control": None, "poll_modem": None, "timeout": "number"},
    "spy": {"file": "text", "color": None, "raw": None, "all": None},
    "alt": {"class": "class"},
}


def _check_options(url: str, scheme: str, query: str) -> None:
    allowed = _URL_OPTIONS.get(scheme, {})
    for option, values in urllib.parse.parse_qs(query, keep_blank_values=True).items():
        if option not in allowed:
            known = ", ".join(allowed) or "none"
            raise LinkError(f"link URL {url!r}: {scheme}:// has no option {option!r} (its options: {known})")
        kind = allowed[option]
        for value in values:
            _check_value(url, option, kind, value)


def _check_value(url: str, option: str, kind: Optional[str], value: str) -> None:
    if kind == "level" and value not in _LEVELS:
        raise LinkError(f"link URL {url!r}: {option}={value!r}: expected one of {', '.join(_LEVELS)}")
    if kind == "number":
        try:
            float(value)
        except ValueError:
            raise LinkError(f"link URL {url!r}: {option}={value!r}: expected a number of seconds") from None
    if kind == "class" and not (isinstance(getattr(serial, value, None), type)
                                and issubclass(getattr(serial, value), serial.Serial)):
        raise LinkError(f"link URL {url!r}: class={value!r} is not a pyserial port class "
                        "(e.g. PosixPollSerial, VTIMESerial)")


@dataclass(frozen=True)
class LinkUrl:
    """A checked link URL: ``scheme`` is ``"device"`` for a device path (``/dev/ttyACM0``,
    ``COM3``); ``target`` is the path, ``host:port``, or the wrapped device of ``spy://``."""

    url: str
    scheme: str
    target: str


def _bad(url: str, why: str) -> LinkError:
    return LinkError(
        f"link URL {url!r}: {why}; expected a device path (/dev/ttyACM0, COM3) or one of "
        "loop://, socket://HOST:PORT, rfc2217://HOST:PORT, spy:///dev/DEVICE, alt:///dev/DEVICE, hwgrep://REGEX, "
        "cp2110:///dev/hidrawN"
    )


# Linux's character-device major of the memory devices (/dev/null, /dev/zero, /dev/random...)
_MEMORY_MAJOR = 1


def _check_device_node(path: str) -> None:
    """A device path that exists must be a character device other than a memory device (a
    regular file, a folder or /dev/null never becomes a serial port: opening it fails forever).
    One that does not exist yet passes (a USB adapter that is plugged in later)."""
    try:
        st = os.stat(path)
    except OSError:
        return
    if stat.S_ISCHR(st.st_mode):
        if sys.platform.startswith("linux") and os.major(st.st_rdev) == _MEMORY_MAJOR:
            raise _bad(path, "a memory device (like /dev/null), not a serial port")
        return
    kind = ("a folder" if stat.S_ISDIR(st.st_mode) else "a regular file" if stat.S_ISREG(st.st_mode)
            else "a block device" if stat.S_ISBLK(st.st_mode) else "not a character device")
    raise _bad(path, f"{kind}, not a serial port")


def parse_link_url(url: str) -> LinkUrl:
    """Check a link URL up-front; raise :class:`LinkError` naming the URL when it cannot work."""
    if not isinstance(url, str) or not url.strip():
        raise _bad(str(url), "empty")
    if "://" not in url:
        if url.startswith("/") or _COM_RE.match(url):
            if url.startswith("/"):
                _check_device_node(url)
            return LinkUrl(url, "device", url)
        raise _bad(url, "not an absolute device path and no scheme")
    scheme, rest = url.split("://", 1)
    scheme = scheme.lower()
    if scheme in _HOST_PORT_SCHEMES:
        parts = urllib.parse.urlsplit(url)
        try:
            port = parts.port
        except ValueError as exc:
            raise _bad(url, f"bad port ({exc})") from exc
        if not parts.hostname or port is None or not 1 <= port <= 65535:
            raise _bad(url, f"{scheme}:// needs HOST:PORT with a port in 1..65535, e.g. {scheme}://127.0.0.1:5760")
        _check_options(url, scheme, parts.query)
        return LinkUrl(url, scheme, f"{parts.hostname}:{port}")
    if scheme in _WRAPPER_SCHEMES:
        parts = urllib.parse.urlsplit(url)
        inner = parts.netloc + parts.path
        if not inner or parse_link_url(inner).scheme != "device":
            raise _bad(url, f"{scheme}:// wraps a device path (e.g. {scheme}:///dev/ttyACM0), got {inner!r}")
        _check_options(url, scheme, parts.query)
        return LinkUrl(url, scheme, inner)
    if scheme in _OTHER_SCHEMES:
        if scheme != "loop" and not rest:
            raise _bad(url, f"{scheme}:// needs an argument")
        if scheme == "loop":
            _check_options(url, scheme, urllib.parse.urlsplit(url).query)
        return LinkUrl(url, scheme, rest)
    raise _bad(url, f"unknown scheme {scheme!r}")


@dataclass(frozen=True)
class LinkStats:
    """Counters of a :class:`SerialLink` (a snapshot)."""

    sent: int = 0
    bytes_sent: int = 0
    dropped_full: int = 0
    dropped_stale: int = 0
    write_errors: int = 0
    write_timeouts: int = 0
    resyncs: int = 0
    open_failures: int = 0
    reconnects: int = 0
    read_errors: int = 0
    queued: int = 0
    connected: bool = False


def _pyserial_factory(url: str, **settings: Any) -> Any:
    return serial.serial_for_url(url, do_not_open=True, **settings)


class SerialLink:
    """A pyserial port by URL with a bounded, non-blocking send queue and automatic reopen.

    ``serial_factory(url, baudrate=, timeout=, write_timeout=)`` must return an unopened
    pyserial-like object (``open``, ``close``, ``write``, ``read``); the default is
    ``serial.serial_for_url(url, do_not_open=True, ...)``. Tests pass fakes here.
    ``discard_input=True`` throws away whatever the far end sends (for write-only use, so that
    ``loop://`` or a chatty MCU cannot fill the input buffer); leave it False to use :meth:`read`.
    """

    def __init__(
        self,
        url: str,
        *,
        baudrate: int = 115200,
        queue_packets: int = 8,
        max_age_s: float = 0.5,
        reconnect_min_s: float = 0.1,
        reconnect_max_s: float = 2.0,
        write_timeout_s: float = 0.5,
        read_timeout_s: float = 0.05,
        preamble: bytes = b"",
        discard_input: bool = False,
        serial_factory: Optional[SerialFactory] = None,
    ) -> None:
        self.url = parse_link_url(url).url
        where = f"link {url!r}"
        if int(baudrate) <= 0:
            raise LinkError(f"{where}: baudrate {baudrate} must be positive")
        if int(queue_packets) < 1:
            raise LinkError(f"{where}: queue_packets {queue_packets} must be at least 1")
        if not 0 < reconnect_min_s <= reconnect_max_s:
            raise LinkError(
                f"{where}: need 0 < reconnect_min_s ({reconnect_min_s}) <= reconnect_max_s "
                f"({reconnect_max_s})"
            )
        if max_age_s <= 0 or write_timeout_s <= 0 or read_timeout_s <= 0:
            raise LinkError(f"{where}: max_age_s, write_timeout_s and read_timeout_s must be positive")
        self.baudrate = int(baudrate)
        self.queue_packets = int(queue_packets)
        self.max_age_s = float(max_age_s)
        self.reconnect_min_s = float(reconnect_min_s)
        self.reconnect_max_s = float(reconnect_max_s)
        self.write_timeout_s = float(write_timeout_s)
        self.read_timeout_s = float(read_timeout_s)
        self.preamble = bytes(preamble)
        self.discard_input = bool(discard_input)
        self._factory = serial_factory or _pyserial_factory

        self._cond = threading.Condition()
        self._queue: collections.deque[tuple[str, bytes, float]] = collections.deque()
        self._port: Any = None
        self._broken: Any = None  # a port that read() found dead; the writer replaces it
        self._inflight = False
        self._closing = False
        self._closed = False
        self._drain_until = 0.0
        self._need_resync = False  # the last write may have left a fragment on the wire
        self._counts = dict.fromkeys(
            ("sent", "bytes_sent", "dropped_full", "dropped_stale", "write_errors",
             "write_timeouts", "resyncs", "open_failures", "reconnects", "read_errors"), 0)
        # Build the first port object now, so bad settings fail here, in the caller's thread.
        self._next_port = self._make_port()
        self._thread = threading.Thread(target=self._run, name=f"serial-link {self.url}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ caller side
    def send(self, packet: bytes, kind: str = "targets") -> None:
        """Queue one packet for writing; never blocks. ``kind`` is ``"targets"`` or
        ``"heartbeat"``. Raises :class:`LinkError` after :meth:`close`."""
        if kind not in KINDS:
            raise ValueError(f"link {self.url!r}: kind must be one of {KINDS}, got {kind!r}")
        data = bytes(packet)
        now = time.monotonic()
        with self._cond:
            if self._closing:
                raise LinkError(f"link {self.url!r} is closed")
            if len(self._queue) >= self.queue_packets:
                self._drop_one()
            self._queue.append((kind, data, now))
            self._cond.notify_all()

    def _drop_one(self) -> None:
        for i, (kind, _, _) in enumerate(self._queue):
            if kind == "targets":
                del self._queue[i]
                break
        else:
            self._queue.popleft()
        self._counts["dropped_full"] += 1

    @property
    def is_connected(self) -> bool:
        with self._cond:
            return self._port is not None

    @property
    def stats(self) -> LinkStats:
        with self._cond:
            return LinkStats(queued=len(self._queue), connected=self._port is not None, **self._counts)

    def wait_connected(self, timeout_s: float) -> bool:
        """Wait until the port is open; True if it is."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._port is None and not self._closing:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return self._port is not None

    def flush(self, timeout_s: float) -> bool:
        """Wait until every queued packet was written or dropped; True if the queue is empty."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._queue or self._inflight:
                left = deadline - time.monotonic()
                if left <= 0 or not self._thread.is_alive():
                    return False
                self._cond.wait(min(left, 0.05))
            return True

    def read(self, n: int = 4096, timeout_s: float = 0.1) -> bytes:
        """Read up to ``n`` bytes, waiting at most about ``timeout_s``; ``b""`` when nothing came
        (also while the port is down: the writer thread is reopening it)."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._cond:
                while self._port is None and not self._closing:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        return b""
                    self._cond.wait(left)
                if self._closing and self._port is None:
                    return b""
                port = self._port
            try:
                data = port.read(n)
            except Exception as exc:  # noqa: BLE001 - pyserial raises odd types on a port closed under it
                self._report_broken(port, exc)
                data = b""
            if data:
                return bytes(data)
            if time.monotonic() >= deadline:
                return b""

    def _report_broken(self, port: Any, exc: BaseException) -> None:
        with self._cond:
            if self._port is port:
                self._counts["read_errors"] += 1
                self._broken = port
                self._cond.notify_all()
        logger.debug("link %s: read failed: %s", self.url, exc)

    def close(self, drain_s: float = 0.5) -> None:
        """Stop the writer (after up to ``drain_s`` of writing what is queued, while connected)
        and close the port. Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._closing = True
            self._drain_until = time.monotonic() + max(0.0, drain_s)
            self._cond.notify_all()
        self._thread.join(timeout=max(0.0, drain_s) + self.write_timeout_s + 1.0)
        if self._thread.is_alive():
            logger.warning("link %s: writer thread did not stop in time", self.url)
        with self._cond:
            port, self._port = self._port, None
        if port is not None:
            self._close_port(port)

    def __enter__(self) -> "SerialLink":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SerialLink({self.url!r}, connected={self.is_connected})"

    # ------------------------------------------------------------------ writer thread
    def _make_port(self) -> Any:
        try:
            return self._factory(self.url, baudrate=self.baudrate, timeout=self.read_timeout_s,
                                 write_timeout=self.write_timeout_s)
        except (ValueError, serial.SerialException) as exc:
            raise LinkError(f"link {self.url!r}: {exc}") from exc

    def _open(self) -> Any:
        port = self._next_port
        self._next_port = None
        try:
            if port is None:
                port = self._make_port()
            port.open()
            if self.preamble:
                port.write(self.preamble)
            self._need_resync = False  # a new port starts clean; the preamble ended any fragment
            return port
        except Exception as exc:  # noqa: BLE001 - whatever pyserial raises, the writer thread lives and retries
            if port is not None:
                self._close_port(port)
            with self._cond:
                self._counts["open_failures"] += 1
                first = self._counts["open_failures"] == 1
            log = logger.warning if first else logger.debug
            log("link %s: cannot open (%s); retrying every %.1f-%.1f s", self.url, exc,
                self.reconnect_min_s, self.reconnect_max_s)
            return None

    @staticmethod
    def _close_port(port: Any) -> None:
        # pyserial's socket:// close() leaks the socket when shutdown() fails on a reset
        # connection; keep a reference and close it ourselves (closing twice is harmless).
        sock = getattr(port, "_socket", None)
        try:
            port.close()
        except Exception as exc:  # noqa: BLE001 - closing a dead port must not kill the writer
            logger.debug("closing a dead port failed: %s", exc)
        if sock is not None and hasattr(sock, "close"):
            try:
                sock.close()
            except OSError as exc:
                logger.debug("closing a dead socket failed: %s", exc)
        # spy://...?file=PATH opens PATH in the port and never closes it.
        output = getattr(getattr(port, "formatter", None), "output", None)
        if isinstance(output, io.TextIOWrapper) and not str(getattr(output, "name", "<")).startswith("<"):
            output.close()

    def _lose(self, port: Any, why: str, exc: BaseException) -> None:
        with self._cond:
            if self._port is port:
                self._port = None
            self._broken = None
            self._cond.notify_all()
        self._close_port(port)
        logger.warning("link %s: port lost (%s: %s); reopening", self.url, why, exc)

    def _run(self) -> None:
        backoff = self.reconnect_min_s
        ever_open = False
        while True:
            with self._cond:
                port = self._port
                if self._closing and (port is None or not self._queue
                                      or time.monotonic() >= self._drain_until):
                    return
                if port is not None and self._broken is port:
                    self._broken = None
                    broken = True
                else:
                    broken = False
            if broken:
                self._lose(port, "read", serial.SerialException("read failed"))
                continue
            if port is None:
                port = self._open()
                if port is None:
                    # Sleep the whole back-off: send() notifies on every packet, which must not
                    # turn the back-off into a retry per frame. Only close() cuts it short.
                    deadline = time.monotonic() + backoff
                    with self._cond:
                        while not self._closing:
                            left = deadline - time.monotonic()
                            if left <= 0:
                                break
                            self._cond.wait(left)
                    backoff = min(backoff * 2.0, self.reconnect_max_s)
                    continue
                backoff = self.reconnect_min_s
                with self._cond:
                    self._port = port
                    if ever_open:
                        self._counts["reconnects"] += 1
                    self._cond.notify_all()
                if ever_open:
                    logger.info("link %s: reconnected", self.url)
                ever_open = True
                continue
            item = self._next_item()
            if item is not None:
                self._write(port, item)

    def _next_item(self) -> Optional[bytes]:
        with self._cond:
            if not self._queue:
                if not self._closing and self._broken is None:
                    self._cond.wait(0.25)
                return None
            _kind, data, t_queued = self._queue.popleft()
            if time.monotonic() - t_queued > self.max_age_s:
                self._counts["dropped_stale"] += 1
                self._cond.notify_all()
                return None
            self._inflight = True
            return data

    def _write(self, port: Any, data: bytes) -> None:
        try:
            if self._need_resync and self.preamble:
                # End the fragment a timed-out write left behind, or the receiver would merge
                # it with this packet and drop both.
                if not self._write_all(port, self.preamble):
                    raise serial.SerialTimeoutException("short write of the resync delimiter")
                self._need_resync = False
                with self._cond:
                    self._counts["resyncs"] += 1
            if not self._write_all(port, data):
                raise serial.SerialTimeoutException(f"short write of a {len(data)}-byte packet")
            if self.discard_input:
                port.reset_input_buffer()
        except serial.SerialTimeoutException as exc:
            # pyserial may have written part of the packet before timing out: it is lost.
            self._need_resync = True
            with self._cond:
                self._counts["write_timeouts"] += 1
            logger.debug("link %s: write timed out: %s", self.url, exc)
        except _PORT_ERRORS as exc:
            with self._cond:
                self._counts["write_errors"] += 1
            self._lose(port, "write", exc)
        except Exception as exc:  # noqa: BLE001 - a dying writer would silence the link for good
            with self._cond:
                self._counts["write_errors"] += 1
            logger.exception("link %s: unexpected write failure", self.url)
            self._lose(port, "write", exc)
        else:
            with self._cond:
                self._counts["sent"] += 1
                self._counts["bytes_sent"] += len(data)
        finally:
            with self._cond:
                self._inflight = False
                self._cond.notify_all()

    @staticmethod
    def _write_all(port: Any, data: bytes) -> bool:
        """Write ``data``; False when the port reports fewer bytes written (a non-blocking or
        timed-out write). A port whose ``write`` returns ``None`` is taken at its word."""
        n = port.write(data)
        return n is None or int(n) >= len(data)
