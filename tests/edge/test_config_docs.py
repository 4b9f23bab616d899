"""The configuration accepts exactly what docs/config.md describes: every key in a section's
table is a field of that section's model, every field of every model is in its section's table,
and every model has a section."""

from __future__ import annotations

import re
from pathlib import Path

from pydantic import BaseModel

from edge import config as cfgmod
from edge.config import Config

DOC = Path(__file__).resolve().parents[2] / "docs" / "config.md"


def _documented() -> dict[str, set[str]]:
    """Section path (``camera.mount``, ``ranging.*.row_curve``) -> the keys of its table."""
    sections: dict[str, set[str]] = {}
    current, in_keys = None, False
    for line in DOC.read_text().splitlines():
        heading = re.match(r"^#{2,3} `([a-z_.*]+)`", line)
        if heading:
            current = heading.group(1)
            sections[current] = set()
        elif line.startswith("#"):
            current = None
        elif line.startswith("| key |"):
            in_keys = current is not None
        elif not line.startswith("|"):
            in_keys = False
        elif in_keys and not line.startswith("|---"):
            sections[current].add(re.match(r"^\| `([a-z_0-9]+)` \|", line).group(1))
    return sections


def _model_at(path: str) -> type[BaseModel]:
    loc = tuple("x" if part == "*" else part for part in path.split("."))
    model, _ = cfgmod._node_at(loc, Config)
    if path == "ranging":  # the section is a mapping of class name -> entry
        model, _ = cfgmod._node_at(("ranging", "x"), Config)
    assert isinstance(model, type) and issubclass(model, BaseModel), f"docs/config.md: `{path}` is not a config section"
    return model


def test_every_documented_key_is_accepted_and_every_field_documented():
    documented = _documented()
    assert {"source", "camera.mount", "ranging", "ranging.*.depth_map", "pipeline.tracking", "log"} <= set(documented)
    problems = []
    for path, keys in documented.items():
        fields = set(_model_at(path).model_fields)
        problems += [f"{path}.{k}: documented but not accepted" for k in sorted(keys - fields)]
        problems += [f"{path}.{k}: accepted but not documented" for k in sorted(fields - keys)]
    assert not problems, "\n".join(problems)


def test_every_section_model_is_documented():
    seen = {_model_at(path) for path in _documented()}
    models = set()
    todo = [Config]
    while todo:
        model = todo.pop()
        for name in model.model_fields:
            sub, _ = cfgmod._node_at((name,), model)
            if name == "ranging":
                sub, _ = cfgmod._node_at(("ranging", "x"), model)
            if isinstance(sub, type) and issubclass(sub, BaseModel) and sub not in models:
                models.add(sub)
                todo.append(sub)
    assert models - seen == set(), f"config sections without a section in docs/config.md: {models - seen}"
