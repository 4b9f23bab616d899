"""The boxes of ``edge measure --boxes``: a JSON list of ``{"class": name, "box_xyxy": [x1, y1,
x2, y2], "confidence": c}`` (confidence optional, default 1), given inline (an argument that starts
with ``[``) or in a file, and checked entry by entry.

A file is read as a config file is (a regular file of at most 1 MiB, UTF-8, read within a time
limit); every problem is a :class:`~edge.errors.ConfigError` naming the file (``--boxes`` for the
inline form) and the entry (``boxes.json: [2].confidence: nan is not a number in 0..1``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

from edge.config_yaml import brief, read_text
from edge.errors import ConfigError

__all__ = ["load_boxes"]

_FORM = '{"class": name, "box_xyxy": [x1, y1, x2, y2], "confidence": c}'
_KEYS = ("class", "box_xyxy", "confidence")


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows")


def load_boxes(path: str, names: Sequence[str]):
    """The :class:`~edge.types.Detections` that ``path`` lists (a file, or the JSON itself when it
    starts with ``[`` or ``{``); class ids are indices into ``names``."""
    import numpy as np

    from edge.types import Detections

    if path.lstrip()[:1] in ("[", "{"):  # inline JSON (an object is one box not in its list)
        p, text = "--boxes", path
    else:
        p = Path(path)
        text = read_text(p, str(p), what="boxes file")
    try:
        data = json.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{p}: not valid JSON: {exc}") from None
    except (ValueError, RecursionError) as exc:  # NaN/Infinity tokens, nesting too deep for the parser
        raise ConfigError(f"{p}: not usable JSON: {type(exc).__name__}: {brief(str(exc))}") from None
    if not isinstance(data, list):
        hint = " (one box too: [{...}])" if isinstance(data, dict) else ""
        raise ConfigError(f"{p}: expected a list of {_FORM}{hint}")
    names = list(names)
    xyxy, cls, conf = [], [], []
    for i, item in enumerate(data):
        if not isinstance(item, dict):
            raise ConfigError(f"{p}: [{i}]: expected {_FORM}, got {brief(item)}")
        unknown = [k for k in item if k not in _KEYS]
        if unknown:
            raise ConfigError(f"{p}: [{i}]: unknown key {brief(unknown[0])} (the keys are {', '.join(_KEYS)})")
        missing = [k for k in ("class", "box_xyxy") if k not in item]
        if missing:
            raise ConfigError(f"{p}: [{i}]: no {missing[0]!r} (expected {_FORM})")
        name, box = item["class"], item["box_xyxy"]
        if not isinstance(name, str) or name not in names:
            raise ConfigError(f"{p}: [{i}].class: {brief(name)} is not one of {brief(names)}")
        if not (isinstance(box, list) and len(box) == 4 and all(_number(v) for v in box)):
            raise ConfigError(f"{p}: [{i}].box_xyxy: expected 4 finite numbers, got {brief(box)}")
        if not (box[2] > box[0] and box[3] > box[1]):
            raise ConfigError(f"{p}: [{i}].box_xyxy: needs x2 > x1 and y2 > y1, got {brief(box)}")
        c = item.get("confidence", 1.0)
        if not (_number(c) and 0 <= c <= 1):
            raise ConfigError(f"{p}: [{i}].confidence: {brief(c)} is not a number in 0..1")
        xyxy.append(box)
        cls.append(names.index(name))
        conf.append(float(c))
    return Detections(np.array(xyxy, np.float32).reshape(-1, 4), np.array(conf, np.float32), np.array(cls, np.int32), tuple(names))
