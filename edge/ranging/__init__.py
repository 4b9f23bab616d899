"""Ranging: from a detection box to an XYZ in the camera frame with a 1-sigma range uncertainty.

One module per method (``known_size``, ``ground_plane``, ``row_curve``, ``stereo``, ``pnp``,
``depth_map``), registered with its wire code, config needs and builder in ``registry``; the
shared ``Ranger`` protocol and solver in ``base``, object outlines in ``outline``,
inverse-variance ``fusion``.
``build_ranger(entry, camera, mount)`` builds the ranger a per-class config entry asks for.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

from edge.camera_model import CameraModel, MountPose
from edge.errors import ConfigError
from edge.interfaces import Ranger
from edge.ranging.fusion import FusedRanger, fuse_results
from edge.ranging.ground_plane import GroundPlaneRanger
from edge.ranging.known_size import KnownSizeRanger
from edge.ranging.outline import ObjectShape
from edge.ranging.registry import METHODS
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


#: Method name -> builder(entry, camera, mount, shape, **context), from the method registry.
METHOD_BUILDERS: dict[str, Callable[..., Ranger]] = {name: spec.build for name, spec in METHODS.items()}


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
        spec = METHODS.get(name)
        if spec is None:
            raise ConfigError(f"ranging: method {name!r} is not available; choose from {sorted(METHODS)}")
        rangers.append(spec.build(entry, camera, mount, shape, stereo=stereo))
    # fused with known_size, stereo searches the disparities of known_size's range +-3 sigma: a
    # leaf or stem in front of a far tomato is then outside the search, not the match
    by_method = {r.method: r for r in rangers}
    stereo_ranger, known = by_method.get("stereo"), by_method.get("known_size")
    if stereo_ranger is not None and known is not None and stereo_ranger.prior is None:
        stereo_ranger.prior = known
    return rangers[0] if len(rangers) == 1 else FusedRanger(rangers)
