"""``HOST:PORT`` listen addresses of the live preview: ``8080`` and ``:8080`` mean the loopback
address (the preview is never reachable from the network unless the user names an address),
``0.0.0.0:8080`` every interface, ``[::1]:8080`` an IPv6 address."""

from __future__ import annotations

#: The host a listen address without one binds to.
DEFAULT_HOST = "127.0.0.1"


def parse_listen(text: str) -> tuple[str, int]:
    """``(host, port)`` of ``PORT``, ``:PORT``, ``HOST:PORT`` or ``[IPV6]:PORT``; ValueError
    saying what is wrong otherwise. Port 0 asks the system for a free port."""
    s = str(text).strip()
    if not s:
        raise ValueError("empty listen address: give HOST:PORT, e.g. 127.0.0.1:8080")
    if s.startswith("["):
        host, sep, port = s[1:].partition("]:")
        if not sep or not host:
            raise ValueError(f"{text!r}: an IPv6 address is written [ADDRESS]:PORT, e.g. [::1]:8080")
    elif ":" in s:
        host, _, port = s.rpartition(":")
        if ":" in host:
            raise ValueError(f"{text!r}: write an IPv6 address in brackets, [ADDRESS]:PORT")
    else:
        host, port = "", s
    host = host or DEFAULT_HOST
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{text!r}: the port must be a number 0..65535 (HOST:PORT, e.g. 127.0.0.1:8080)")
    if any(c.isspace() for c in host):
        raise ValueError(f"{text!r}: the host has a space in it")
    return host, int(port)
