"""What the service tests build a Service from: a real YAML config file, the stages as fakes
(:class:`Stages`, a builder), a notifier that records its sd_notify messages, and a thread that
runs the service. The fakes themselves are tests/fakes.py."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from edge.app import App, BinaryEncoder, RangerCache, mount_from_config
from edge.service import Notifier, Service
from tests.fakes import RecordingLink, Rig, ScriptedDetector, dets

CAMERA_OK, DETECTOR_OK, LINK_OK = 1, 2, 4

CONFIG = """\
source: {{url: "sim://warehouse"}}
ranging: {{}}
link: {{url: "loop://", heartbeat_hz: {hz}}}
service: {{status_interval_s: 0.2, stall_s: {stall}, camera_stall_s: 0.3, reconnect_max_s: 0.1}}
pipeline: {{overlap: {overlap}}}
"""


def write_config(path: Path, hz: float = 20.0, stall: float = 0.4, overlap: bool = True) -> Path:
    path.write_text(CONFIG.format(hz=hz, stall=stall, overlap=str(overlap).lower()))
    return path


class Stages:
    """A builder for Service: the same camera rig, detector (one 'box' per frame) and recording
    link whatever the config says; ``fail_with`` makes the next builds raise it."""

    def __init__(self, fps: float = 100.0) -> None:
        self.events: list = []
        self.rig = Rig(fps)
        self.detector = ScriptedDetector(then=dets([[10, 10, 30, 30]], [2]))
        self.link = RecordingLink(self.events)
        self.configs: list = []
        self.fail_with: Exception | None = None

    def __call__(self, config) -> App:
        if self.fail_with is not None:
            raise self.fail_with
        self.configs.append(config)
        mount = mount_from_config(config)
        source = self.rig.factory()
        source.open()
        app = App(config, None, mount, self.detector, RangerCache(config, None, mount), source, self.link, BinaryEncoder())
        app.source_factory = self.rig.factory
        return app


class RecordingNotifier(Notifier):
    """A Notifier whose messages land in a list shared with the link (for ordering)."""

    def __init__(self, events: list) -> None:
        super().__init__("@unused")
        self.events = events
        self.messages: list[tuple[float, str]] = []

    def send(self, message: str) -> bool:
        self.messages.append((time.monotonic(), message))
        self.events.append(("notify", message))
        return True

    def count(self, key: str, since_s: float = 0.0) -> int:
        return sum(1 for t, m in list(self.messages) if t >= since_s and key in m.splitlines())


class ServiceThread:
    """Runs Service.run in a thread (no signals there); ``stop()`` returns the seconds it took."""

    def __init__(self, service: Service, max_frames=None) -> None:
        self.service = service
        self.error: BaseException | None = None
        self.result = None
        self.thread = threading.Thread(target=self._run, args=(max_frames,), daemon=True)

    def _run(self, max_frames) -> None:
        try:
            self.result = self.service.run(max_frames=max_frames)
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            self.error = exc

    def __enter__(self) -> "ServiceThread":
        self.service.start()
        self.thread.start()
        return self

    def stop(self) -> float:
        t0 = time.monotonic()
        self.service.request_stop()
        self.thread.join(5.0)
        return time.monotonic() - t0

    def __exit__(self, *exc) -> None:
        self.stop()
        if self.error is not None and exc[0] is None:
            raise self.error
