"""The options of a ``sim://KIND?...`` source URL, parsed without importing the simulator (the
configuration checks them, :class:`drivers.sim.SimSource` runs them)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from edge.urls import parse_url

__all__ = ["MOTION_SCENES", "SIM_OPTIONS", "SIM_SCENES", "SimUrl", "parse_sim_url"]

SIM_OPTIONS = ("seed", "fps", "stereo", "depth", "loop", "period", "noise", "cache", "motion")
#: The moving robots of ``?motion=`` (``sim.sequences.MOTIONS``) and the scene each drives through.
MOTION_SCENES = {"agv": "warehouse", "harvester": "greenhouse"}
#: The scenes ``sim://KIND`` renders (``sim.scenes.SCENE_KINDS``; named here so that checking a
#: URL imports no simulator).
SIM_SCENES = ("greenhouse", "warehouse")
#: Ranges of the numeric options: frame rate (0: as fast as read), stereo baseline, scene period.
_MAX_FPS, _MAX_BASELINE_M, _MAX_PERIOD_S = 1000.0, 10.0, 86400.0
#: Most frames ``cache=1`` may keep (about 0.9 MB each at 640x480).
_MAX_CACHED_FRAMES = 1000


@dataclass(frozen=True)
class SimUrl:
    """``kind`` (the scene's name, lower case, not checked here), ``seed``, ``fps`` (0: as fast as
    the consumer reads), ``baseline_m`` (``stereo``; 0: mono), ``depth``, ``loop``, ``period_s``,
    ``noise``, ``cache``, ``motion`` (empty: the straight slow drive); see
    :class:`drivers.sim.SimSource`."""

    kind: str
    seed: int = 0
    fps: float = 15.0
    baseline_m: float = 0.0
    depth: bool = False
    loop: bool = True
    period_s: float = 10.0
    noise: bool = True
    cache: bool = False
    motion: str = ""

    @property
    def clock_fps(self) -> float:
        """The scene clock's rate: ``fps``, or 15 when frames come as fast as they are read."""
        return self.fps if self.fps > 0 else 15.0


def parse_sim_url(url: str, error: type[Exception] = ValueError) -> SimUrl:
    """The options of ``url``; ``error`` (naming the URL and the option) for a URL that is not
    ``sim://``, an unknown option or a bad value."""
    parsed = parse_url(url, error=error)
    if parsed.scheme != "sim":
        raise error(f"{url}: not a sim:// URL")
    q = parsed.options.check(SIM_OPTIONS)
    sim = SimUrl(
        kind=parsed.target.strip("/").lower(),
        seed=q.integer("seed", 0),
        fps=q.number("fps", 15.0),
        baseline_m=q.number("stereo", 0.0, empty=0.0),
        depth=q.flag("depth", False, empty=False),
        loop=q.flag("loop", True),
        period_s=q.number("period", 10.0),
        noise=q.flag("noise", True),
        cache=q.flag("cache", False),
        motion=(q.get("motion") or "").lower(),
    )
    if sim.kind not in SIM_SCENES:
        raise error(f"{url}: unknown scene {sim.kind!r}; expected " + " or ".join(f"sim://{k}" for k in SIM_SCENES))
    numbers = (sim.fps, sim.baseline_m, sim.period_s)
    if not all(math.isfinite(v) for v in numbers) or not (
        0 <= sim.fps <= _MAX_FPS and 0 <= sim.baseline_m <= _MAX_BASELINE_M and 0 < sim.period_s <= _MAX_PERIOD_S
    ):
        raise error(f"{url}: fps must be in 0..{_MAX_FPS:g}, stereo in 0..{_MAX_BASELINE_M:g} (metres) "
                    f"and period in (0, {_MAX_PERIOD_S:g}] (seconds)")
    if not 0 <= sim.seed < 2**32:
        raise error(f"{url}: seed must be in 0..{2**32 - 1}")
    if sim.cache and sim.period_s * sim.clock_fps > _MAX_CACHED_FRAMES:
        raise error(f"{url}: cache=1 keeps period x fps = {sim.period_s * sim.clock_fps:g} frames in memory; "
                    f"at most {_MAX_CACHED_FRAMES} (shorten period or lower fps)")
    if sim.motion and MOTION_SCENES.get(sim.motion) != sim.kind:
        forms = ", ".join(f"sim://{scene}?motion={m}" for m, scene in MOTION_SCENES.items())
        raise error(f"{url}: motion {sim.motion!r} is not a motion of this scene; choose from {forms}")
    return sim
