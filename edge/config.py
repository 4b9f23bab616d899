"""The configuration: one YAML file validated into frozen, typed objects.

``load_config(path)`` reads a YAML file, ``parse_config(data, source=..., base_dir=...)`` validates
a mapping already in memory. Both return a :class:`Config` whose sections are frozen pydantic
models (assignment raises, lists are tuples, mappings are read-only). Every problem found is
reported at once in one :class:`~edge.errors.ConfigError`, one line per problem, each naming the
file and the key path::

    robot.yaml: detector.confidence: 1.7 is not between 0 and 1
    robot.yaml: link.baudrat: unknown key (did you mean baudrate?)

Validation is declarative (field constraints, ``Literal`` choices, a few model validators per
section); rules that span sections (a camera calibration is needed for real cameras,
``ground_plane`` needs the camera height, files must exist, ...) run after the sections
validate. Relative paths resolve against the config file's folder and are absolute in the result.
The full reference is docs/config.md.
"""

from __future__ import annotations

import difflib
import os
import sys
from collections.abc import Mapping as AbcMapping
from pathlib import Path
from typing import Annotated, Any, Iterable, Literal, Mapping, Optional, Union, get_args, get_origin

import annotated_types
import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    Strict,
    ValidationError,
    ValidationInfo,
    WrapSerializer,
    model_validator,
)
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError

from drivers.schemes import LOCAL_FORMS, SCHEMES
from edge.camera_model import MountPose
from edge.errors import ConfigError
from edge.protocol.registry import WIRE_FORMATS
from edge.ranging.registry import METHODS
from edge.urls import url_scheme

__all__ = [
    "CameraConfig",
    "Config",
    "DetectorConfig",
    "FrozenMap",
    "LinkConfig",
    "LogConfig",
    "MountConfig",
    "PipelineConfig",
    "RANGING_METHODS",
    "RangingEntry",
    "RowCurve",
    "ServiceConfig",
    "SourceConfig",
    "StereoConfig",
    "check_config_main",
    "default_config_path",
    "load_config",
    "load_row_curve",
    "parse_config",
    "url_scheme",
]

#: The ranging methods a config entry may name: the keys of the method registry.
RangingMethod = Literal[tuple(METHODS)]  # type: ignore[valid-type]
RANGING_METHODS: tuple[str, ...] = get_args(RangingMethod)

#: URL schemes a frame source may use; anything without ``://`` is a device, index, file or folder.
SOURCE_SCHEMES: tuple[str, ...] = tuple(SCHEMES)
#: pyserial ``serial_for_url`` schemes.
LINK_SCHEMES = ("loop", "socket", "rfc2217", "spy", "alt", "hwgrep", "cp2110")


# ----- building blocks ---------------------------------------------------------------------------
class _Section(BaseModel):
    """Base of every section: frozen, unknown keys rejected, no type coercion, no NaN/inf."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _empty_subsections(cls, data: Any) -> Any:
        # `camera:` or `mount:` written with nothing under it is YAML null: take the defaults.
        if isinstance(data, dict):
            return {
                k: v
                for k, v in data.items()
                if not (v is None and k in cls.model_fields and _is_container(cls.model_fields[k]))
            }
        return data


def _is_container(field: FieldInfo) -> bool:
    tp = field.annotation
    return (isinstance(tp, type) and issubclass(tp, BaseModel)) or get_origin(tp) in (AbcMapping, dict)


def _resolve_path(p: Path, info: ValidationInfo) -> Path:
    base = Path((info.context or {}).get("base_dir") or os.getcwd())
    return Path(os.path.normpath(base / p.expanduser()))


class FrozenMap(AbcMapping):
    """A read-only mapping (picklable and copyable, unlike ``MappingProxyType``)."""

    __slots__ = ("_items",)

    def __init__(self, items: Any = ()) -> None:
        self._items = dict(items)

    def __getitem__(self, key: Any) -> Any:
        return self._items[key]

    def __iter__(self):
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __repr__(self) -> str:
        return f"FrozenMap({self._items!r})"


def _unique(v: tuple) -> tuple:
    dups = sorted({repr(x) for x in v if v.count(x) > 1})
    if dups:
        raise PydanticCustomError("duplicate", "lists {dups} more than once", {"dups": ", ".join(dups)})
    return v


def _pair_ascending(v: tuple) -> tuple:
    if v[0] >= v[1]:
        raise PydanticCustomError("order", "[{a}, {b}]: the first value must be below the second", {"a": v[0], "b": v[1]})
    return v


#: A file path; relative paths resolve against the config file's folder.
ConfigPath = Annotated[Path, Strict(False), AfterValidator(_resolve_path)]
PositiveFloat = Annotated[float, Field(gt=0)]
PositiveInt = Annotated[int, Field(gt=0)]
Fraction = Annotated[float, Field(ge=0, le=1)]
Angle = Annotated[float, Field(ge=-180, le=180)]
ClassName = Annotated[str, Field(min_length=1)]


def _frozen_mapping(value_type: Any) -> Any:
    """A read-only ``{class_name: value}`` mapping, serialised as a plain dict."""
    return Annotated[
        Mapping[ClassName, value_type],
        AfterValidator(FrozenMap),
        WrapSerializer(lambda v, nxt: nxt(dict(v))),
    ]


def _as_list(v: Any) -> Any:
    return [v] if isinstance(v, str) else v


def _int_square(v: Any) -> Any:
    return [v, v] if isinstance(v, int) and not isinstance(v, bool) else v


def _index_to_str(v: Any) -> Any:
    # `url: 0` (a camera index) arrives from YAML as an int.
    return str(v) if isinstance(v, int) and not isinstance(v, bool) else v


def _scheme_error(scheme: str, known: Iterable[str], what: str) -> PydanticCustomError:
    known = tuple(known)
    close = difflib.get_close_matches(scheme, known, n=1)
    hint = f" (did you mean {close[0]}://?)" if close else ""
    return PydanticCustomError(
        "url_scheme",
        "unknown scheme {scheme}://{hint}; {what}",
        {"scheme": scheme, "hint": hint, "what": what},
    )


def _check_source_url(url: str, info: ValidationInfo) -> str:
    scheme = url_scheme(url)
    if scheme is not None:
        if scheme not in SOURCE_SCHEMES:
            raise _scheme_error(
                scheme,
                SOURCE_SCHEMES,
                "use " + ", ".join(s + "://" for s in SOURCE_SCHEMES) + ", " + LOCAL_FORMS,
            )
        return url
    if "!" in url or url.isdigit() or url.startswith("/dev/"):
        return url
    resolved = str(_resolve_path(Path(url), info))  # a video file or an image folder
    return resolved + os.sep if url.endswith(("/", os.sep)) else resolved


def _check_link_url(url: str) -> str:
    """The link driver's own URL check (what ``edge run`` applies), so that a URL the config
    accepts is one the link opens; an unknown scheme gets a did-you-mean hint first."""
    scheme = url_scheme(url)
    if scheme is not None and scheme not in LINK_SCHEMES:
        raise _scheme_error(scheme, LINK_SCHEMES, "use a port (/dev/ttyACM0) or " + ", ".join(s + "://" for s in LINK_SCHEMES))
    from drivers.serial_link import parse_link_url  # pyserial is imported only when a config is checked
    from edge.errors import LinkError

    try:
        parse_link_url(url)
    except LinkError as exc:
        raise PydanticCustomError("url", "{why}", {"why": str(exc)}) from None
    return url


SourceUrl = Annotated[str, BeforeValidator(_index_to_str), Field(min_length=1), AfterValidator(_check_source_url)]


# ----- sections ----------------------------------------------------------------------------------
class SourceConfig(_Section):
    """Where frames come from. ``width``/``height``/``fps``/``fourcc`` are requests to the device
    (None: the device's default); ``width`` and ``height`` go together. For a stereo source they
    are the size of ONE view (a side-by-side device is asked for 2·width x height)."""

    url: SourceUrl = "sim://warehouse"
    width: Optional[PositiveInt] = None
    height: Optional[PositiveInt] = None
    fps: Optional[PositiveFloat] = None
    fourcc: Optional[Annotated[str, Field(min_length=4, max_length=4)]] = None
    right_url: Optional[SourceUrl] = None

    @property
    def scheme(self) -> Optional[str]:
        """``sim``, ``oak``, ``rtsp``, ... or None for a device, index, file, folder or pipeline."""
        return url_scheme(self.url)

    @model_validator(mode="after")
    def _size_pair(self) -> "SourceConfig":
        if (self.width is None) != (self.height is None):
            given, missing = ("width", "height") if self.height is None else ("height", "width")
            raise PydanticCustomError(
                "size", "{given} is set but {missing} is not: give both (the size of one view for stereo) or neither",
                {"given": given, "missing": missing},
            )
        return self


class MountConfig(_Section):
    """The camera's pose in the robot frame (REP-103, origin on the floor); pitch_deg > 0 tilts
    the camera down."""

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: Annotated[float, Field(ge=0)] = 0.0
    roll_deg: Angle = 0.0
    pitch_deg: Angle = 0.0
    yaw_deg: Angle = 0.0

    def to_pose(self) -> MountPose:
        """The :class:`~edge.camera_model.MountPose` the geometry code uses."""
        return MountPose(**self.model_dump())


class StereoConfig(_Section):
    """A stereo pair: either raw images with a stereo calibration (rectified at start), or images
    already rectified (OAK, many stereo cameras, data sets) with their baseline."""

    calibration: Optional[ConfigPath] = None
    rectified: bool = False
    baseline_m: Optional[PositiveFloat] = None
    max_disparity_px: Annotated[int, Field(ge=16, le=1024, multiple_of=16)] = 128
    block_size: Annotated[int, Field(ge=1, le=15)] = 5
    mode: Literal["sgbm", "sgbm_3way", "hh", "hh4"] = "sgbm_3way"

    @model_validator(mode="after")
    def _consistent(self) -> "StereoConfig":
        if self.rectified and self.baseline_m is None:
            raise PydanticCustomError("stereo", "rectified: true needs baseline_m (the distance between the two optical centres)", {})
        if not self.rectified and self.calibration is None:
            raise PydanticCustomError(
                "stereo", "rectified: false needs calibration (from `edge calibrate stereo`), or set rectified: true with baseline_m", {}
            )
        if self.block_size % 2 == 0:
            raise PydanticCustomError("stereo", "block_size: {n} must be odd", {"n": self.block_size})
        return self


class CameraConfig(_Section):
    """Intrinsics (a calibration YAML), the mount pose and, optionally, the stereo pair."""

    intrinsics: Optional[ConfigPath] = None
    mount: MountConfig = Field(default_factory=MountConfig)
    stereo: Optional[StereoConfig] = None


class DetectorConfig(_Section):
    """The YOLO ONNX detector. ``imgsz`` is (h, w) (an int n means (n, n)); ``imgsz`` and ``names``
    override the model's metadata; ``class_confidence`` overrides ``confidence`` per class."""

    model: Optional[ConfigPath] = None
    confidence: Fraction = 0.25
    iou: Fraction = 0.45
    class_confidence: _frozen_mapping(Fraction) = Field(default_factory=FrozenMap)
    max_detections: Annotated[int, Field(ge=1, le=1000)] = 100
    imgsz: Optional[
        Annotated[tuple[PositiveInt, ...], Strict(False), BeforeValidator(_int_square), Field(min_length=2, max_length=2)]
    ] = None
    names: Optional[Annotated[tuple[ClassName, ...], Strict(False), Field(min_length=1), AfterValidator(_unique)]] = None
    threads: Optional[Annotated[int, Field(ge=1)]] = None
    layout: Optional[Literal["v5", "v8", "end2end"]] = None


_CURVE_COEFFS = {"exp2": ("a", "b", "c", "f"), "poly3": ("c0", "c1", "c2", "c3")}


class RowCurve(_Section):
    """Distance from the contact row v: ``exp2``: d = a·e^(b·v) + c·e^(f·v); ``poly3``:
    d = c0 + c1·v + c2·v² + c3·v³. Valid for rows in ``valid_rows``; ``rms_m`` is the fit residual;
    ``image_size_wh`` the resolution the rows were measured at (rows are rescaled when the source
    runs at another resolution of the same aspect; None: the camera's own)."""

    model: Literal["exp2", "poly3"] = "exp2"
    coeffs: Annotated[tuple[float, ...], Strict(False)]
    valid_rows: Annotated[tuple[Annotated[float, Field(ge=0)], ...], Strict(False), Field(min_length=2, max_length=2), AfterValidator(_pair_ascending)]
    rms_m: Annotated[float, Field(ge=0)]
    image_size_wh: Optional[Annotated[tuple[PositiveInt, ...], Strict(False), Field(min_length=2, max_length=2)]] = None

    @model_validator(mode="after")
    def _coeff_count(self) -> "RowCurve":
        names = _CURVE_COEFFS[self.model]
        if len(self.coeffs) != len(names):
            raise PydanticCustomError(
                "curve",
                "coeffs: model {model} needs {n} coefficients ({names}), got {got}",
                {"model": self.model, "n": len(names), "names": ", ".join(names), "got": len(self.coeffs)},
            )
        return self


class DepthMapSettings(_Section):
    """depthai SpatialLocationCalculator settings of the ``depth_map`` method: the box scaled
    about its centre by ``scale_factor``, depths strictly between ``lower_mm`` and ``upper_mm``,
    reduced by ``algorithm``."""

    scale_factor: Annotated[float, Field(gt=0, le=1)] = 0.5
    # whole millimetres, as the device's thresholds (and the ranger) take them
    lower_mm: Annotated[int, Field(ge=0)] = 100
    upper_mm: PositiveInt = 10000
    algorithm: Literal["median", "average", "mean", "min", "max", "mode"] = "median"
    step_px: Optional[Annotated[int, Field(ge=1)]] = None
    sigma_floor_rel: Annotated[float, Field(ge=0)] = 0.01
    min_valid_px: Annotated[int, Field(ge=1)] = 1

    @model_validator(mode="after")
    def _order(self) -> "DepthMapSettings":
        if not self.upper_mm > self.lower_mm:
            raise PydanticCustomError("depth", "upper_mm {u} must be above lower_mm {l}", {"u": self.upper_mm, "l": self.lower_mm})
        return self


class RangingEntry(_Section):
    """How one class is ranged. ``method`` is always a tuple; several methods are fused by
    inverse variance. Sizes are the object's real extent: for a ``sphere`` its diameter, for a
    ``plate`` its width and height, for a ``cuboid`` its front face plus ``depth_m``."""

    method: Annotated[
        tuple[RangingMethod, ...], Strict(False), BeforeValidator(_as_list), Field(min_length=1), AfterValidator(_unique)
    ]
    width_m: Optional[PositiveFloat] = None
    height_m: Optional[PositiveFloat] = None
    shape: Literal["sphere", "plate", "cuboid"] = "plate"
    depth_m: Optional[PositiveFloat] = None
    row_curve: Optional[RowCurve] = None
    curve_file: Optional[ConfigPath] = None
    sigma_px: PositiveFloat = 1.0
    facing: Literal["robot", "camera"] = "robot"
    depth_map: DepthMapSettings = Field(default_factory=DepthMapSettings)

    @property
    def fused(self) -> bool:
        """True when several methods are combined."""
        return len(self.method) > 1

    @model_validator(mode="after")
    def _needs(self) -> "RangingEntry":
        problems = []
        for name in self.method:
            problems += METHODS[name].needs(self)
        if self.row_curve is not None and self.curve_file is not None:
            problems.append("give row_curve or curve_file, not both")
        if self.shape == "sphere" and None not in (self.width_m, self.height_m) and self.width_m != self.height_m:
            problems.append(
                f"a sphere has one diameter, but width_m {self.width_m} and height_m {self.height_m} differ"
            )
        if self.depth_m is not None and self.shape != "cuboid":
            problems.append(f"depth_m is only used with shape: cuboid (shape is {self.shape})")
        if problems:
            raise PydanticCustomError("ranging", "; ".join(problems), {})
        return self


class LinkConfig(_Section):
    """The serial link to the robot's controller (a pyserial URL)."""

    url: Annotated[str, Field(min_length=1), AfterValidator(_check_link_url)] = "loop://"
    baudrate: PositiveInt = 115200
    protocol: Literal[tuple(WIRE_FORMATS)] = "binary"  # type: ignore[valid-type]
    heartbeat_hz: Annotated[float, Field(ge=0.1, le=100)] = 2.0
    max_targets: Annotated[int, Field(ge=0, le=255)] = 8
    queue_packets: Annotated[int, Field(ge=1)] = 8
    max_age_s: PositiveFloat = 0.5


class TrackingConfig(_Section):
    """Track ids: a target keeps its id from frame to frame while its box overlaps its last
    one (same class, IoU >= ``iou_min``); a track unseen for more than ``max_missed`` frames ends.
    Ids only: no prediction and no smoothing of what was measured."""

    enabled: bool = True
    iou_min: Annotated[float, Field(gt=0, le=1)] = 0.3
    max_missed: Annotated[int, Field(ge=0, le=1000)] = 3


class PipelineConfig(_Section):
    """The loop. ``max_fps`` caps the processing rate (None: as fast as frames arrive).
    ``overlap`` detects the next frame in a second thread while the current one is ranged and
    sent, so the loop runs at the detector's pace (False: one frame at a time, one thread)."""

    max_fps: Optional[PositiveFloat] = None
    overlap: bool = True
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)


class ServiceConfig(_Section):
    """Running under systemd: watchdog pings and the periodic status line."""

    watchdog: bool = True
    status_interval_s: PositiveFloat = 10.0
    stall_s: PositiveFloat = 5.0
    camera_stall_s: PositiveFloat = 2.0
    reconnect_max_s: PositiveFloat = 5.0


class LogConfig(_Section):
    level: Annotated[
        Literal["DEBUG", "INFO", "WARNING", "ERROR"], BeforeValidator(lambda v: v.upper() if isinstance(v, str) else v)
    ] = "INFO"


class Config(_Section):
    """The whole configuration. Make it with :func:`load_config` or :func:`parse_config` (they
    also run the checks that span sections)."""

    source: SourceConfig = Field(default_factory=SourceConfig)
    camera: CameraConfig = Field(default_factory=CameraConfig)
    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    ranging: _frozen_mapping(RangingEntry) = Field(default_factory=FrozenMap)
    link: LinkConfig = Field(default_factory=LinkConfig)
    pipeline: PipelineConfig = Field(default_factory=PipelineConfig)
    service: ServiceConfig = Field(default_factory=ServiceConfig)
    log: LogConfig = Field(default_factory=LogConfig)

    _source_path: str = PrivateAttr(default="<config>")

    @property
    def source_path(self) -> str:
        """The file this config was read from, as messages name it (``<config>`` when built from data)."""
        return self._source_path

    def __eq__(self, other: object) -> bool:
        # Equal settings are equal configs, whichever file they came from.
        return isinstance(other, Config) and self.__dict__ == other.__dict__

    def to_dict(self) -> dict:
        """Plain, JSON-ready data (paths as strings, tuples as lists)."""
        return self.model_dump(mode="json")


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
                        (tuple(section.split(".")) + (key,), "not a class of detector.names" + _suggest(key, names))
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
    return [
        (loc, f"{path}: file not found ({hint})") for loc, path, hint in files if path is not None and not path.is_file()
    ]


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
            return f"{value!r} is not between {lo_v} and {hi_v}"
        left = "[" if isinstance(lo, annotated_types.Ge) else "("
        right = "]" if isinstance(hi, annotated_types.Le) else ")"
        return f"{value!r} is not in {left}{lo_v}, {hi_v}{right}"
    if lo is not None:
        return f"{value!r} is not {'>=' if isinstance(lo, annotated_types.Ge) else '>'} {lo_v}"
    if hi is not None:
        return f"{value!r} is not {'<=' if isinstance(hi, annotated_types.Le) else '<'} {hi_v}"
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
        return f"{value!r} is not a multiple of {ctx.get('multiple_of')}"
    if kind == "literal_error":
        tp, _ = _node_at(loc, root)
        choices = [str(c) for c in get_args(tp)] if get_origin(tp) is Literal else []
        return f"{value!r} is not one of {', '.join(choices) or ctx.get('expected')}" + (_suggest(value, choices) if isinstance(value, str) else "")
    if kind in ("too_short", "too_long", "string_too_short", "string_too_long"):
        lo, hi = ctx.get("min_length"), ctx.get("max_length")
        _, meta = _node_at(loc, root)
        lo = next((m.min_length for m in meta if isinstance(m, annotated_types.MinLen)), lo)
        hi = next((m.max_length for m in meta if isinstance(m, annotated_types.MaxLen)), hi)
        unit = "character" if isinstance(value, str) else "item"
        unit += "" if (hi if hi is not None else lo) == 1 else "s"
        want = f"{lo}" if lo == hi else (f"at least {lo}" if hi is None else f"at most {hi}" if lo in (None, 0) else f"{lo} to {hi}")
        got = len(value) if hasattr(value, "__len__") else ctx.get("actual_length")
        return f"expected {want} {unit}, got {got}: {value!r}"
    if kind in _EXPECTED:
        return f"expected {_EXPECTED[kind]}, got {_YAML_TYPE.get(type(value), type(value).__name__)} {value!r}"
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


def _format(source: str, problems: Iterable[Problem], data: Any) -> ConfigError:
    lines = []
    for loc, msg in problems:
        where = _display_loc(loc, data)
        lines.append(f"{source}: {where}: {msg}" if where else f"{source}: {msg}")
    return ConfigError("\n".join(lines))


# ----- public API --------------------------------------------------------------------------------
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
    base = Path(os.path.abspath(base_dir))
    try:
        cfg = Config.model_validate(data, context={"base_dir": base})
    except ValidationError as exc:
        raise _format(source, [(tuple(e["loc"]), _message(e, Config)) for e in exc.errors()], data) from None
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


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that rejects a key given twice in one mapping (YAML would keep the last)."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            hash(key)
        except TypeError:
            continue  # the base constructor reports unhashable keys
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first at line {seen[key] + 1})", key_node.start_mark
            )
        seen[key] = key_node.start_mark.line
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _read_yaml(path: Path, source: str) -> Any:
    if not path.exists():
        raise ConfigError(f"{source}: file not found")
    if path.is_dir():
        raise ConfigError(f"{source}: is a folder, expected a YAML file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{source}: cannot read: {exc}") from exc
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        context = getattr(exc, "context", None)
        detail = f"{problem} ({context})" if context else problem
        raise ConfigError(f"{source}{where}: YAML syntax error: {detail}") from None


def load_config(path: str | Path, *, check_files: bool = True) -> Config:
    """Read and validate a YAML config file; see :func:`parse_config`."""
    p = Path(path).expanduser()
    source = str(path)
    return parse_config(_read_yaml(p, source), source=source, base_dir=p.parent, check_files=check_files)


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


def _summary(cfg: Config) -> list[str]:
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
    ]


def check_config_main(path: str | Path) -> int:
    """``edge check-config FILE``: print ``FILE: OK`` and a summary (exit 0) or the errors (exit 2)."""
    try:
        cfg = load_config(path)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return exc.exit_code
    print(f"{path}: OK")
    print("\n".join(_summary(cfg)))
    return 0
