"""Reading a systemd unit's settings in tests, independently of edge.unit."""

from __future__ import annotations


def unit_values(text: str) -> dict[str, list[str]]:
    """Each setting's values in order of appearance (``Key=`` lines outside comments and sections)."""
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if "=" in line and not line.startswith(("#", "[")):
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out
