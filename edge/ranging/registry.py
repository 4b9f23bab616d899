"""The registry of ranging methods: ``METHODS[name]`` holds everything the rest of the
application knows about a method: its wire code, what it needs from its config entry and from the
rest of the configuration, how its ranger is built, and its line of help.

Adding a method is one module (the ranger) plus one :class:`MethodSpec` entry here. The
configuration's ``method`` choices and checks, the wire codes (:data:`METHOD_CODES`, the
``method`` field of binary protocol v1, mcu/edgerange_proto.h and docs/protocol.md) and
``edge calibrate check`` are read from this table; tests/edge/test_registries.py checks that
every entry has a wire code, a config check and a line in the docs.

The needs and checks take the config objects duck-typed (``entry.width_m``,
``config.camera.mount.z_m``) so that this module does not import :mod:`edge.config`, which
imports it; what a method needs from the source is asked of the source-scheme registry
(:mod:`drivers.schemes`); the builders import their ranger modules when called.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional, Union

from drivers.schemes import SCHEMES
from edge.errors import ConfigError
from edge.urls import url_scheme

__all__ = ["METHODS", "METHOD_CODES", "MethodSpec", "WIRE_ONLY_CODES"]

#: A problem found in a configuration: the key path and the message.
Problem = tuple[tuple[Union[str, int], ...], str]


def _no_needs(_entry: Any) -> list[str]:
    return []


def _no_checks(_config: Any, _name: str, _entry: Any) -> list[Problem]:
    return []


@dataclass(frozen=True)
class MethodSpec:
    """One ranging method.

    ``code``: its wire code. ``help``: one line for the configuration help. ``needs(entry)``:
    what is missing from its ranging entry (messages, empty when complete). ``check(config,
    name, entry)``: problems with the rest of the configuration (a camera height, a depth
    source), each with its key path. ``build(entry, camera, mount, shape, stereo=)``: the
    ranger (``stereo``: an :class:`edge.ranging.StereoContext` or None). ``floor_contact``: the
    method takes a box's bottom edge as the object's floor contact."""

    name: str
    code: int
    help: str
    build: Callable[..., Any]
    needs: Callable[[Any], list[str]] = _no_needs
    check: Callable[[Any, str, Any], list[Problem]] = _no_checks
    floor_contact: bool = False


def _sigma_px(entry) -> float:
    from edge.ranging.base import DEFAULT_SIGMA_PX

    v = getattr(entry, "sigma_px", None)
    return DEFAULT_SIGMA_PX if v is None else float(v)


def _knobs(entry, keys: tuple[str, ...]) -> dict[str, float]:
    """The entry's values of ``keys`` that are set (the ranger's own defaults stand for the rest)."""
    return {k: float(getattr(entry, k)) for k in keys if getattr(entry, k, None) is not None}


# ----- known_size --------------------------------------------------------------------------------
def _known_size_needs(entry) -> list[str]:
    if entry.width_m is None and entry.height_m is None:
        return ["known_size needs width_m and/or height_m (the object's real size)"]
    return []


def _build_known_size(entry, camera, mount, shape, **_context):
    from edge.ranging.known_size import KnownSizeRanger

    if not shape.has_size:
        raise ConfigError("ranging: method known_size needs the object's width_m and/or height_m")
    return KnownSizeRanger(camera, shape, mount, sigma_px=_sigma_px(entry), **_knobs(entry, ("size_sigma_rel",)))


# ----- ground_plane ------------------------------------------------------------------------------
def _ground_plane_check(config, name: str, _entry) -> list[Problem]:
    z = config.camera.mount.z_m
    if z > 0:
        return []
    return [(("camera", "mount", "z_m"),
             f"ranging.{name} uses ground_plane, which needs the camera height above the floor (> 0), got {z}")]


def _build_ground_plane(entry, camera, mount, shape, **_context):
    from edge.ranging.ground_plane import GroundPlaneRanger

    if not mount.z_m > 0:
        raise ConfigError(f"ranging: method ground_plane needs the camera's height above the floor (camera.mount.z_m > 0), got {mount.z_m}")
    return GroundPlaneRanger(camera, mount, shape if shape.has_size else None, sigma_px=_sigma_px(entry),
                             **_knobs(entry, ("pitch_sigma_deg", "roll_sigma_deg", "height_sigma_m", "max_range_m")))


# ----- row_curve ---------------------------------------------------------------------------------
def _row_curve_needs(entry) -> list[str]:
    if entry.row_curve is None and entry.curve_file is None:
        return ["row_curve needs row_curve (inline) or curve_file (from `edge calibrate`)"]
    return []


def _build_row_curve(entry, camera, mount, shape, **_context):
    from edge.ranging.row_curve import RowCurve, RowCurveRanger

    curve = getattr(entry, "row_curve", None)
    path = getattr(entry, "curve_file", None)
    try:
        if curve is not None:
            curve = RowCurve.coerce(curve)
        elif path:
            curve = RowCurve.from_yaml(path)
        else:
            raise ConfigError("ranging: method row_curve needs row_curve (model, coeffs, valid_rows, rms_m) or curve_file")
        return RowCurveRanger(camera, mount, curve, centre_height_m=shape.centre_height_m, sigma_px=_sigma_px(entry),
                              **_knobs(entry, ("pitch_sigma_deg", "height_sigma_m")))
    except ValueError as exc:
        raise ConfigError(f"ranging: row_curve: {exc}") from exc


# ----- stereo and depth_map: what the source must deliver ----------------------------------------
def _source(config):
    url = config.source.url
    return url, SCHEMES.get(url_scheme(url) or "")


def _stereo_check(config, name: str, _entry) -> list[Problem]:
    if config.camera.stereo is not None:
        return []  # the pair's geometry is configured (`edge measure --right` needs nothing more)
    url, scheme = _source(config)
    where = ("ranging", name, "method")
    if scheme is not None and "right" in scheme.may_provide:
        if "right" in scheme.provides(url):
            return []
        # the source renders a right view only when asked for one
        hint = scheme.hints.get("right")
        return [(where, f"stereo on {url} needs a rendered pair: " + (f"add {hint} to source.url " if hint else "")
                 + "or configure camera.stereo")]
    return [(where, "stereo needs camera.stereo (and source.right_url for two cameras)")]


def _build_stereo(entry, camera, mount, shape, *, stereo=None, **_context):
    from edge.ranging.stereo import build_stereo_ranger

    if stereo is None:
        raise ConfigError("ranging: method stereo needs camera.stereo (a calibration, or rectified: true with baseline_m)")
    return build_stereo_ranger(entry, camera, mount, stereo.config, baseline_m=stereo.baseline_m,
                               disparity_offset_px=stereo.disparity_offset_px)


def _depth_map_check(config, name: str, _entry) -> list[Problem]:
    url, scheme = _source(config)
    where = ("ranging", name, "method")
    if scheme is None or "depth" not in scheme.may_provide:
        depth = sorted((s for s in SCHEMES.values() if "depth" in s.may_provide), key=lambda s: "depth" in s.hints)
        forms = " or ".join(f"{s.name}://" + (f"...{s.hints['depth']}" if "depth" in s.hints else "") for s in depth)
        return [(where, f"depth_map needs a depth source ({forms}), source.url is {url}")]
    if "depth" not in scheme.provides(url):
        hint = scheme.hints.get("depth")
        return [(where, f"depth_map on {url} needs its depth image: "
                 + (f"add {hint} to source.url" if hint else "this source has none"))]
    return []


def _build_depth_map(entry, camera, mount, shape, **_context):
    from edge.ranging.depth_map import build_depth_map_ranger

    return build_depth_map_ranger(entry, camera)


# ----- pnp --------------------------------------------------------------------------------------
def _pnp_needs(entry) -> list[str]:
    out = []
    if entry.width_m is None or entry.height_m is None:
        out.append("pnp needs width_m and height_m (the printed label's size)")
    if getattr(entry, "shape", "plate") != "plate":
        out.append(f"pnp ranges a flat label (shape: plate), not a {entry.shape}")
    return out


def _build_pnp(entry, camera, mount, shape, **_context):
    from edge.ranging.pnp import PnPRanger

    w, h = shape.size_wh_m
    if shape.shape != "plate" or w is None or h is None:
        raise ConfigError("ranging: method pnp needs a plate (the label) with width_m and height_m")
    return PnPRanger(camera, w, h, mount, sigma_px=_sigma_px(entry), facing=shape.facing,
                     **_knobs(entry, ("size_sigma_rel",)))


METHODS: dict[str, MethodSpec] = {
    m.name: m
    for m in (
        MethodSpec("known_size", 1, "the box's size in pixels against the object's real width_m and/or height_m",
                   _build_known_size, needs=_known_size_needs),
        MethodSpec("ground_plane", 2, "the box's bottom edge on the floor, from the camera's height and pitch",
                   _build_ground_plane, check=_ground_plane_check, floor_contact=True),
        MethodSpec("row_curve", 3, "the box's bottom row through a fitted distance-from-row curve",
                   _build_row_curve, needs=_row_curve_needs, floor_contact=True),
        MethodSpec("stereo", 4, "disparity inside the box between the two views of a rectified pair",
                   _build_stereo, check=_stereo_check),
        MethodSpec("depth_map", 5, "the depth image of an OAK or the simulator, sampled inside the box",
                   _build_depth_map, check=_depth_map_check),
        MethodSpec("pnp", 6, "the pose of a printed label's four corners against its width_m x height_m "
                   "(known_size when no corners are found)", _build_pnp, needs=_pnp_needs),
    )
}

#: Wire codes that are not configurable methods: ``none`` (no range), ``fused`` (several
#: methods combined by inverse variance).
WIRE_ONLY_CODES: dict[str, int] = {"none": 0, "fused": 7}

#: Every wire code of the ``method`` field (binary protocol v1), by method name.
METHOD_CODES: dict[str, int] = dict(sorted({**WIRE_ONLY_CODES, **{m.name: m.code for m in METHODS.values()}}.items(),
                                           key=lambda kv: kv[1]))


def method_spec(name: str) -> Optional[MethodSpec]:
    """The entry of ``name``, or None."""
    return METHODS.get(name)
