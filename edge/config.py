"""The configuration: one YAML file validated into frozen, typed objects.

``load_config(path)`` reads a YAML file, ``parse_config(data, source=..., base_dir=...)`` validates
a mapping already in memory. Both return a :class:`Config` whose sections are frozen pydantic
models (assignment raises, lists are tuples, mappings are read-only). Every problem found is
reported at once in one :class:`~edge.errors.ConfigError`, one line per problem, each naming the
file and the key path::

    robot.yaml: detector.confidence: 1.7 is not between 0 and 1
    robot.yaml: link.baudrat: unknown key (did you mean baudrate?)

Validation is declarative (field constraints, ``Literal`` choices, a few model validators per
section; the section models are in :mod:`edge.config_sections`, the ranging methods, wire formats
and source schemes they accept come from the registries :mod:`edge.ranging.registry`,
:mod:`edge.protocol.registry` and :mod:`drivers.schemes`); rules that span sections (a camera calibration is needed for real cameras,
``ground_plane`` needs the camera height, files must exist, ...) run after the sections
validate. Relative paths resolve against the config file's folder and are absolute in the result.
The file is read by :mod:`edge.config_yaml` (a bounded read, a YAML loader that builds no dates,
sets or other surprises); the checks that read the files a config names are in
:mod:`edge.config_files`.
The full reference is docs/config.md.
"""

from __future__ import annotations

import difflib
import logging
import os
import sys
from collections.abc import Mapping as AbcMapping
from pathlib import Path
from typing import Annotated, Any, Iterable, Literal, Optional, Union, get_args, get_origin

import annotated_types
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from drivers.schemes import SCHEMES
from edge.config_sections import (
    RANGING_METHODS,
    CameraConfig,
    Config,
    DepthMapSettings,
    DetectorConfig,
    FrozenMap,
    LinkConfig,
    LogConfig,
    MountConfig,
    PipelineConfig,
    PreviewConfig,
    RangingEntry,
    RecordConfig,
    RowCurve,
    ServiceConfig,
    SourceConfig,
    StereoConfig,
    TrackingConfig,
)
from edge.config_files import file_problems, is_file
from edge.config_yaml import brief, parse_yaml, read_text
from edge.errors import ConfigError
from edge.ranging.registry import METHODS
from edge.urls import url_scheme

__all__ = [
    "CameraConfig",
    "Config",
    "DepthMapSettings",
    "DetectorConfig",
    "FrozenMap",
    "LinkConfig",
    "LogConfig",
    "MountConfig",
    "PipelineConfig",
    "PreviewConfig",
    "RANGING_METHODS",
    "RangingEntry",
    "RecordConfig",
    "RowCurve",
    "ServiceConfig",
    "SourceConfig",
    "StereoConfig",
    "TrackingConfig",
    "check_config_main",
    "config_summary",
    "default_config_path",
    "load_config",
    "load_row_curve",
    "parse_config",
    "url_scheme",
]

log = logging.getLogger("edge.config")

# ----- checks across sections --------------------------------------------------------------------
Problem = tuple[tuple[Union[str, int], ...], str]


def _cross_checks(cfg: Config) -> list[Problem]:
    problems: list[Problem] = []
    scheme = SCHEMES.get(cfg.source.scheme or "")
    if cfg.camera.intrinsics is None and (scheme is None or scheme.intrinsics is None):
        own = " and ".join(f"{s.name}://" for s in SCHEMES.values() if s.intrinsics is not None)
        problems.append(
            (("camera", "intrinsics"),
             f"required for source {cfg.source.url} (only {own} sources may omit it; "
             "make one with `edge calibrate intrinsics`)")
        )
    if cfg.source.right_url is not None and cfg.camera.stereo is None:
        problems.append((("camera", "stereo"), "source.right_url is set, so camera.stereo is needed (calibration or rectified + baseline_m)"))
    for name, entry in cfg.ranging.items():
        for method in entry.method:
            problems += METHODS[method].check(cfg, name, entry)
    names = cfg.detector.names
    if names is not None:
        for section, keys in (("ranging", cfg.ranging), ("detector.class_confidence", cfg.detector.class_confidence)):
            for key in keys:
                if key not in names:
                    problems.append(
                        (tuple(section.split(".")) + (key,), "not a class of detector.names"
                         + (_suggest(key, names) or f" ({', '.join(map(str, names[:12]))}{', ...' if len(names) > 12 else ''})"))
                    )
    return problems


def _file_checks(cfg: Config) -> list[Problem]:
    files: list[tuple[tuple, Optional[Path], str]] = [
        (("camera", "intrinsics"), cfg.camera.intrinsics, "make one with `edge calibrate intrinsics`"),
        (("camera", "stereo", "calibration"), cfg.camera.stereo.calibration if cfg.camera.stereo else None,
         "make one with `edge calibrate stereo`"),
        (("detector", "model"), cfg.detector.model, "or set detector.model: null for the bundled model"),
    ]
    files += [
        (("ranging", name, "curve_file"), e.curve_file, "fit one with `edge calibrate`")
        for name, e in cfg.ranging.items()
    ]
    problems = [
        (loc, f"{path}: file not found ({hint})") for loc, path, hint in files if path is not None and not is_file(path)
    ]
    return problems + file_problems(cfg)


def _load_curve_files(cfg: Config) -> tuple[Config, list[Problem]]:
    """Fill ``row_curve`` of every entry that names a ``curve_file``."""
    problems: list[Problem] = []
    entries = dict(cfg.ranging)
    for name, entry in cfg.ranging.items():
        if entry.curve_file is None:
            continue
        try:
            curve = load_row_curve(entry.curve_file)
        except ConfigError as exc:
            problems += [(("ranging", name, "curve_file"), line) for line in str(exc).splitlines()]
            continue
        entries[name] = entry.model_copy(update={"row_curve": curve})
    if problems:
        return cfg, problems
    return cfg.model_copy(update={"ranging": FrozenMap(entries)}), []


# ----- error messages ----------------------------------------------------------------------------
_EXPECTED = {
    "int_type": "an integer",
    "int_from_float": "an integer",
    "int_parsing": "an integer",
    "float_type": "a number",
    "float_parsing": "a number",
    "bool_type": "true or false",
    "bool_parsing": "true or false",
    "string_type": "a string",
    "dict_type": "a mapping",
    "model_type": "a mapping",
    "model_attributes_type": "a mapping",
    "tuple_type": "a list",
    "list_type": "a list",
    "path_type": "a path",
    "finite_number": "a finite number",
}
_YAML_TYPE = {bool: "boolean", int: "integer", float: "number", str: "string", dict: "mapping", list: "list", type(None): "null"}


def _suggest(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1, cutoff=0.6)
    return f" (did you mean {close[0]}?)" if close else ""


def _unwrap(tp: Any, meta: list) -> tuple[Any, list]:
    """Strip ``Annotated`` (collecting its constraints) and ``Optional``."""
    while True:
        if get_origin(tp) is Annotated:
            base, *extra = get_args(tp)
            for item in extra:
                meta = meta + (list(item.metadata) if isinstance(item, FieldInfo) else [item])
            tp = base
            continue
        if get_origin(tp) is Union or type(tp).__name__ == "UnionType":
            members = [a for a in get_args(tp) if a is not type(None)]
            if len(members) == 1:
                tp = members[0]
                continue
        return tp, meta


def _node_at(loc: tuple, root: type[BaseModel]) -> tuple[Any, list]:
    """The type and constraints the schema of ``root`` expects at ``loc`` (None when unknown)."""
    tp, meta = root, []
    for part in loc:
        tp, meta = _unwrap(tp, meta)
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            field = tp.model_fields.get(part) if isinstance(part, str) else None
            if field is None:
                return None, []
            tp, meta = field.annotation, list(field.metadata)
        elif get_origin(tp) in (AbcMapping, dict) and isinstance(part, str):
            tp, meta = get_args(tp)[1], []
        elif get_origin(tp) is tuple and isinstance(part, int):
            args = get_args(tp)
            tp, meta = (args[0] if len(args) == 2 and args[1] is Ellipsis else args[part]), []
        else:
            return None, []
    return _unwrap(tp, meta)


def _bounds_message(value: Any, meta: list) -> Optional[str]:
    lo = next((m for m in meta if isinstance(m, (annotated_types.Ge, annotated_types.Gt))), None)
    hi = next((m for m in meta if isinstance(m, (annotated_types.Le, annotated_types.Lt))), None)
    lo_v = None if lo is None else getattr(lo, "ge", getattr(lo, "gt", None))
    hi_v = None if hi is None else getattr(hi, "le", getattr(hi, "lt", None))
    if lo is not None and hi is not None:
        if isinstance(lo, annotated_types.Ge) and isinstance(hi, annotated_types.Le):
            return f"{brief(value)} is not between {lo_v} and {hi_v}"
        left = "[" if isinstance(lo, annotated_types.Ge) else "("
        right = "]" if isinstance(hi, annotated_types.Le) else ")"
        return f"{brief(value)} is not in {left}{lo_v}, {hi_v}{right}"
    if lo is not None:
        return f"{brief(value)} is not {'>=' if isinstance(lo, annotated_types.Ge) else '>'} {lo_v}"
    if hi is not None:
        return f"{brief(value)} is not {'<=' if isinstance(hi, annotated_types.Le) else '<'} {hi_v}"
    return None


def _message(err: dict, root: type[BaseModel]) -> str:
    """One readable reason for a pydantic error: the value, and what was expected."""
    kind, loc, value, ctx = err["type"], err["loc"], err.get("input"), err.get("ctx") or {}
    if kind == "extra_forbidden":
        parent, _ = _node_at(loc[:-1], root)
        fields = parent.model_fields if isinstance(parent, type) and issubclass(parent, BaseModel) else ()
        return "unknown key" + _suggest(loc[-1], fields)
    if kind == "missing":
        return "required key is missing"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        return _bounds_message(value, _node_at(loc, root)[1]) or err["msg"]
    if kind == "multiple_of":
        return f"{brief(value)} is not a multiple of {ctx.get('multiple_of')}"
    if kind == "literal_error":
        tp, _ = _node_at(loc, root)
        choices = [str(c) for c in get_args(tp)] if get_origin(tp) is Literal else []
        return f"{brief(value)} is not one of {', '.join(choices) or ctx.get('expected')}" + (_suggest(value, choices) if isinstance(value, str) else "")
    if kind in ("too_short", "too_long", "string_too_short", "string_too_long"):
        lo, hi = ctx.get("min_length"), ctx.get("max_length")
        _, meta = _node_at(loc, root)
        lo = next((m.min_length for m in meta if isinstance(m, annotated_types.MinLen)), lo)
        hi = next((m.max_length for m in meta if isinstance(m, annotated_types.MaxLen)), hi)
        unit = "character" if isinstance(value, str) else "item"
        unit += "" if (hi if hi is not None else lo) == 1 else "s"
        want = f"{lo}" if lo == hi else (f"at least {lo}" if hi is None else f"at most {hi}" if lo in (None, 0) else f"{lo} to {hi}")
        got = len(value) if hasattr(value, "__len__") else ctx.get("actual_length")
        return f"expected {want} {unit}, got {got}: {brief(value)}"
    if kind in _EXPECTED:
        return f"expected {_EXPECTED[kind]}, got {_YAML_TYPE.get(type(value), type(value).__name__)} {brief(value)}"
    msg = err["msg"]
    return msg[len("Value error, "):] if msg.startswith("Value error, ") else msg


def _display_loc(loc: tuple, data: Any) -> str:
    """``detector.imgsz[1]``; an index pydantic added to a single value (``method: stereo``) is dropped."""
    parts: list[str] = []
    node = data
    for part in loc:
        if isinstance(part, int):
            if not isinstance(node, list):
                break
            parts[-1] += f"[{part}]"
            node = node[part] if 0 <= part < len(node) else None
        else:
            parts.append(str(part))
            node = node.get(part) if isinstance(node, dict) else None
    return ".".join(parts)


def _own_errors(exc: ValidationError) -> list[dict]:
    """The errors, less a list's "too short" that only echoes the failure of one of its items
    (pydantic counts the items that validated)."""
    errors = exc.errors()
    failed_items = {tuple(e["loc"][:-1]) for e in errors if e["loc"] and isinstance(e["loc"][-1], int)}
    return [e for e in errors if not (e["type"] == "too_short" and tuple(e["loc"]) in failed_items)]


#: The longest reason reported for one key (a huge value is elided, never repeated in full).
_MAX_MESSAGE = 300


def _format(source: str, problems: Iterable[Problem], data: Any) -> ConfigError:
    lines = []
    for loc, msg in problems:
        where = _display_loc(loc, data)
        where = where if len(where) <= _MAX_MESSAGE // 2 else where[: _MAX_MESSAGE // 2 - 3] + "..."
        msg = msg if len(msg) <= _MAX_MESSAGE else msg[: _MAX_MESSAGE - 3] + "..."
        lines.append(f"{source}: {where}: {msg}" if where else f"{source}: {msg}")
    # a value that fails each member of a union the same way is one problem, said once
    return ConfigError("\n".join(dict.fromkeys(lines)))


# ----- public API --------------------------------------------------------------------------------
def _calibration_kind(data: dict) -> Optional[str]:
    """What an ``edge calibrate`` output given where a config belongs is, and where it goes
    (None for anything else): no config has a top-level ``camera_matrix``, nor a ``source``
    that is a string."""
    if "camera_matrix" in data and "R1" in data:
        return "a stereo calibration (edge calibrate stereo); name it in a config as camera.stereo.calibration: FILE"
    if "camera_matrix" in data:
        return "a camera calibration (edge calibrate); name it in a config as camera.intrinsics: FILE"
    if data.get("source") == "chessboard_on_floor":
        return "a ground calibration (edge calibrate ground); copy its camera.mount section into your config"
    if data.get("source") == "row_curve_fit":
        return "a row curve (edge calibrate row-curve); name it in a ranging entry as curve_file: FILE"
    return None


def parse_config(data: Any, *, source: str = "<config>", base_dir: Path, check_files: bool = True) -> Config:
    """Validate ``data`` (the parsed YAML) into a :class:`Config`.

    ``source`` names the file in messages; relative paths resolve against ``base_dir``. With
    ``check_files`` (the default) the named files must exist and curve files are loaded into
    ``RangingEntry.row_curve``; without it only the schema and the cross-section rules are
    checked (for linting a config on another machine). Raises ConfigError listing every problem."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: the top level must be a mapping of sections ({', '.join(Config.model_fields)}), "
            f"got {_YAML_TYPE.get(type(data), type(data).__name__)}"
        )
    not_a_config = _calibration_kind(data)
    if not_a_config:
        raise ConfigError(f"{source}: not a config but {not_a_config}")
    base = Path(os.path.abspath(base_dir))
    try:
        cfg = Config.model_validate(data, context={"base_dir": base})
    except ValidationError as exc:
        raise _format(source, [(tuple(e["loc"]), _message(e, Config)) for e in _own_errors(exc)], data) from None
    problems = _cross_checks(cfg)
    if check_files:
        problems += _file_checks(cfg)
    if problems:
        raise _format(source, problems, data)
    if check_files:
        cfg, problems = _load_curve_files(cfg)
        if problems:
            raise _format(source, problems, data)
    cfg._source_path = source
    return cfg


def _read_yaml(path: Path, source: str) -> Any:
    return parse_yaml(read_text(path, source, what="YAML file"), source)


def load_config(path: str | Path, *, check_files: bool = True) -> Config:
    """Read and validate a YAML config file; see :func:`parse_config`."""
    p = Path(path).expanduser()
    source = str(path)
    data = _read_yaml(p, source)
    try:
        return parse_config(data, source=source, base_dir=p.parent, check_files=check_files)
    except ConfigError:
        raise
    except Exception as exc:  # noqa: BLE001 - a value no check foresaw is still a config error, not a crash
        log.debug("validating %s failed", source, exc_info=True)
        raise ConfigError(f"{source}: cannot be validated: {type(exc).__name__}: {brief(str(exc))}") from exc


def load_row_curve(path: str | Path) -> RowCurve:
    """Read a row-curve file: a YAML mapping with the keys of an inline ``row_curve``
    (``model``, ``coeffs``, ``valid_rows``, ``rms_m``, optional ``image_size_wh``); other keys
    (fit samples, notes) are ignored."""
    p = Path(path)
    source = str(path)
    data = _read_yaml(p, source)
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping with model, coeffs, valid_rows, rms_m")
    known = {k: v for k, v in data.items() if k in RowCurve.model_fields}
    try:
        return RowCurve.model_validate(known)
    except ValidationError as exc:
        raise _format(source, [(tuple(e["loc"]), _message(e, RowCurve)) for e in exc.errors()], known) from None


def default_config_path() -> Path:
    """config/default.yaml of the checkout, or the packaged copy (edge/data/default.yaml) when
    running from an installed wheel."""
    here = Path(__file__).resolve().parent
    checkout = here.parent / "config" / "default.yaml"
    return checkout if checkout.is_file() else here / "data" / "default.yaml"


def config_summary(cfg: Config) -> list[str]:
    """The lines of ``edge check-config``'s summary of a valid config."""
    src = cfg.source
    size = f" {src.width or '?'}x{src.height or '?'}" if src.width or src.height else ""
    fps = f" @ {src.fps:g} fps" if src.fps else ""
    m = cfg.camera.mount
    intr = str(cfg.camera.intrinsics) if cfg.camera.intrinsics else "from the source"
    stereo = ""
    if cfg.camera.stereo is not None:
        s = cfg.camera.stereo
        stereo = f"; stereo {'rectified, baseline ' + format(s.baseline_m, 'g') + ' m' if s.rectified else s.calibration}"
    det = cfg.detector
    ranging = "; ".join(f"{name}: {'+'.join(e.method)}" for name, e in cfg.ranging.items()) or "none"
    ln = cfg.link
    return [
        f"  source:   {src.url}{size}{fps}" + (f" + {src.right_url}" if src.right_url else ""),
        f"  camera:   intrinsics {intr}; mount z {m.z_m:g} m, pitch {m.pitch_deg:g} deg{stereo}",
        f"  detector: {det.model or 'bundled model'}, confidence {det.confidence:g}, iou {det.iou:g}",
        f"  ranging:  {ranging}",
        f"  link:     {ln.url} @ {ln.baudrate} baud, {ln.protocol}, heartbeat {ln.heartbeat_hz:g} Hz, max {ln.max_targets} targets",
    ] + ([f"  preview:  {cfg.preview.listen}, up to {cfg.preview.max_fps:g} JPEGs/s"] if cfg.preview.listen else [])


def check_config_main(path: str | Path) -> int:
    """``edge check-config FILE``: print ``FILE: OK`` and a summary (exit 0) or the errors (exit 2)."""
    try:
        cfg = load_config(path)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return exc.exit_code
    print(f"{path}: OK")
    print("\n".join(config_summary(cfg)))
    return 0
