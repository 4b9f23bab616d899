"""The registry of frame-source URL schemes: ``SCHEMES[name]`` says how a ``name://...`` source
is opened, what its frames carry and how the configuration checks it.

A URL without ``://`` (a device, a camera index, a video file, an image folder, a GStreamer
pipeline) is not a scheme: :func:`drivers.camera.open_source` opens those itself. Adding a source
kind is one driver module plus one :class:`SourceScheme` entry here; the configuration's accepted
schemes, its error messages and its cross-checks (intrinsics, depth, a rendered stereo pair) are read
from this table.

This module is imported when a configuration is checked, so it imports no OpenCV, depthai or
simulator at module level: each opener imports its driver when called.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Literal, Optional

from edge.errors import CameraError
from edge.urls import parse_url
from drivers.sim_url import SimUrl, parse_sim_url

__all__ = ["LOCAL_FORMS", "SCHEMES", "Capability", "SourceScheme"]

#: What a source's frames may carry beyond the image: ``depth`` (``Frame.depth_m``), ``right``
#: (the right view of a rectified pair).
Capability = Literal["depth", "right"]


def _nothing(_url: str) -> frozenset:
    return frozenset()


@dataclass(frozen=True)
class SourceScheme:
    """One URL scheme of frame sources.

    ``open(url, **request)`` makes the (unopened) source; ``request`` holds ``width``,
    ``height``, ``fps``, ``fourcc``, ``camera`` and ``mount``. ``help``: its one-line description.
    ``intrinsics``: ``"packaged"`` when the application supplies a camera model for it (the
    simulator's), ``"device"`` when the source brings its own once open (an OAK), None when
    ``camera.intrinsics`` is required. ``provides(url)``: what frames of this URL carry (a subset
    of ``may_provide``); ``hints``: the URL option that asks for a capability the scheme delivers
    only on request (``{"depth": "?depth=1"}``). ``pairs_itself``: the scheme makes its own
    stereo pair (``?sbs=`` and ``right_url`` do not apply). ``renders``: frames are made on
    demand (``edge bench`` reads them unpaced). ``baseline_m(url)``: the baseline of a pair the
    source renders, or None. ``warmup_frames(url)``: frames ``edge bench`` runs before timing
    beyond its usual 10 (a source that fills a cache first), or None. ``check(url)``: what is
    wrong with the URL, found without opening it (the configuration reports it), or None.
    ``live``: a device or stream that may come up after the service starts (a camera still
    enumerating, a network camera still booting): one that cannot be opened at start is waited
    for (``service.wait_for_camera``) instead of ending the run."""

    name: str
    help: str
    open: Callable[..., Any]
    intrinsics: Optional[Literal["packaged", "device"]] = None
    may_provide: frozenset[Capability] = frozenset()
    provides: Callable[[str], frozenset[Capability]] = _nothing
    hints: dict[Capability, str] = field(default_factory=dict)
    pairs_itself: bool = False
    renders: bool = False
    baseline_m: Callable[[str], Optional[float]] = lambda _url: None
    warmup_frames: Callable[[str], Optional[int]] = lambda _url: None
    check: Callable[[str], Optional[str]] = lambda _url: None
    live: bool = False


# ----- sim:// ------------------------------------------------------------------------------------
def _sim(url: str) -> Optional[SimUrl]:
    try:
        return parse_sim_url(url)
    except ValueError:
        return None  # check() reports it


def _sim_check(url: str) -> Optional[str]:
    try:
        parse_sim_url(url)
    except ValueError as exc:
        return str(exc)
    return None


def _open_sim(url: str, *, width=None, height=None, fps=None, camera=None, mount=None, **_request):
    if camera is None:
        raise CameraError(f"{url}: a sim:// source needs the camera model (camera.intrinsics)")
    from drivers.sim import SimSource  # the simulator is only imported when asked for

    if width or height:
        w, h = camera.image_size_wh
        camera = camera.scaled_to(int(width or w * (height or h) // h), int(height or h * (width or w) // w))
    src = SimSource(url, camera, mount)
    if fps is not None and "fps" not in parse_url(url).options:
        src.fps = float(fps)
    return src


def _sim_warmup(url: str) -> Optional[int]:
    """A cached scene renders its whole first period before it replays: time after it."""
    sim = _sim(url)
    return int(sim.period_s * sim.clock_fps) if sim is not None and sim.cache else None


def _sim_provides(url: str) -> frozenset:
    sim = _sim(url)
    if sim is None:
        return frozenset()
    return frozenset(name for name, on in (("depth", sim.depth), ("right", sim.baseline_m > 0)) if on)


def _sim_baseline_m(url: str) -> Optional[float]:
    sim = _sim(url)
    return sim.baseline_m if sim is not None and sim.baseline_m > 0 else None


# ----- oak:// ------------------------------------------------------------------------------------
def _open_oak(url: str, *, width=None, height=None, fps=None, **_request):
    from drivers.oak import open_oak_source  # depthai itself is imported only on open()

    return open_oak_source(url, width=width, height=height, fps=fps)


# ----- replay:// ---------------------------------------------------------------------------------
def _replay_source_facts(url: str) -> dict:
    """The ``source`` part of a recording's manifest ({} when it cannot be read)."""
    from drivers.replay import manifest_of  # reads the manifest only

    manifest = manifest_of(url)
    return (manifest or {}).get("source") or {}


def _open_replay(url: str, **request):
    from drivers.replay import open_replay

    return open_replay(url, **request)


def _replay_check(url: str) -> Optional[str]:
    from drivers.replay import check_url

    return check_url(url)


# ----- streams -----------------------------------------------------------------------------------
def _open_stream(url: str, *, width=None, height=None, fps=None, fourcc=None, **_request):
    from drivers.capture import VideoCaptureSource

    return VideoCaptureSource(url, width=width, height=height, fps=fps, fourcc=fourcc)


def _stream(name: str, what: str) -> SourceScheme:
    return SourceScheme(name, f"{name}://...: {what} (OpenCV's FFmpeg back end)", _open_stream, live=True)


SCHEMES: dict[str, SourceScheme] = {
    s.name: s
    for s in (
        SourceScheme(
            "sim",
            "sim://greenhouse, sim://warehouse: simulated scenes with ground truth (options seed, fps, "
            "stereo=B a rectified pair with baseline B metres, depth=1 the depth image, loop, period, noise, cache)",
            _open_sim, intrinsics="packaged", may_provide=frozenset({"depth", "right"}), provides=_sim_provides,
            hints={"depth": "?depth=1", "right": "?stereo=0.06 (the baseline in metres)"},
            pairs_itself=True, renders=True, baseline_m=_sim_baseline_m, warmup_frames=_sim_warmup,
            check=_sim_check,
        ),
        SourceScheme(
            "oak", "oak://[device id]: a Luxonis OAK, depth aligned to the colour image, the device's calibration",
            _open_oak, intrinsics="device", may_provide=frozenset({"depth"}),
            provides=lambda _url: frozenset({"depth"}), pairs_itself=True, live=True,
        ),
        SourceScheme(
            "replay", "replay://DIR: a recording of `edge run --record DIR`, every frame with its recorded "
            "capture time (option speed=recorded, the default, or max)",
            _open_replay, intrinsics="device", may_provide=frozenset({"depth", "right"}),
            provides=lambda url: frozenset(_replay_source_facts(url).get("provides", ("depth", "right"))),
            pairs_itself=True, baseline_m=lambda url: _replay_source_facts(url).get("baseline_m"),
            check=_replay_check,
        ),
        _stream("rtsp", "an RTSP stream"),
        _stream("rtsps", "an RTSP stream over TLS"),
        _stream("rtmp", "an RTMP stream"),
        _stream("http", "an HTTP stream (MJPEG, HLS, a video file)"),
        _stream("https", "an HTTPS stream"),
        _stream("udp", "a UDP stream (MPEG-TS)"),
        _stream("tcp", "a TCP stream"),
        _stream("srt", "an SRT stream"),
    )
}

#: The sources that are not schemes, as error messages list them.
LOCAL_FORMS = "a device (/dev/video0), a camera index, a video file, an image folder or a GStreamer pipeline"

