"""Ranging: from a detection box to an XYZ in the camera frame with a 1-sigma range uncertainty.

One module per method (``known_size``, ``ground_plane``, ``row_curve``), the shared ``Ranger``
protocol and solver in ``base``, object outlines in ``outline``, inverse-variance ``fusion``.
``build_ranger(entry, camera, mount)`` builds the ranger a per-class config entry asks for.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

from edge.camera_model import CameraModel, MountPose
from edge.errors import ConfigError
from edge.interfaces import Ranger
from edge.ranging.base import DEFAULT_SIGMA_PX
from edge.ranging.fusion import FusedRanger, fuse_results
from edge.ranging.ground_plane import GroundPlaneRanger
from edge.ranging.known_size import KnownSizeRanger
from edge.ranging.outline import ObjectShape
from edge.ranging.row_curve import RowCurve, RowCurveRanger, fit_row_curve

__all__ = [
    "METHOD_BUILDERS",
    "FusedRanger",
    "GroundPlaneRanger",
    "KnownSizeRanger",
    "ObjectShape",
    "Ranger",
    "RowCurve",
    "RowCurveRanger",
    "StereoContext",
    "build_ranger",
    "fit_row_curve",
    "fuse_results",
    "object_shape",
]


def object_shape(entry) -> ObjectShape:
    """The ObjectShape of a config entry (attributes shape, width_m, height_m, depth_m and the
    optional facing); ConfigError for impossible values."""
    try:
        return ObjectShape(
            shape=getattr(entry, "shape", None) or "plate",
            width_m=getattr(entry, "width_m", None),
            height_m=getattr(entry, "height_m", None),
            depth_m=getattr(entry, "depth_m", None),
            facing=getattr(entry, "facing", None) or "robot",
        )
    except ValueError as exc:
        raise ConfigError(f"ranging: {exc}") from exc


def _sigma_px(entry) -> float:
    v = getattr(entry, "sigma_px", None)
    return DEFAULT_SIGMA_PX if v is None else float(v)


def _known_size(entry, camera: CameraModel, mount: MountPose, shape: ObjectShape, **_context) -> Ranger:
    if not shape.has_size:
        raise ConfigError("ranging: method known_size needs the object's width_m and/or height_m")
    return KnownSizeRanger(
        camera, shape, mount, sigma_px=_sigma_px(entry),
        size_sigma_rel=float(getattr(entry, "size_sigma_rel", None) or 0.0),
    )


def _ground_plane(entry, camera: CameraModel, mount: MountPose, shape: ObjectShape, **_context) -> Ranger:
    if not mount.z_m > 0:
        raise ConfigError(f"ranging: method ground_plane needs the camera's height above the floor (camera.mount.z_m > 0), got {mount.z_m}")
    kwargs = {k: float(getattr(entry, k)) for k in ("pitch_sigma_deg", "height_sigma_m", "max_range_m")
              if getattr(entry, k, None) is not None}
    return GroundPlaneRanger(camera, mount, shape if shape.has_size else None, sigma_px=_sigma_px(entry), **kwargs)


def _row_curve(entry, camera: CameraModel, mount: MountPose, shape: ObjectShape, **_context) -> Ranger:
    curve = getattr(entry, "row_curve", None)
    path = getattr(entry, "curve_file", None)
    try:
        if curve is not None:
            curve = RowCurve.coerce(curve)
        elif path:
            curve = RowCurve.from_yaml(path)
        else:
            raise ConfigError("ranging: method row_curve needs row_curve (model, coeffs, valid_rows, rms_m) or curve_file")
        return RowCurveRanger(camera, mount, curve, centre_height_m=shape.centre_height_m, sigma_px=_sigma_px(entry))
    except ValueError as exc:
        raise ConfigError(f"ranging: row_curve: {exc}") from exc


def _depth_map(entry, camera: CameraModel, mount: MountPose, shape: ObjectShape, **_context) -> Ranger:
    from edge.ranging.depth_map import build_depth_map_ranger

    return build_depth_map_ranger(entry, camera)


def _stereo(entry, camera: CameraModel, mount: MountPose, shape: ObjectShape, *, stereo=None, **_context) -> Ranger:
    from edge.ranging.stereo import build_stereo_ranger

    if stereo is None:
        raise ConfigError("ranging: method stereo needs camera.stereo (a calibration, or rectified: true with baseline_m)")
    return build_stereo_ranger(entry, camera, mount, stereo.config, baseline_m=stereo.baseline_m,
                               disparity_offset_px=stereo.disparity_offset_px)


# Method name -> builder(entry, camera, mount, shape, **context); context: ``stereo`` (a
# StereoContext) for the stereo method.
METHOD_BUILDERS: dict[str, Callable[..., Ranger]] = {
    "known_size": _known_size,
    "ground_plane": _ground_plane,
    "row_curve": _row_curve,
    "depth_map": _depth_map,
    "stereo": _stereo,
}


@dataclass(frozen=True)
class StereoContext:
    """What the stereo method needs beyond the entry: the ``camera.stereo`` settings (or any
    object with max_disparity_px, block_size, mode), the baseline and the rectified pair's
    principal-point offset (cx_left - cx_right, 0 for most rigs)."""

    config: object
    baseline_m: float
    disparity_offset_px: float = 0.0


def build_ranger(entry, camera: CameraModel, mount: MountPose, *, stereo: Optional[StereoContext] = None) -> Ranger:
    """The ranger for one per-class config entry: ``entry.method`` a method name or a list of
    them (a list gives a ``FusedRanger``); the object's size, shape, row curve and sigma_px from
    the entry's attributes. ``camera`` must already be scaled to the source resolution (and be
    the rectified left camera when the frames are a rectified stereo pair)."""
    methods = entry.method
    names = (methods,) if isinstance(methods, str) else tuple(methods)
    if not names:
        raise ConfigError("ranging: method: give at least one method")
    shape = object_shape(entry)
    rangers = []
    for name in names:
        builder = METHOD_BUILDERS.get(name)
        if builder is None:
            raise ConfigError(f"ranging: method {name!r} is not available; choose from {sorted(METHOD_BUILDERS)}")
        rangers.append(builder(entry, camera, mount, shape, stereo=stereo))
    return rangers[0] if len(rangers) == 1 else FusedRanger(rangers)
