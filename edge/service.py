"""Running as a systemd service: sd_notify, the watchdog, signals, reloads and the status line.

:func:`run_service` is what ``edge run`` does. It loads the config, builds the app (every bad
input raises an :class:`~edge.errors.EdgeError` before the loop starts, so the CLI exits 2),
wraps the camera in a :class:`~drivers.reconnect.ReconnectingSource` and runs the loop until
SIGTERM/SIGINT (or the end of a finite source: a video file, a folder played once), reloading
the config on SIGHUP.

systemd protocol (``Type=notify``; the messages go out through :class:`edge.sdnotify.Notifier`):

* ``READY=1`` once the first frame has been processed end to end (and again after a reload), or
  when the loop starts without its camera (``service.wait_for_camera``: it is waited for);
* ``WATCHDOG=1`` from the loop thread, at most every ``WATCHDOG_USEC/2``, and only while the
  loop makes progress: a frame was processed in the last ``service.stall_s`` seconds, or the
  camera is known to be down and being reopened (HEARTBEATs still flow). A hung inference (in
  the overlapped loop's detection thread, or in the one-thread loop itself) or a detector that
  fails on every frame stops them after at most ``stall_s``. systemd then kills and restarts the
  service;
* ``STATUS=`` with fps, target count and the camera/link state, every ``status_interval_s``
  (with the same summary logged at INFO);
* ``RELOADING=1`` while a SIGHUP reload runs, ``STOPPING=1`` on stop.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Union

from edge.errors import EdgeError
from edge.sdnotify import Notifier, watchdog_interval_s

log = logging.getLogger(__name__)

__all__ = ["Notifier", "Service", "run_service", "watchdog_interval_s"]


# ----- the service -------------------------------------------------------------------------------
ResultCallback = Callable[[object, object], None]  # (pipeline, FrameResult)


@dataclass
class _Ticker:
    """When things last happened on the loop thread (time.monotonic seconds)."""

    loop_start_s: float = 0.0
    last_frame_s: Optional[float] = None
    last_ping_s: Optional[float] = None
    last_status_s: float = 0.0
    stalled: bool = False
    camera_was_up: bool = True
    camera_up_s: Optional[float] = None  # when the camera last came up (opened late or reopened)


class Service:
    """The loop under systemd. Make one, then :meth:`run` it from the main thread.

    ``loader(path) -> Config`` and ``builder(config) -> App`` default to
    :func:`edge.config.load_config` and :func:`edge.app.build_app`; tests pass fakes. ``notifier``
    defaults to ``$NOTIFY_SOCKET``, ``watchdog_s`` to ``$WATCHDOG_USEC/2`` (None: no pings).
    """

    def __init__(
        self,
        config_path: Union[str, Path, None] = None,
        *,
        notifier: Optional[Notifier] = None,
        watchdog_s: Union[float, None, str] = "env",
        loader: Optional[Callable] = None,
        builder: Optional[Callable] = None,
        on_result: Optional[ResultCallback] = None,
        clock: Callable[[], float] = time.monotonic,
        record_dir: Union[str, Path, None] = None,
        preview: Optional[str] = None,
        wait_for_camera: Optional[bool] = None,
    ) -> None:
        """``record_dir``: record into that folder (``edge run --record``), whatever ``record.dir`` says.
        ``wait_for_camera``: False exits on a camera missing at start whatever
        ``service.wait_for_camera`` says (a run of a fixed number of frames)."""
        from edge.config import default_config_path

        self.config_path = Path(config_path) if config_path is not None else default_config_path()
        self.notifier = notifier if notifier is not None else Notifier.from_env()
        self._watchdog_env = watchdog_interval_s() if watchdog_s == "env" else watchdog_s
        self._loader = loader
        self._builder = builder
        self.on_result = on_result
        self._clock = clock
        self._preview_listen = preview  # `edge run --preview HOST:PORT`; None: the config's preview.listen
        self._wait_for_camera = wait_for_camera
        self.preview = None
        self._stop = threading.Event()
        self._reload = threading.Event()
        self._interrupt = threading.Event()  # set by either: makes Pipeline.run return
        self._t = _Ticker()
        self.config = None
        self.app = None
        self.pipeline = None
        self.ready = False
        self.reloads_ok = 0
        self.reloads_rejected = 0
        self.watchdog_pings = 0
        self.exit_reason = ""
        self.record_dir = record_dir
        self.recorder = None
        self.packets_sent: Optional[int] = None  # the link's count once run() returns (None: unknown)

    # ----- building ------------------------------------------------------------------------------
    def _load(self, path: Path):
        if self._loader is not None:
            return self._loader(path)
        from edge.config import load_config

        return load_config(path)

    def _build(self, config):
        if self._builder is not None:
            return self._builder(config)
        from edge.app import build_app

        return build_app(config, wait_for_camera=self._waits_for_camera(config))

    def _waits_for_camera(self, config) -> bool:
        return config.service.wait_for_camera and self._wait_for_camera is not False

    def _wrap_source(self, app) -> None:
        """Put the opened source inside a ReconnectingSource that rebuilds it from the config."""
        from drivers.reconnect import ReconnectingSource

        if isinstance(app.source, ReconnectingSource):
            return
        factory = getattr(app, "source_factory", None) or _config_source_factory(app)
        app.source = _reconnecting(factory, app.config.service, initial=app.source)
        why = getattr(app, "camera_wait", None)
        if why is not None:  # not there at start: waited for as a lost camera is
            log.warning("%s: the camera cannot be opened (%s); waiting for it, HEARTBEATs go out with the camera "
                        "bit cleared meanwhile (service.wait_for_camera: false exits instead)", app.config.source.url, why)
            app.source.name = app.config.source.url
            app.source.start_reconnecting(why)

    def start(self, configure_logging: Optional[Callable[[str], None]] = None, log_level: Optional[str] = None) -> None:
        """Load the config and build everything; raises EdgeError on bad input.
        ``configure_logging(level)`` runs once the config is read (``log_level`` overrides
        the config's ``log.level``)."""
        from edge.app import make_pipeline

        try:
            self.config = self._load(self.config_path)
        finally:
            if configure_logging is not None:
                configure_logging(log_level or (self.config.log.level if self.config is not None else "INFO"))
        from edge.recorder import check_record_folder

        if self.record_dir is not None:
            check_record_folder(Path(self.record_dir))
        elif self.config.record.dir is not None:  # a new folder per run under it
            check_record_folder(Path(self.config.record.dir), new=False)
        app = self._build(self.config)
        try:
            self._wrap_source(app)
            self.pipeline = make_pipeline(app, on_result=self._on_result)
            from edge.recorder import start_recorder

            self.recorder = start_recorder(self.config, app.camera, self.pipeline, self.record_dir)
            self._start_preview()
        except BaseException:
            _close_app(app)
            raise
        self.app = app

    def _start_preview(self) -> None:
        if self._preview_listen is None and self.config.preview.listen is None:
            return
        from edge.preview.server import start_preview

        self.preview = start_preview(self.config, self.pipeline, self._preview_listen)

    @property
    def watchdog_s(self) -> Optional[float]:
        if self.config is not None and not self.config.service.watchdog:
            return None
        return self._watchdog_env

    # ----- control (signal handlers and other threads) -------------------------------------
    def request_stop(self) -> None:
        self._stop.set()
        self._interrupt.set()

    def request_reload(self) -> None:
        self._reload.set()
        self._interrupt.set()

    def install_signal_handlers(self) -> Callable[[], None]:
        """SIGTERM/SIGINT stop, SIGHUP reloads; returns a function restoring the old handlers."""
        def on_stop(signum, _frame):
            log.info("signal %s: stopping", signal.Signals(signum).name)
            self.request_stop()

        def on_hup(_signum, _frame):
            log.info("signal SIGHUP: reloading %s", self.config_path)
            self.request_reload()

        old = {sig: signal.signal(sig, h) for sig, h in
               ((signal.SIGTERM, on_stop), (signal.SIGINT, on_stop), (signal.SIGHUP, on_hup))}

        def restore() -> None:
            for sig, h in old.items():
                signal.signal(sig, h)

        return restore

    # ----- the loop ------------------------------------------------------------------------------
    def run(self, max_frames: Optional[int] = None) -> int:
        """Run until stopped (or ``max_frames`` processed); returns the frames processed.
        A CalibrationError found on the first frame (image size vs calibration) is re-raised."""
        if self.app is None:
            self.start()
        processed = 0
        self._t = _Ticker(loop_start_s=self._clock(), last_status_s=self._clock())
        log.info("running %s -> %s (%s)%s", self.config.source.url, self.config.link.url, self.config.link.protocol,
                 f", watchdog every {self.watchdog_s:.2f} s" if self.watchdog_s else "")
        if getattr(self.app, "camera_wait", None) is not None and not self.ready:
            # up without its camera: ready (the link and HEARTBEATs work), the status says so
            self.ready = True
            self.notifier.ready(self.status_text())
        try:
            while not self._stop.is_set():
                left = None if max_frames is None else max_frames - processed
                if left is not None and left <= 0:
                    self.exit_reason = "frames"
                    break
                processed += self.pipeline.run(self._interrupt, max_frames=left, on_tick=self._tick)
                if self._stop.is_set():
                    self.exit_reason = "signal"
                    break
                if self._reload.is_set():
                    self._reload.clear()
                    self._interrupt.clear()
                    if self._stop.is_set() or self._reload.is_set():
                        self._interrupt.set()
                    self.reload()
                    continue
                self.exit_reason = "frames" if max_frames is not None else "source ended"
                break
        finally:
            self.notifier.stopping()
            self._log_summary(final=True)
            link = self.pipeline.link if self.pipeline is not None else None
            self.close()
            stats = getattr(link, "stats", None)  # read after the close, which drains the queue
            self.packets_sent = getattr(stats, "sent", None)
        return processed

    def close(self) -> None:
        """Release the camera and the link quickly (the link drains for at most 0.2 s)."""
        app, self.app = self.app, None
        preview, self.preview = self.preview, None
        if preview is not None:
            preview.close()
        if app is not None:
            _close_app(app)
        recorder, self.recorder = self.recorder, None
        if recorder is not None:
            recorder.close()

    def _on_result(self, result) -> None:
        self._t.last_frame_s = self._clock()
        if self._t.stalled:
            self._t.stalled = False
            log.info("loop processing frames again; watchdog pings resume")
        if not self.ready:
            self.ready = True
            self.notifier.ready(self.status_text())
            log.info("first frame processed end to end: ready")
        if self.on_result is not None:
            self.on_result(self.pipeline, result)

    def _since_progress_s(self, now_s: float) -> float:
        """Seconds since the last frame processed, or since the loop started or the camera came
        up (late, or reopened) where that was later."""
        t = self._t
        return now_s - max(v for v in (t.loop_start_s, t.last_frame_s, t.camera_up_s) if v is not None)

    def _stall_limit_s(self) -> float:
        """``stall_s``; for the first frame of a camera that came up, at least the time the camera
        source gives a new camera for it (``first_frame_s``: it declares the camera lost after that)."""
        t, limit = self._t, self.config.service.stall_s
        if t.camera_up_s is not None and (t.last_frame_s is None or t.last_frame_s < t.camera_up_s):
            limit = max(limit, float(getattr(self.pipeline.source, "first_frame_s", 0.0)))
        return limit

    def healthy(self, now_s: float) -> bool:
        """Progress: a frame processed within ``stall_s`` (counted from the loop's start, or from
        the camera coming up, before the first one), or a camera known to be down and being reopened."""
        if self._since_progress_s(now_s) <= self._stall_limit_s():
            return True
        source = self.pipeline.source
        return getattr(source, "is_up", True) is False

    def _tick(self, _now_ns: int) -> None:
        now = self._clock()
        up = self._camera_up()
        if up and not self._t.camera_was_up:
            self._t.camera_up_s = now
        self._t.camera_was_up = up
        wd = self.watchdog_s
        if wd is not None and (self._t.last_ping_s is None or now - self._t.last_ping_s >= wd):
            if self.healthy(now):
                self.notifier.watchdog()
                self.watchdog_pings += 1
                self._t.last_ping_s = now
            elif not self._t.stalled:
                self._t.stalled = True
                log.error("no frame processed for %.1f s while the camera is up: watchdog pings stop (systemd will restart)",
                          self._since_progress_s(now))
        if now - self._t.last_status_s >= self.config.service.status_interval_s:
            self._t.last_status_s = now
            self._log_summary()

    # ----- status ----------------------------------------------------------------------------
    def _camera_up(self) -> bool:
        return getattr(self.pipeline.source, "is_up", True) is not False

    def status_text(self) -> str:
        p = self.pipeline
        n_targets = len(p.last_result.targets) if p.last_result is not None else 0
        link = "up" if p.link.is_connected else "down"
        autopilot = getattr(p.link, "autopilot", None)  # a link that reads the far end (MAVLink)
        if autopilot is not None:
            link += f", autopilot {autopilot}"
        return (f"{p.fps():.1f} fps, {n_targets} targets, camera {self._camera_state()}, "
                f"link {link}, {p.stats.frames} frames")

    def _camera_state(self) -> str:
        """``up``, or ``down`` with the last error where the source knows it."""
        if self._camera_up():
            return "up"
        why = getattr(self.pipeline.source, "last_error", None)
        return f"down ({why})" if why else "down"

    def summary(self) -> str:
        p = self.pipeline
        lat = p.latency_ms()
        ls = getattr(p.link, "stats", None)
        link = "link " + ("up" if p.link.is_connected else "down")
        if ls is not None:
            link += f" (sent {ls.sent}, dropped {ls.dropped_full} full + {ls.dropped_stale} stale, reconnects {ls.reconnects})"
        if getattr(p.link, "autopilot", None) is not None:
            link += f", autopilot {p.link.autopilot}"
        rs = getattr(p.source, "reconnect_stats", None)
        ended = bool(getattr(p.source, "ended", False))
        up = self._camera_up()
        cam = "camera " + ("ended" if ended else "up" if up else "down")
        if rs is not None:
            why = getattr(p.source, "last_error", None)
            cam += f" (lost {rs.losses}, reopened {rs.reconnects}{'' if up or ended or not why else f'; {why}'})"
        faults = ", ".join(f"{k} {v}" for k, v in sorted(p.stats.faults.items())) or "none"
        return (f"{p.fps():.1f} fps, latency {'-' if lat != lat else f'{lat:.1f} ms'}, frames {p.stats.frames}, "
                f"camera drops {p.dropped_frames()}, {cam}, {link}, methods disagree {p.stats.methods_disagree}, faults: {faults}")

    def _log_summary(self, final: bool = False) -> None:
        if self.pipeline is None:
            return
        log.info("%s: %s", "stopped" if final else "status", self.summary())
        if not final:
            self.notifier.status(self.status_text())

    # ----- reload ----------------------------------------------------------------------------
    def reload(self) -> bool:
        """Re-read the config. A bad one is rejected (errors logged, the running app kept); a good
        one is checked without devices first, then the camera (and the link, if its settings
        changed) are reopened and swapped into the running pipeline."""
        self.notifier.reloading()
        try:
            ok = self._reload_now()
        except Exception as exc:  # noqa: BLE001 - a reload, of any file, never ends the service
            log.error("reload failed unexpectedly", exc_info=True)
            ok = self._reject(exc)
        finally:
            self.notifier.ready(self.status_text())
        if ok:
            self.reloads_ok += 1
        else:
            self.reloads_rejected += 1
        return ok

    def _reject(self, exc: BaseException) -> bool:
        # Any exception (a config error, a driver's OSError, a bug) rejects the reload alone.
        text = str(exc) if isinstance(exc, EdgeError) else f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, EdgeError):
            log.debug("reload failure", exc_info=exc)
        lines = text.splitlines()[:50]
        for line in lines:
            log.error("reload rejected: %s", line)
        log.error("reload rejected: keeping the running config")
        return False

    def _reload_now(self) -> bool:
        from edge.app import App, build_encoder, build_link, open_or_wait, prepare_stages

        try:
            new_cfg = self._load(self.config_path)
        except Exception as exc:  # noqa: BLE001 - see _reject
            return self._reject(exc)
        if new_cfg == self.config:
            log.info("reload: %s unchanged", self.config_path)
            return True
        if self._builder is not None:  # tests: a fake builder does it all
            try:
                new_app = self._builder(new_cfg)
            except Exception as exc:  # noqa: BLE001 - see _reject
                return self._reject(exc)
            self._swap(new_cfg, new_app)
            return True
        try:
            mount, camera, detector, rangers = prepare_stages(new_cfg)
        except Exception as exc:  # noqa: BLE001 - see _reject
            return self._reject(exc)
        old = self.app
        keep_link = new_cfg.link == self.config.link
        old_closed = []  # the old camera is closed once the new source is built, before it opens

        def close_old() -> None:
            old.source.close()
            old_closed.append(True)

        try:
            # why: the new camera is not there yet and is waited for (new_source None)
            new_source, camera, why = open_or_wait(new_cfg, camera, mount, rangers, self._waits_for_camera(new_cfg),
                                                   before_open=close_old)
        except Exception as exc:  # noqa: BLE001 - see _reject
            if old_closed:
                log.error("reload: the new source cannot be opened; reopening the old one")
                self._reopen_old_source(old)
            return self._reject(exc)
        if not old_closed:  # waited for without being built: the old camera goes now
            old.source.close()
        if keep_link:
            link = old.link
        else:
            _close_link(old.link)
            link = build_link(new_cfg)
        self._swap(new_cfg, App(new_cfg, camera, mount, detector, rangers, new_source, link,
                                build_encoder(new_cfg, camera, mount), why))
        return True

    def _reopen_old_source(self, old) -> None:
        from drivers.reconnect import ReconnectingSource

        rs = old.source
        factory = rs._factory if isinstance(rs, ReconnectingSource) else _config_source_factory(old)
        old.source = _reconnecting(factory, self.config.service)
        try:
            old.source.open()
        except Exception as exc:  # noqa: BLE001 - the reconnecting source retries whatever failed
            log.error("the old source cannot be reopened either (%s); it will be retried", exc)
            old.source.start_reconnecting(str(exc))
        self.pipeline.source = old.source

    def _swap(self, new_cfg, new_app) -> None:
        from edge.app import build_tracker

        old = self.app
        self._wrap_source(new_app)
        self.pipeline.replace_stages(
            new_app.source, new_app.detector, new_app.rangers, new_app.mount, new_app.encoder, new_app.link,
            heartbeat_hz=new_cfg.link.heartbeat_hz, calibrated=new_app.rangers.calibrated,
            prepare=getattr(new_app.rangers, "prepare", None),
            max_fps=new_cfg.pipeline.max_fps, tracker=build_tracker(new_cfg),
            overlap=new_cfg.pipeline.overlap,
        )
        if old is not None and old is not new_app:
            if old.link is not new_app.link:
                _close_link(old.link)
            if old.source is not new_app.source:
                old.source.close()
        self.app, self.config = new_app, new_cfg
        self._t.last_frame_s = None
        self._t.loop_start_s = self._clock()
        log.info("reload: now running %s -> %s (%s)", new_cfg.source.url, new_cfg.link.url, new_cfg.link.protocol)


def _reconnecting(factory: Callable[[], object], svc, initial=None):
    """The service's camera: ``factory``'s source, reopened as the ``service`` section ``svc`` says."""
    from drivers.reconnect import ReconnectingSource

    return ReconnectingSource(factory, initial=initial, stall_s=svc.camera_stall_s, close_timeout_s=0.5,
                              backoff_min_s=min(0.2, svc.reconnect_max_s), backoff_max_s=svc.reconnect_max_s)


def _config_source_factory(app) -> Callable[[], object]:
    from edge.app import build_source

    cfg, camera, mount = app.config, app.camera, app.mount
    return lambda: build_source(cfg, camera, mount)


def _close_link(link) -> None:
    try:
        link.close(drain_s=0.2)
    except TypeError:  # a link without drain_s
        link.close()
    except Exception:  # noqa: BLE001 - closing must never mask the real error
        log.debug("link close failed", exc_info=True)


def _close_app(app) -> None:
    """Source and link close side by side, so a stuck camera and a stuck port together still
    stop within a second."""
    def close_source() -> None:
        try:
            if app.source is not None:
                app.source.close()
        except Exception:  # noqa: BLE001 - closing must never mask the real error
            log.debug("source close failed", exc_info=True)

    t = threading.Thread(target=close_source, name="edge-close-source", daemon=True)
    t.start()
    if app.link is not None:
        _close_link(app.link)
    t.join(0.6)


# ----- entry point -------------------------------------------------------------------------------
def run_service(
    config_path: Union[str, Path, None] = None,
    *,
    notifier: Optional[Notifier] = None,
    max_frames: Optional[int] = None,
    on_result: Optional[ResultCallback] = None,
    configure_logging: Optional[Callable[[str], None]] = None,
    log_level: Optional[str] = None,
    install_signals: bool = True,
    builder: Optional[Callable] = None,
    record_dir: Union[str, Path, None] = None,
    preview: Optional[str] = None,
    reload_requested: Optional[threading.Event] = None,
) -> int:
    """``edge run``: build, run until SIGTERM/SIGINT (or ``max_frames``), return 0; 1 when a run
    bounded by ``max_frames`` sent nothing over the link (it never came up).
    ``reload_requested``: set by a SIGHUP that came while the process started, before the
    service's own handlers (the CLI holds SIGHUP from its first step, whose default action
    would end the process): the config is reloaded once the loop runs.

    Bad input (config, model, calibration, camera, link URL) raises EdgeError before the loop
    starts, and a calibration that does not fit the first frame raises it after; the CLI prints
    it and exits with its code (2). ``configure_logging(level)`` is called once the config is
    read (the config's ``log.level`` unless ``log_level`` overrides it). ``builder(config) -> App``
    replaces :func:`edge.app.build_app` (tests, benchmarks); ``preview`` (``HOST:PORT``) serves
    the live preview there whatever ``preview.listen`` says.
    """
    from edge.loop import overlap_switch_interval

    service = Service(config_path, notifier=notifier, on_result=on_result, builder=builder, record_dir=record_dir,
                      preview=preview, wait_for_camera=False if max_frames is not None else None)
    service.start(configure_logging, log_level)
    restore = service.install_signal_handlers() if install_signals else None
    if reload_requested is not None and reload_requested.is_set():
        log.info("signal SIGHUP while starting: reloading %s", service.config_path)
        service.request_reload()
    try:
        # The overlapped loop's inference thread must get the GIL back soon after session.run:
        # the process runs its loop with a short switch interval (it is process-wide, so it is
        # set here, where `edge run` starts the loop, with the mode the config starts in).
        with overlap_switch_interval(service.config.pipeline.overlap):
            processed = service.run(max_frames=max_frames)
    finally:
        if restore is not None:
            restore()
        service.notifier.close()
    if max_frames is not None and service.packets_sent == 0:
        log.error("the link %s never came up: %d frames processed, no packet sent; exiting with 1",
                  service.config.link.url, processed)
        return 1
    return 0
