"""URL options: the one parser for the ``?key=value`` part of source and link URLs.

``sim://warehouse?seed=3&fps=0``, ``oak://?fps=30``, ``/dev/video0?sbs=1``, ``FOLDER?loop=1`` and
``sim://warehouse?seeds=0-9`` (an evaluation set) all carry their options the same way: the last
value of a key wins, a key without a value is the empty string. :func:`parse_url` splits a URL into
its scheme, its target (what the scheme addresses) and its options; an option a driver does not
accept, or a value of the wrong kind, raises the caller's error class with a message naming the
URL and the option::

    sim://warehouse?colour=3: unknown option colour; accepted: cache, depth, fps, ...
    sim://warehouse?fps=abc: bad option value fps='abc': expected a number

A vocabulary module: drivers, detectors and the simulator may import it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Optional
from urllib.parse import parse_qs, urlsplit

__all__ = ["ParsedUrl", "UrlOptions", "parse_url", "split_query", "url_scheme"]

_SCHEME_RE = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")


def url_scheme(url: str) -> Optional[str]:
    """The lower-case scheme of ``url`` (``sim``, ``rtsp``, ...), or None for a device, an index,
    a file, a folder or a GStreamer pipeline."""
    if "!" in url:  # GStreamer pipelines may contain URLs of their own
        return None
    m = _SCHEME_RE.match(url)
    return m.group(1).lower() if m else None


def split_query(url: str) -> tuple[str, str]:
    """``(base, query)``: the URL before its last ``?`` and the query after it (``""`` when none).
    GStreamer pipelines (they contain ``!``) have no query."""
    if "?" not in url or "!" in url:
        return url, ""
    base, query = url.rsplit("?", 1)
    return base, query


@dataclass(frozen=True)
class UrlOptions:
    """The options of one URL, with typed getters whose errors name the URL and the option.
    ``error`` is the exception class raised (CameraError for sources, ConfigError for a command
    line, ...)."""

    url: str
    values: Mapping[str, str] = field(default_factory=dict)
    error: type[Exception] = ValueError
    repeated: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    def __getitem__(self, key: str) -> str:
        return self.values[key]

    def __contains__(self, key: object) -> bool:
        return key in self.values

    def __bool__(self) -> bool:
        return bool(self.values)

    def get(self, key: str, default: Optional[str] = None) -> Optional[str]:
        """The raw value of ``key`` (the last one given), ``default`` when absent."""
        return self.values.get(key, default)

    def check(self, accepted: Iterable[str], what: str = "") -> "UrlOptions":
        """Raise ``error`` when an option is not one of ``accepted``; ``what`` names the kind of
        source in the message (``for an image folder``)."""
        accepted = tuple(accepted)
        unknown = sorted(set(self.values) - set(accepted))
        if unknown:
            where = f" for {what}" if what else ""
            raise self.error(f"{self.url}: unknown option(s) {', '.join(unknown)}{where}; "
                             f"accepted: {', '.join(sorted(accepted))}")
        return self

    def all(self, key: str) -> tuple[str, ...]:
        """Every value given for ``key``, in order (``()`` when absent)."""
        return tuple(self.repeated.get(key, ()))

    def _convert(self, key: str, kind: type, expected: str, default, empty):
        if key not in self.values:
            return default
        raw = self.values[key]
        if raw == "" and empty is not None:
            return empty
        try:
            return kind(raw)
        except ValueError:
            raise self.error(f"{self.url}: bad option value {key}={raw!r}: expected {expected}") from None

    def number(self, key: str, default: Optional[float] = None, *, empty: Optional[float] = None) -> Optional[float]:
        """``float`` of the option; ``default`` when absent; ``empty`` when blank (a blank value
        is an error unless ``empty`` is given)."""
        return self._convert(key, float, "a number", default, empty)

    def integer(self, key: str, default: Optional[int] = None, *, empty: Optional[int] = None) -> Optional[int]:
        """``int`` of the option; ``default`` when absent; ``empty`` when blank (else an error)."""
        return self._convert(key, int, "an integer", default, empty)

    def flag(self, key: str, default: bool = False, *, empty: Optional[bool] = None) -> bool:
        """An integer option read as a switch (``0`` off, any other integer on)."""
        value = self.integer(key, None, empty=None if empty is None else int(empty))
        return default if value is None else bool(value)


@dataclass(frozen=True)
class ParsedUrl:
    """``scheme`` (lower case, None for a device, file or folder), ``target`` (what the scheme
    addresses: ``warehouse`` of ``sim://warehouse``, a device id, a path) and ``options``."""

    url: str
    scheme: Optional[str]
    target: str
    options: UrlOptions


def parse_url(url: str, *, error: type[Exception] = ValueError) -> ParsedUrl:
    """Split ``url`` into scheme, target and options (the last value of a repeated key)."""
    scheme = url_scheme(url)
    if scheme is not None:
        parts = urlsplit(url)
        target, query = parts.netloc + parts.path, parts.query
    else:
        target, query = split_query(url)
    query_values = parse_qs(query, keep_blank_values=True)
    values = {k: v[-1] for k, v in query_values.items()}
    repeated = {k: tuple(v) for k, v in query_values.items()}
    return ParsedUrl(url, scheme, target, UrlOptions(url, values, error, repeated))
