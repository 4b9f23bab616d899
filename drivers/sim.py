"""The ``sim://`` frame source: the simulator's scenes (:mod:`sim`) as a camera, with their ground
truth on every frame."""

from __future__ import annotations

import logging
import math
from typing import Optional

import numpy as np

from drivers.sim_url import parse_sim_url
from drivers.source import Pacer, ThreadedSource
from edge.camera_model import CameraModel, MountPose
from edge.errors import CameraError
from sim.render import SimScene
from sim.scenes import SCENE_KINDS, default_mount, make_scene
from sim.sequences import MOTIONS, Sequence

log = logging.getLogger(__name__)


class SimSource(ThreadedSource):
    """``sim://greenhouse`` or ``sim://warehouse`` with query options ``seed`` (0), ``fps`` (15;
    0 = as fast as the consumer reads, no frames dropped), ``stereo`` (baseline in metres: frames
    carry ``right``), ``depth`` (1: frames carry ``depth_m``, Z in metres aligned to the image,
    NaN where nothing is hit; for stereo, the left view's), ``loop`` (1: the drive restarts every ``period`` seconds, 0: the source ends
    after one period), ``period`` (10 s), ``noise`` (1), ``cache`` (0; 1 keeps the frames of the
    first period and replays them on later loops, so a long run costs the CPU no rendering after
    the first period: about 0.9 MB per 640x480 frame, fps·period frames), ``motion`` (``agv`` in
    the warehouse, ``harvester`` in the greenhouse: the robot of :mod:`sim.sequences`, with its
    speed, vibration and floor slope, through that sequence's scene; its mount is ``mount``, the
    motion's own when None). Frame time on the scene's clock is seq / fps (seq / 15 when fps = 0)."""

    def __init__(self, url: str, camera: CameraModel, mount: Optional[MountPose] = None) -> None:
        super().__init__(url)
        options = parse_sim_url(url, CameraError)
        kind = options.kind
        if kind not in SCENE_KINDS:
            raise CameraError(f"{url}: unknown scene {kind!r}; expected sim://greenhouse or sim://warehouse")
        self.seed, self.fps, self.baseline_m, self.depth = options.seed, options.fps, options.baseline_m, options.depth
        self.loop, self.period_s, self.noise, self.cache = options.loop, options.period_s, options.noise, options.cache
        self.kind = kind
        self.motion = options.motion
        self.camera = camera
        if mount is None:
            mount = MOTIONS[self.motion].mount if self.motion else default_mount(kind)
        self.mount = mount
        self.scene: Optional[SimScene] = None
        self._pacer: Optional[Pacer] = None
        self._n = 0
        self._cached: dict[int, tuple[np.ndarray, dict]] = {}

    def _open_device(self) -> None:
        if self.motion:
            n_frames = max(1, int(math.ceil(self.period_s * (self.fps if self.fps > 0 else 15.0))))
            self.scene = Sequence(self.motion, self.seed, n_frames, self.camera, mount=self.mount).scene
        else:
            self.scene = make_scene(self.kind, self.seed, self.camera, self.mount)
        self._pacer = Pacer(self.fps, self._stop)
        self._n = 0
        self.synchronous = self.fps <= 0  # rendered on demand in read(): nothing dropped
        log.info("%s: %dx%d, %s fps, %d objects", self.name, *self.camera.image_size_wh,
                 self.fps or "max", self.scene.n_objects)

    def _frame_extras(self) -> Optional[tuple[np.ndarray, dict]]:
        clock_fps = self.fps if self.fps > 0 else 15.0
        t_s = self._n / clock_fps
        if t_s >= self.period_s:
            if not self.loop:
                return None
            t_s = t_s % self.period_s
        index = int(round(t_s * clock_fps))
        self._n += 1
        hit = self._cached.get(index) if self.cache else None
        if hit is not None:
            return hit
        if self.baseline_m > 0:
            left, right, z, _, truths = self.scene.render_stereo_depth(self.baseline_m, t_s, self.noise)
            out = (left, {"right": right, "truth": truths})
            if self.depth:
                out[1]["depth_m"] = z
        elif self.depth:
            img, depth_m, truths = self.scene.render_depth(t_s, self.noise)
            out = (img, {"depth_m": depth_m, "truth": truths})
        else:
            img, truths = self.scene.render(t_s, self.noise)
            out = (img, {"truth": truths})
        if self.cache:
            out[0].flags.writeable = False  # replayed frames are shared: nobody may draw on them
            for key in ("right", "depth_m"):
                if key in out[1]:
                    out[1][key].flags.writeable = False
            self._cached[index] = out
        return out

    @property
    def finite(self) -> bool:
        return not self.loop

    def _grab(self) -> Optional[tuple[np.ndarray, dict]]:
        self._pacer.wait()
        if self._stop.is_set():
            return None
        return self._frame_extras()

    def _close_device(self) -> None:
        self.scene = None
