"""The sections of the configuration: frozen pydantic models, one per YAML section, with their
field constraints and the model validators that stay inside one section.

:mod:`edge.config` loads and validates a file into :class:`Config` and runs the checks that span
sections; import the models from there (``from edge.config import RangingEntry``).
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Mapping as AbcMapping
from pathlib import Path
from typing import Annotated, Any, Iterable, Literal, Mapping, Optional, get_args, get_origin

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    Strict,
    ValidationInfo,
    WrapSerializer,
    model_validator,
)
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError

from drivers.schemes import LOCAL_FORMS, SCHEMES
from edge.camera_model import MountPose
from edge.preview.address import parse_listen
from edge.protocol.registry import WIRE_FORMATS
from edge.ranging.registry import METHODS
from edge.urls import url_scheme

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


#: Longest path and file name a config may name (Linux PATH_MAX and NAME_MAX), and longest URL.
_MAX_PATH, _MAX_NAME, _MAX_URL = 4096, 255, 2048


def _is_container(field: FieldInfo) -> bool:
    tp = field.annotation
    return (isinstance(tp, type) and issubclass(tp, BaseModel)) or get_origin(tp) in (AbcMapping, dict)


def _resolve_path(p: Path, info: ValidationInfo) -> Path:
    text = str(p)
    if len(text) > _MAX_PATH or any(len(part) > _MAX_NAME for part in p.parts) or "\0" in text:
        raise PydanticCustomError(
            "path", "not a usable path ({n} characters; at most {max_path}, {max_name} per name, no NUL)",
            {"n": len(text), "max_path": _MAX_PATH, "max_name": _MAX_NAME})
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
    seen: set = set()
    repeated: set = set()
    for x in v:  # one pass: a list of many names is checked in linear time
        (repeated if x in seen else seen).add(x)
    dups = sorted(repr(x) for x in repeated)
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
ClassName = Annotated[str, Field(min_length=1, max_length=100)]
# Physically sensible ranges, so that a value the check accepts is one the run can use.
Metres = Annotated[float, Field(ge=-100, le=100)]
Size_m = Annotated[float, Field(gt=0, le=100)]
Rate_hz = Annotated[float, Field(ge=0.01, le=1000)]
Seconds = Annotated[float, Field(gt=0, le=86400)]
ImageSide = Annotated[int, Field(gt=0, le=16384)]
#: The network's input side: a multiple of the YOLO stride 32.
InputSide = Annotated[int, Field(ge=32, le=4096, multiple_of=32)]
#: The wire carries the class id in one byte.
MAX_CLASSES = 256


def _frozen_mapping(value_type: Any) -> Any:
    """A read-only ``{class_name: value}`` mapping, serialised as a plain dict."""
    return Annotated[
        Mapping[ClassName, value_type],
        Field(max_length=MAX_CLASSES),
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
        problem = SCHEMES[scheme].check(url)
        if problem is not None:
            raise PydanticCustomError("url", "{why}", {"why": problem})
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


SourceUrl = Annotated[str, BeforeValidator(_index_to_str), Field(min_length=1, max_length=_MAX_URL), AfterValidator(_check_source_url)]


# ----- sections ----------------------------------------------------------------------------------
class SourceConfig(_Section):
    """Where frames come from. ``width``/``height``/``fps``/``fourcc`` are requests to the device
    (None: the device's default); ``width`` and ``height`` go together. For a stereo source they
    are the size of ONE view (a side-by-side device is asked for 2·width x height)."""

    url: SourceUrl = "sim://warehouse"
    width: Optional[ImageSide] = None
    height: Optional[ImageSide] = None
    fps: Optional[Rate_hz] = None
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

    x_m: Metres = 0.0
    y_m: Metres = 0.0
    z_m: Annotated[float, Field(ge=0, le=100)] = 0.0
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
    baseline_m: Optional[Size_m] = None
    max_disparity_px: Annotated[int, Field(ge=16, le=1024, multiple_of=16)] = 128
    block_size: Annotated[int, Field(ge=1, le=15)] = 5
    mode: Literal["sgbm", "sgbm_3way", "hh", "hh4"] = "sgbm_3way"
    # the relative 1-sigma of focal x baseline (calibration, mount flex), in the stereo range's sigma
    calibration_sigma_rel: Annotated[float, Field(ge=0)] = 0.005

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
        Annotated[tuple[InputSide, ...], Strict(False), BeforeValidator(_int_square), Field(min_length=2, max_length=2)]
    ] = None
    names: Optional[
        Annotated[tuple[ClassName, ...], Strict(False), Field(min_length=1, max_length=MAX_CLASSES), AfterValidator(_unique)]
    ] = None
    threads: Optional[Annotated[int, Field(ge=1, le=1024)]] = None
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
    image_size_wh: Optional[Annotated[tuple[ImageSide, ...], Strict(False), Field(min_length=2, max_length=2)]] = None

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
    lower_mm: Annotated[int, Field(ge=0, le=100_000)] = 100
    upper_mm: Annotated[int, Field(gt=0, le=100_000)] = 10000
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
    width_m: Optional[Size_m] = None
    height_m: Optional[Size_m] = None
    shape: Literal["sphere", "plate", "cuboid"] = "plate"
    depth_m: Optional[Size_m] = None
    row_curve: Optional[RowCurve] = None
    curve_file: Optional[ConfigPath] = None
    sigma_px: Annotated[float, Field(gt=0, le=1000)] = 1.0
    facing: Literal["robot", "camera"] = "robot"
    depth_map: DepthMapSettings = Field(default_factory=DepthMapSettings)
    # known_size: the relative 1-sigma spread of the class's real size (docs/ranging.md, error sources)
    size_sigma_rel: Annotated[float, Field(ge=0)] = 0.05
    # ground_plane: the mount's 1-sigma pitch, roll and height spread on a moving robot, the farthest contact
    pitch_sigma_deg: Annotated[float, Field(ge=0)] = 1.0
    roll_sigma_deg: Annotated[float, Field(ge=0)] = 1.0
    height_sigma_m: Annotated[float, Field(ge=0)] = 0.03
    max_range_m: Annotated[float, Field(gt=0, le=1000)] = 50.0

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
        curve = "row_curve" if self.row_curve is not None else "curve_file" if self.curve_file is not None else None
        if curve is not None and "row_curve" not in self.method:
            problems.append(f"{curve} is only used by method row_curve (method is {', '.join(self.method)})")
        if self.shape == "sphere" and None not in (self.width_m, self.height_m) and self.width_m != self.height_m:
            problems.append(
                f"a sphere has one diameter, but width_m {self.width_m} and height_m {self.height_m} differ"
            )
        if self.depth_m is not None and self.shape != "cuboid":
            problems.append(f"depth_m is only used with shape: cuboid (shape is {self.shape})")
        if problems:
            raise PydanticCustomError("ranging", "; ".join(problems), {})
        return self


class MavlinkConfig(_Section):
    """``link.protocol: mavlink``: our MAVLink system and component ids, the OBSTACLE_DISTANCE
    sector width (None: the 72 sectors tile the camera's horizontal view), the distances the
    autopilot is told the sensor covers, and whether DISTANCE_SENSOR goes out (docs/protocol.md,
    "MAVLink")."""

    system_id: Annotated[int, Field(ge=1, le=255)] = 1
    component_id: Annotated[int, Field(ge=1, le=255)] = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    sector_deg: Optional[Annotated[float, Field(gt=0, le=5)]] = None
    min_distance_m: Annotated[float, Field(ge=0, le=100)] = 0.2
    max_distance_m: Annotated[float, Field(gt=0, le=655)] = 10.0
    distance_sensor: bool = True

    @model_validator(mode="after")
    def _distances_ordered(self) -> "MavlinkConfig":
        if self.min_distance_m >= self.max_distance_m:
            raise PydanticCustomError(
                "mavlink", "min_distance_m {low} must be below max_distance_m {high}",
                {"low": self.min_distance_m, "high": self.max_distance_m})
        return self


class LinkConfig(_Section):
    """The serial link to the robot's controller (a pyserial URL). ``heartbeat_hz`` left out or
    null is the protocol's rate: 1 Hz, MAVLink's heartbeat rate, when ``protocol`` is ``mavlink``,
    else 2 Hz."""

    url: Annotated[str, Field(min_length=1, max_length=_MAX_URL), AfterValidator(_check_link_url)] = "loop://"
    baudrate: Annotated[int, Field(ge=50, le=20_000_000)] = 115200
    protocol: Literal[tuple(WIRE_FORMATS)] = "binary"  # type: ignore[valid-type]
    wire_version: Annotated[int, Field(ge=1, le=2)] = 2  # binary: the version sent (both are decoded)
    heartbeat_hz: Annotated[float, Field(ge=0.1, le=100)] = 2.0
    max_targets: Annotated[int, Field(ge=0, le=255)] = 8
    queue_packets: Annotated[int, Field(ge=1, le=10_000)] = 8
    max_age_s: Annotated[float, Field(gt=0, le=60)] = 0.5
    mavlink: MavlinkConfig = Field(default_factory=MavlinkConfig)

    @model_validator(mode="before")
    @classmethod
    def _mavlink_heartbeat(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("heartbeat_hz") is None:
            return {**data, "heartbeat_hz": 1.0 if data.get("protocol") == "mavlink" else 2.0}
        return data


class TrackingConfig(_Section):
    """Tracks (:mod:`edge.tracking`): two-stage association (detections of at least
    ``high_confidence`` first, then those down to ``low_confidence`` against the tracks left; only
    strong ones start tracks) by class, box overlap (IoU >= ``iou_min``) and predicted 3D
    position; a track unseen for more than ``max_missed`` frames is lost (unsent) and ends after
    ``keep_lost_frames`` frames unseen unless its predicted position finds it again. With ``filter`` each track
    has a constant-velocity Kalman filter in the robot frame (:mod:`edge.filter3d`): process noise
    ``accel_sigma_mps2``, velocity prior ``velocity_prior`` (the other tracks' velocity, or zero
    with ``speed_sigma_mps``), lateral measurement sigma
    ``range * tan(bearing_sigma_deg)``, gate ``gate_chi2``; ``send`` says whether the filtered or
    the raw values go out; ``predict_to_send`` predicts them to the time of sending."""

    enabled: bool = True
    iou_min: Annotated[float, Field(gt=0, le=1)] = 0.2
    max_missed: Annotated[int, Field(ge=0, le=1000)] = 3
    keep_lost_frames: Optional[Annotated[int, Field(ge=0, le=10000)]] = None
    high_confidence: Fraction = 0.25
    low_confidence: Fraction = 0.1
    filter: bool = True
    send: Literal["filtered", "raw"] = "filtered"
    accel_sigma_mps2: Annotated[float, Field(gt=0, le=100)] = 1.0
    speed_sigma_mps: Annotated[float, Field(gt=0, le=100)] = 2.0
    velocity_prior: Literal["tracks", "zero"] = "tracks"
    bearing_sigma_deg: Annotated[float, Field(gt=0, lt=45)] = 1.0
    gate_chi2: Annotated[float, Field(gt=0, le=1000)] = 11.345
    predict_to_send: bool = False

    @model_validator(mode="after")
    def _confidences_ordered(self) -> "TrackingConfig":
        if self.low_confidence > self.high_confidence:
            raise PydanticCustomError(
                "tracking", "low_confidence {low} is above high_confidence {high}",
                {"low": self.low_confidence, "high": self.high_confidence})
        if self.keep_lost_frames is not None and self.keep_lost_frames < self.max_missed:
            raise PydanticCustomError(
                "tracking", "keep_lost_frames {keep} is below max_missed {missed}",
                {"keep": self.keep_lost_frames, "missed": self.max_missed})
        return self


class PipelineConfig(_Section):
    """The loop. ``max_fps`` caps the processing rate (None: as fast as frames arrive).
    ``overlap`` detects the next frame in a second thread while the current one is ranged and
    sent, so the loop runs at the detector's pace (False: one frame at a time, one thread)."""

    max_fps: Optional[Rate_hz] = None
    overlap: bool = True
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)


class ServiceConfig(_Section):
    """Running under systemd: watchdog pings, the periodic status line, a lost camera.
    ``wait_for_camera``: a camera device or stream that cannot be opened at start is waited for
    as a lost one is (False: ``edge run`` exits 2)."""

    watchdog: bool = True
    status_interval_s: Seconds = 10.0
    stall_s: Seconds = 5.0
    camera_stall_s: Seconds = 2.0
    reconnect_max_s: Seconds = 5.0
    wait_for_camera: bool = True


class RecordConfig(_Section):
    """Recording the loop (docs/recording.md): ``dir`` None records nothing; else every run writes
    a new recording folder under it, the segments under ``dir`` stay below ``max_mb`` (oldest
    deleted first) and the file system keeps ``min_free_mb`` free."""

    dir: Optional[ConfigPath] = None
    max_mb: Annotated[float, Field(ge=16)] = 4096.0
    format: Literal["lossless", "mjpeg"] = "lossless"
    min_free_mb: Annotated[float, Field(ge=0)] = 1024.0


def _check_listen(v: Optional[str]) -> Optional[str]:
    if v is not None:
        try:
            parse_listen(v)
        except ValueError as exc:
            raise PydanticCustomError("listen", "{msg}", {"msg": str(exc)}) from None
    return v


class PreviewConfig(_Section):
    """The live preview page (:mod:`edge.preview`): off while ``listen`` is null; ``PORT`` alone
    binds to 127.0.0.1. JPEGs at most ``max_fps`` a second, of ``jpeg_quality``."""

    listen: Annotated[Optional[str], AfterValidator(_check_listen)] = None
    max_fps: Annotated[float, Field(gt=0, le=60)] = 10.0
    jpeg_quality: Annotated[int, Field(ge=10, le=100)] = 80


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
    preview: PreviewConfig = Field(default_factory=PreviewConfig)
    log: LogConfig = Field(default_factory=LogConfig)
    record: RecordConfig = Field(default_factory=RecordConfig)

    _source_path: str = PrivateAttr(default="<config>")

    @property
    def source_path(self) -> str:
        """The file this config was read from, as messages name it (``<config>`` when built from data)."""
        return self._source_path

    def __eq__(self, other: object) -> bool:
        # Equal settings are equal configs, whichever file they came from.
        return isinstance(other, Config) and self.__dict__ == other.__dict__

    def to_dict(self) -> dict:
        """Plain, JSON-ready data (paths as strings, tuples as lists) that parses back to an equal
        config: a row curve read from its ``curve_file`` is written inline, without the file (the
        data does not depend on the file being there)."""
        data = self.model_dump(mode="json")
        for entry in data.get("ranging", {}).values():
            if entry.get("row_curve") is not None:
                entry["curve_file"] = None
        return data
