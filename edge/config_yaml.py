"""Reading a configuration file safely: the bytes, then the YAML.

A config file is read by ``edge check-config``, at start and by every SIGHUP reload on the loop's
thread, so nothing in it may hang the process, exhaust its memory or end it with a traceback:

* :func:`read_text` reads only a regular file of at most :data:`MAX_FILE_BYTES`, opened without
  blocking (a FIFO, a device such as ``/dev/zero``, a folder are refused before a byte is read) and
  within a time limit; the bytes must be UTF-8.
* :func:`parse_yaml` uses :class:`ConfigLoader`, a ``yaml.SafeLoader`` (on libyaml's parser when
  installed) that keeps dates and times as strings (no timestamp constructor), refuses ``!!set``,
  ``!!timestamp`` and other tags a config has no use for, rejects a key given twice, limits
  nesting depth and the size an alias expands to (a "billion laughs" document), and turns a bad
  ``!!int``/``!!float`` scalar or a number of over 100 characters into a YAML error with its line.

Every failure is a :class:`~edge.errors.ConfigError` naming the file (and the line where known).
"""

from __future__ import annotations

import os
import re
import reprlib
import stat
import time
from pathlib import Path
from typing import Any, Union

import yaml

from edge.errors import ConfigError

__all__ = ["MAX_FILE_BYTES", "ConfigLoader", "brief", "parse_yaml", "read_text"]

#: The largest config file read (the shipped ones are a few kB).
MAX_FILE_BYTES = 1 << 20
#: How long reading one file may take.
READ_TIMEOUT_S = 1.0
#: Deepest nesting of lists and mappings (the config schema needs 5).
MAX_DEPTH = 32
#: Most values (scalars, lists, mappings) a document may hold once its aliases are expanded (the
#: shipped configs have a few hundred).
MAX_EXPANDED_NODES = 10_000

_REPR = reprlib.Repr()
_REPR.maxstring = 80
_REPR.maxother = 80
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 8
_REPR.maxlevel = 3


def brief(value: Any) -> str:
    """``repr(value)`` cut to a readable length (long strings, long or deep lists elided)."""
    try:
        text = _REPR.repr(value)
    except Exception:  # noqa: BLE001 - a value's repr must never end the error report
        text = f"<{type(value).__name__}>"
    return text if len(text) <= 200 else text[:197] + "..."


def read_text(path: Union[str, Path], source: str, *, what: str = "file", max_bytes: int = MAX_FILE_BYTES,
              timeout_s: float = READ_TIMEOUT_S) -> str:
    """The UTF-8 text of the regular file ``path``; ConfigError (starting with ``source``) when it
    is missing, not a regular file, larger than ``max_bytes``, slower to read than ``timeout_s``
    or not UTF-8."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(os.fspath(path), flags)
    except FileNotFoundError:
        raise ConfigError(f"{source}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{source}: is a folder, expected a {what}") from None
    except (OSError, ValueError) as exc:  # permission, name too long, NUL byte in the name, ...
        raise ConfigError(f"{source}: cannot open the {what}: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"{source}: is a folder, expected a {what}")
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{source}: not a regular file (a device, FIFO or socket); expected a {what}")
        if st.st_size > max_bytes:
            raise ConfigError(f"{source}: {st.st_size} bytes, larger than the {max_bytes} a {what} may have")
        data = _read_bounded(fd, source, what, max_bytes, timeout_s)
    finally:
        os.close(fd)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise ConfigError(f"{source}:{line}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})") from None


def _read_bounded(fd: int, source: str, what: str, max_bytes: int, timeout_s: float) -> bytes:
    deadline = time.monotonic() + timeout_s
    chunks: list[bytes] = []
    size = 0
    while True:
        if time.monotonic() > deadline:
            raise ConfigError(f"{source}: reading the {what} took longer than {timeout_s:g} s")
        try:
            chunk = os.read(fd, 65536)
        except BlockingIOError:
            time.sleep(0.01)
            continue
        except OSError as exc:
            raise ConfigError(f"{source}: cannot read the {what}: {exc.strerror or exc}") from None
        if not chunk:
            return b"".join(chunks)
        size += len(chunk)
        if size > max_bytes:  # the file grew while it was read
            raise ConfigError(f"{source}: larger than the {max_bytes} bytes a {what} may have")
        chunks.append(chunk)


# ----- the YAML loader ---------------------------------------------------------------------------
_BaseLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's parser when installed


class ConfigLoader(_BaseLoader):  # type: ignore[misc, valid-type]
    """The SafeLoader a config is read with (see the module docstring for what it refuses)."""


def _check_shape(text: str) -> None:
    """Walk the document's events once (no objects built): refuse nesting deeper than
    :data:`MAX_DEPTH` and more than :data:`MAX_EXPANDED_NODES` values with aliases expanded."""
    open_at: list[tuple[Any, int]] = []  # (anchor, values before it) of each open list or mapping
    sizes: dict[str, int] = {}  # the expanded size of each anchor
    total = 0
    for event in yaml.parse(text, Loader=ConfigLoader):
        if isinstance(event, (yaml.SequenceStartEvent, yaml.MappingStartEvent)):
            open_at.append((event.anchor, total))
            total += 1
            if len(open_at) > MAX_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested deeper than {MAX_DEPTH} levels", event.start_mark)
        elif isinstance(event, (yaml.SequenceEndEvent, yaml.MappingEndEvent)):
            anchor, before = open_at.pop()
            if anchor is not None:
                sizes[anchor] = total - before
        elif isinstance(event, yaml.ScalarEvent):
            total += 1
            if event.anchor is not None:
                sizes[event.anchor] = 1
        elif isinstance(event, yaml.AliasEvent):
            total += sizes.get(event.anchor, 1)
        if total > MAX_EXPANDED_NODES:
            raise yaml.composer.ComposerError(
                None, None, f"more than {MAX_EXPANDED_NODES} values (aliases *name expanded)", event.start_mark)


# Dates and times stay strings: no implicit timestamp resolution.
ConfigLoader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag != "tag:yaml.org,2002:timestamp"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}


# Exponents without a point (1e-3, 5E+2) are numbers, as in YAML 1.2 (PyYAML's YAML 1.1 reads them
# as strings).
ConfigLoader.add_implicit_resolver("tag:yaml.org,2002:float", re.compile(r"^[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+$"),
                                   list("-+0123456789"))


def _construct_mapping(loader: ConfigLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            hash(key)
        except TypeError:
            continue  # the base constructor reports unhashable keys
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {brief(key)} (first at line {seen[key] + 1})", key_node.start_mark
            )
        seen[key] = key_node.start_mark.line
    return yaml.constructor.SafeConstructor.construct_mapping(loader, node, deep)


#: Longest number written in a config (no setting needs more than a few tens of digits).
MAX_NUMBER_CHARS = 100


def _checked(construct: Any, what: str) -> Any:
    def build(loader: ConfigLoader, node: yaml.Node) -> Any:
        text = str(node.value)
        if len(text) > MAX_NUMBER_CHARS:
            raise yaml.constructor.ConstructorError(
                None, None, f"not {what}: {len(text)} characters, more than the {MAX_NUMBER_CHARS} a number may have",
                node.start_mark)
        try:
            return construct(loader, node)
        except ValueError:  # `!!int abc`, `!!float abc`
            raise yaml.constructor.ConstructorError(None, None, f"not {what}: {brief(text)}", node.start_mark) from None
    return build


def _refuse(why: str) -> Any:
    def build(_loader: ConfigLoader, node: yaml.Node) -> Any:
        raise yaml.constructor.ConstructorError(None, None, f"{node.tag}: {why}", node.start_mark)
    return build


ConfigLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
ConfigLoader.add_constructor("tag:yaml.org,2002:int", _checked(yaml.constructor.SafeConstructor.construct_yaml_int, "an integer"))
ConfigLoader.add_constructor("tag:yaml.org,2002:float", _checked(yaml.constructor.SafeConstructor.construct_yaml_float, "a number"))
ConfigLoader.add_constructor("tag:yaml.org,2002:set", _refuse("sets have no order; write a list"))
ConfigLoader.add_constructor("tag:yaml.org,2002:timestamp", _refuse("write dates and times as strings"))
ConfigLoader.add_constructor("tag:yaml.org,2002:binary", _refuse("binary data has no place in a config"))
ConfigLoader.add_constructor("tag:yaml.org,2002:omap", _refuse("write a plain mapping"))
ConfigLoader.add_constructor("tag:yaml.org,2002:pairs", _refuse("write a plain mapping"))
ConfigLoader.add_constructor(None, _refuse("unknown tag"))


def parse_yaml(text: str, source: str) -> Any:
    """The document in ``text``; ConfigError ``source:line:col: YAML syntax error: ...``."""
    try:
        _check_shape(text)
        return yaml.load(text, Loader=ConfigLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        context = getattr(exc, "context", None)
        detail = f"{problem} ({context})" if context else problem
        lines = text.splitlines()
        if mark is not None and mark.line < len(lines) and "\t" in lines[mark.line]:
            detail += " (the line holds a tab: YAML indents with spaces only)"
        raise ConfigError(f"{source}{where}: YAML syntax error: {detail[:300]}") from None
    except (RecursionError, MemoryError, ValueError, TypeError) as exc:  # defence in depth
        raise ConfigError(f"{source}: cannot be parsed as YAML: {type(exc).__name__}: {str(exc)[:200]}") from None
