"""What an ONNX model says about itself: Ultralytics-style ``custom_metadata_map`` keys.

:func:`parse_metadata` reads the map with :func:`ast.literal_eval`, never ``eval``; the keys the
runtime relies on (``names``, ``imgsz``, ``stride``) must parse, the others are informative.
"""

from __future__ import annotations

import ast
import logging
import types
from dataclasses import dataclass, field
from typing import Mapping, Optional

from edge.errors import ModelError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ModelMeta:
    """What an ONNX model says about itself (Ultralytics-style ``custom_metadata_map``).
    Fields a model does not state are ``None``; ``raw`` holds every key as written."""

    names: Optional[tuple[str, ...]] = None
    imgsz: Optional[tuple[int, int]] = None  # (h, w)
    stride: Optional[int] = None
    task: Optional[str] = None
    version: Optional[str] = None
    end2end: Optional[bool] = None  # True also for an export with NMS inside (args nms=True)
    license: Optional[str] = None
    raw: Mapping[str, str] = field(default_factory=lambda: types.MappingProxyType({}))


def _literal(key: str, text: str):
    try:
        return ast.literal_eval(text.strip())
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError) as exc:
        raise ModelError(
            f"metadata {key!r}: cannot parse {text!r} ({exc.__class__.__name__})"
        ) from None


def _parse_names(text: str) -> tuple[str, ...]:
    value = _literal("names", text)
    if isinstance(value, (list, tuple)):
        names = [str(v) for v in value]
    elif isinstance(value, dict):
        try:
            items = sorted((int(k), str(v)) for k, v in value.items())
        except (TypeError, ValueError):
            raise ModelError(f"metadata 'names': keys must be class ids, got {text!r}") from None
        if [k for k, _ in items] != list(range(len(items))):
            raise ModelError(
                f"metadata 'names': class ids must be 0..{len(items) - 1} without gaps, "
                f"got {[k for k, _ in items]}"
            )
        names = [v for _, v in items]
    else:
        raise ModelError(f"metadata 'names': expected a dict or list of names, got {text!r}")
    if not names:
        raise ModelError("metadata 'names': the model lists no classes")
    return tuple(names)


def _positive_int(key: str, value, text: str) -> int:
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not number or value <= 0 or value != int(value):
        raise ModelError(f"metadata {key!r}: expected positive whole numbers, got {text!r}")
    return int(value)


def _parse_imgsz(text: str) -> tuple[int, int]:
    value = _literal("imgsz", text)
    if isinstance(value, (list, tuple)):
        if len(value) == 1:
            value = (value[0], value[0])
        if len(value) != 2:
            raise ModelError(f"metadata 'imgsz': expected [h, w] or one size, got {text!r}")
        return _positive_int("imgsz", value[0], text), _positive_int("imgsz", value[1], text)
    size = _positive_int("imgsz", value, text)
    return size, size


def _parse_stride(text: str) -> int:
    value = _literal("stride", text)
    if isinstance(value, (list, tuple)) and value:
        return max(_positive_int("stride", v, text) for v in value)
    return _positive_int("stride", value, text)


def _parse_bool(text: str) -> Optional[bool]:
    t = text.strip().lower()
    if t in ("true", "1", "yes"):
        return True
    if t in ("false", "0", "no"):
        return False
    return None


def parse_metadata(custom_metadata_map: Mapping[str, str]) -> ModelMeta:
    """Read ``names``, ``imgsz``, ``stride``, ``task``, ``version``, ``end2end``, ``license``.
    ``names``, ``imgsz`` and ``stride`` that are present but malformed raise
    :class:`ModelError`; other keys are informative and never fail."""
    raw = {str(k): str(v) for k, v in dict(custom_metadata_map or {}).items()}
    end2end = _parse_bool(raw["end2end"]) if "end2end" in raw else None
    if "args" in raw:
        try:
            args = ast.literal_eval(raw["args"])
        except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
            log.debug("metadata 'args' is not a literal: %r", raw["args"])
            args = None
        if isinstance(args, dict) and args.get("nms") is True:
            end2end = True
    return ModelMeta(
        names=_parse_names(raw["names"]) if "names" in raw else None,
        imgsz=_parse_imgsz(raw["imgsz"]) if "imgsz" in raw else None,
        stride=_parse_stride(raw["stride"]) if "stride" in raw else None,
        task=raw.get("task"),
        version=raw.get("version"),
        end2end=end2end,
        license=raw.get("license"),
        raw=types.MappingProxyType(raw),
    )
