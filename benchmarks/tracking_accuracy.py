"""Range accuracy along simulated sequences with truth: raw per-frame ranges, the tracker's
output, a 4-frame moving average, sigma coverage and track id switches, per class and method.

    python benchmarks/tracking_accuracy.py [--scenes agv,harvester] [--seeds 0,1,2] [--frames 150]
        [--jitter-px 1.0] [--cut-p 0.02] [--drop-p 0.05] [--max-range-m 12] [--detector oracle|bundled]
        [--spreads robot|default] [--json FILE]

Each scene is a :class:`sim.sequences.Sequence` (``agv``: a warehouse aisle at 0.5-1.5 m/s,
``harvester``: a tomato row at 0.2-0.4 m/s; both with chassis vibration and floor slope). The
oracle detector turns each frame's truth into detections: every labelled object
(``TruthObject.is_labelled``) with its seen box (cut back by occlusion and the image border),
each edge moved by Gaussian noise of ``--jitter-px``; an object is missed with probability
``--drop-p``; with probability ``--cut-p`` per frame an object starts a half-occlusion of 3-10
frames in which one side of its box (chosen at random) is cut back by 30-60 % and its confidence
drops to 0.4. Objects farther than ``--max-range-m`` are neither detected by the oracle nor
scored (a detector's reach: a crate 12 m away is 23 x 12 px at 640x480). ``--detector bundled``
runs the bundled model on the rendered images instead (detections matched to truth by
IoU >= 0.5; the rest are not scored). The configs' camera attitude spreads (each class's
``pitch_sigma_deg`` and ``roll_sigma_deg``, the tracker's ``bearing_sigma_deg``) are the simulated
robot's (its vibration and floor slope, ``attitude_spread_deg``), as a user sets them to what their
robot measures; ``--spreads default`` keeps the config's 1-degree defaults instead, whose sigmas
then cover more than their share on this robot.

The rangers are built from a config the way ``edge run`` builds them (``edge.config`` validates
it, ``edge.app.RangerCache`` builds the per-class rangers, ``edge.pipeline.Pipeline`` ranges the
boxes); one config per method: ``known_size``, ``ground_plane`` and ``fused`` (both), for the
classes where the method applies (ground_plane needs objects on the floor: crates only; labels
and tomatoes hang or sit higher). Each method's targets go through its own tracker
(``edge.app.build_tracker``, the Tracker protocol); ``filtered`` is what the tracker returns,
every target it sends with a range (coasted ones, flagged ``FLAG_PREDICTED``, included).

Figures (errors in metres, range minus the truth object's range): RMS and median |error| of
the raw ranges (``raw_rel``: median |error| / range), of the tracker's ranges and of ``ma4``
(the smoothing of "A Real-Time Object Distance Measurement Using a Monocular Camera": the mean
of the last four raw ranges of the same truth object, from its
fourth measurement on); ``filt4_rms``: the tracker's RMS on the same detections as ``ma4``
(the frames where the object has four raw ranges, coasted predictions and the first frames of a
track left out, as ma4 leaves them out); ``pers_rms``: the persistent part of the raw error, the
RMS over the raw ranges of each truth object's mean raw error: what would remain if each
object's ranges were averaged over all its frames. The error sources that stay with an object
from frame to frame (its own size against the class's, a yaw its box cannot show, the floor's
slope under it) make it; a filter of one object's ranges does not remove them, so
``pers_rms / raw_rms`` is about the lowest filtered-to-raw ratio any such filter reaches;
``cmean_rms``: the RMS of the running mean of each truth object's raw errors (at each of its
frames, the mean of its raw errors so far): what a filter that knew the object stands still and
averaged its own ranges, equally weighted, would send, the first frames of a track included;
``1s``/``2s``: share of raw and of filtered errors within 1 and 2 sigma of the sigma sent with
them; ``sw_100``: track id changes per truth object per 100 frames in
which it was tracked; ``ok``: share of detections ranged; ``n``: raw ranges. Each figure is the
median over the seeds.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.app import RangerCache, build_detector, build_tracker, camera_from_config  # noqa: E402
from edge.config import parse_config  # noqa: E402
from edge.metrics import box_iou_xyxy, greedy_match  # noqa: E402
from edge.pipeline import Pipeline  # noqa: E402
from edge.ranging.registry import METHODS  # noqa: E402
from edge.types import FLAG_PREDICTED, Detections, Frame, Target, TruthObject  # noqa: E402
from sim.sequences import CRATE_SIZE_M, CRATE_SIZE_SPREAD_REL, LABEL_CODE_SIZE_M, MOTIONS, Sequence  # noqa: E402
from sim.truth import CLASS_IDS  # noqa: E402

NAMES = tuple(sorted(CLASS_IDS, key=CLASS_IDS.get))  # the class ids of the simulator and the bundled model
# the simulated tomatoes' diameters are uniform in 6-9 cm: mean 7.5 cm, spread 0.03 / sqrt(12)
TOMATO_D_M, TOMATO_SPREAD_REL = 0.075, 0.03 / math.sqrt(12) / 0.075
_CRATE = dict(shape="cuboid", width_m=CRATE_SIZE_M[0], height_m=CRATE_SIZE_M[1], depth_m=CRATE_SIZE_M[2])
# every simulated label's code region has the one size: no spread of the class's size
_LABEL = dict(shape="plate", width_m=LABEL_CODE_SIZE_M[0], height_m=LABEL_CODE_SIZE_M[1], size_sigma_rel=0.0)

#: scene -> class -> method column -> ranging entry (a config's ranging.<class>)
ENTRIES: dict[str, dict[str, dict[str, dict]]] = {
    "agv": {
        "box": {
            "known_size": dict(method="known_size", size_sigma_rel=CRATE_SIZE_SPREAD_REL, **_CRATE),
            "ground_plane": dict(method="ground_plane", **_CRATE),
            "fused": dict(method=["known_size", "ground_plane"], size_sigma_rel=CRATE_SIZE_SPREAD_REL, **_CRATE),
        },
        "label": {"known_size": dict(method="known_size", **_LABEL)},
    },
    "harvester": {
        "tomato": {"known_size": dict(method="known_size", shape="sphere", width_m=TOMATO_D_M,
                                      size_sigma_rel=TOMATO_SPREAD_REL)},
    },
}
if "pnp" in METHODS:  # the label method, where this tree has it
    ENTRIES["agv"]["label"]["pnp"] = dict(method="pnp", **_LABEL)
    ENTRIES["agv"]["label"]["fused"] = dict(method=["known_size", "pnp"], **_LABEL)


def method_columns(scene: str) -> list[str]:
    seen: dict[str, None] = {}
    for per_method in ENTRIES[scene].values():
        seen.update(dict.fromkeys(per_method))
    return list(seen)


def attitude_spread_deg(scene: str) -> tuple[float, float]:
    """The simulated robot's camera pitch and roll 1-sigma (deg) against the floor it drives on:
    its vibration plus the floor's slope (the cross slope is half the slope, ``sim.sequences``)."""
    m = MOTIONS[scene]
    return math.hypot(m.vibration_deg, m.slope_deg), math.hypot(m.vibration_deg, m.slope_deg / 2)


def build_config(scene: str, method: str, spreads: str = "robot"):
    """The validated config that ranges ``scene``'s classes with ``method`` (where it applies).
    ``spreads="robot"`` sets the camera's attitude spreads (``pitch_sigma_deg``,
    ``roll_sigma_deg`` of every class and the tracker's ``bearing_sigma_deg``) to the simulated
    robot's, as a user sets them to their robot's; ``"default"`` keeps the config's defaults
    (1 deg each, for a robot whose shake was never measured)."""
    data = yaml.safe_load((ROOT / "config" / "default.yaml").read_text())
    mount = MOTIONS[scene].mount
    data["source"]["url"] = f"sim://{MOTIONS[scene].scene}"
    data["camera"]["intrinsics"] = str(ROOT / "config" / "sim_camera.yaml")
    data["camera"]["mount"] = dict(x_m=mount.x_m, y_m=mount.y_m, z_m=mount.z_m, roll_deg=mount.roll_deg,
                                   pitch_deg=mount.pitch_deg, yaw_deg=mount.yaw_deg)
    data["ranging"] = {cls: dict(per[method]) for cls, per in ENTRIES[scene].items() if method in per}
    if spreads == "robot":
        pitch_deg, roll_deg = attitude_spread_deg(scene)
        for entry in data["ranging"].values():
            entry.update(pitch_sigma_deg=round(pitch_deg, 3), roll_sigma_deg=round(roll_deg, 3))
        data["pipeline"]["tracking"]["bearing_sigma_deg"] = round(max(pitch_deg, roll_deg), 3)
    data["pipeline"]["overlap"] = False
    data["pipeline"]["tracking"]["enabled"] = True
    return parse_config(data, source=f"<tracking_accuracy {scene} {method}>", base_dir=ROOT / "config")


class OracleDetector:
    """Detections from the truth (see the module docstring); ``detect`` returns them with the
    truth object id of each."""

    def __init__(self, seed: int, jitter_px: float, cut_p: float, drop_p: float, classes,
                 max_range_m: float = math.inf) -> None:
        self.rng = np.random.default_rng([seed, 23, 7])
        self.jitter_px, self.cut_p, self.drop_p, self.max_range_m = jitter_px, cut_p, drop_p, max_range_m
        self.classes = set(classes)
        self._cuts: dict[int, list] = {}  # object id -> [frames left, side 0..3, fraction cut]

    def detect(self, truths: tuple[TruthObject, ...], size_wh: tuple[int, int]) -> tuple[Detections, list[int]]:
        rng = self.rng
        boxes, conf, cls, oids = [], [], [], []
        w, h = size_wh
        for t in truths:
            if t.class_name not in self.classes or not t.is_labelled() \
                    or np.linalg.norm(t.centre_cam_m) > self.max_range_m:
                continue
            cut = self._cuts.get(t.object_id)
            if cut is None and rng.random() < self.cut_p:
                cut = [int(rng.integers(3, 11)), int(rng.integers(0, 4)), rng.uniform(0.3, 0.6)]
                self._cuts[t.object_id] = cut
            if rng.random() < self.drop_p:
                self._tick(t.object_id)
                continue
            x1, y1, x2, y2 = t.label_box_xyxy
            if cut is not None:
                side, f = cut[1], cut[2]
                if side == 0:
                    x1 += f * (x2 - x1)
                elif side == 1:
                    x2 -= f * (x2 - x1)
                elif side == 2:
                    y1 += f * (y2 - y1)
                else:
                    y2 -= f * (y2 - y1)
            b = np.array([x1, y1, x2, y2]) + rng.normal(0.0, self.jitter_px, 4)
            b = np.clip(b, -0.5, [w - 0.5, h - 0.5, w - 0.5, h - 0.5])
            if b[2] - b[0] < 2 or b[3] - b[1] < 2:
                self._tick(t.object_id)
                continue
            boxes.append(b)
            conf.append(0.4 if cut is not None else float(np.clip(rng.normal(0.85, 0.05), 0.5, 0.99)))
            cls.append(CLASS_IDS[t.class_name])
            oids.append(int(t.object_id))
            self._tick(t.object_id)
        dets = Detections(np.array(boxes, np.float32).reshape(-1, 4), np.array(conf, np.float32),
                          np.array(cls, np.int32), NAMES)
        return dets, oids

    def _tick(self, oid: int) -> None:
        cut = self._cuts.get(oid)
        if cut is not None:
            cut[0] -= 1
            if cut[0] <= 0:
                del self._cuts[oid]


def match_detections(dets: Detections, truths: tuple[TruthObject, ...]) -> list[Optional[int]]:
    """Truth object ids of a real detector's boxes: same class, IoU >= 0.5 with the labelled
    truth's seen box, greedily; None for a box that matches nothing."""
    out: list[Optional[int]] = [None] * len(dets)
    labelled = [t for t in truths if t.is_labelled() and t.class_name in NAMES]
    for cid in np.unique(dets.class_id):
        idx = np.flatnonzero(dets.class_id == cid)
        tr = [t for t in labelled if CLASS_IDS[t.class_name] == int(cid)]
        if not tr:
            continue
        iou = box_iou_xyxy(dets.xyxy[idx].astype(np.float64), np.array([t.label_box_xyxy for t in tr], np.float64))
        for r, c in greedy_match(iou, 0.5):
            out[int(idx[r])] = int(tr[c].object_id)
    return out


@dataclass
class Tally:
    """What one (class, method) collected on one sequence."""

    raw: list = field(default_factory=list)  # (error m, sigma or None)
    rel: list = field(default_factory=list)  # |error| / range
    filtered: list = field(default_factory=list)
    ma4: list = field(default_factory=list)
    filtered4: list = field(default_factory=list)  # the tracker's error where ma4 has one (same object, frame)
    by_object: dict = field(default_factory=lambda: defaultdict(list))  # truth object id -> its raw errors
    detections: int = 0
    ranged: int = 0
    switches: int = 0
    tracked_frames: int = 0


def _box_key(box) -> tuple:
    return tuple(float(v) for v in box)


class MethodRun:
    """One method's rangers and tracker over one sequence."""

    def __init__(self, scene: str, method: str, spreads: str = "robot") -> None:
        self.config = build_config(scene, method, spreads)
        self.camera = camera_from_config(self.config)
        mount = MOTIONS[scene].mount
        self.classes = set(self.config.ranging)
        self.pipe = Pipeline(None, None, RangerCache(self.config, self.camera, mount), mount, None, None)
        self.tracker = build_tracker(self.config)
        self.tallies: dict[str, Tally] = defaultdict(Tally)
        self._recent: dict[int, deque] = defaultdict(lambda: deque(maxlen=4))
        self._last_track: dict[int, int] = {}
        self._owner: dict[int, int] = {}  # track id -> truth object id it was last given to

    def step(self, frame: Frame, dets: Detections, oids: list[Optional[int]], truth_range: dict[int, float]) -> None:
        keep = [i for i in range(len(dets)) if dets.class_name(i) in self.classes]
        dets = dets[np.array(keep, dtype=np.int64)] if keep else Detections.empty(dets.names)
        oids = [oids[i] for i in keep]
        by_box = {_box_key(b): o for b, o in zip(np.asarray(dets.xyxy, np.float64).tolist(), oids)}
        targets = self.pipe.range_detections(dets, frame)
        with_ma4 = set()
        for t in targets:
            oid = by_box.get(_box_key(t.box_xyxy))
            if oid is None or oid not in truth_range:
                continue
            tally = self.tallies[t.class_name]
            tally.detections += 1
            if t.range_m is None:
                continue
            tally.ranged += 1
            err = t.range_m - truth_range[oid]
            tally.raw.append((err, t.sigma_m))
            tally.by_object[oid].append(err)
            tally.rel.append(abs(err) / truth_range[oid])
            recent = self._recent[oid]
            recent.append(t.range_m)
            if len(recent) == 4:
                tally.ma4.append((float(np.mean(recent)) - truth_range[oid], None))
                with_ma4.add(oid)
        out = self.tracker.update(targets, frame.t_mono_ns) if self.tracker is not None else targets
        for t in out:
            oid = self._truth_of(t, by_box, targets)
            if oid is None or oid not in truth_range:
                continue
            tally = self.tallies[t.class_name]
            if t.track_id:
                self._owner[t.track_id] = oid
                last = self._last_track.get(oid)
                if last is not None and last != t.track_id:
                    tally.switches += 1
                self._last_track[oid] = t.track_id
                tally.tracked_frames += 1
            if t.range_m is not None:
                tally.filtered.append((t.range_m - truth_range[oid], t.sigma_m))
                if oid in with_ma4 and not t.flags & FLAG_PREDICTED:
                    tally.filtered4.append((t.range_m - truth_range[oid], t.sigma_m))

    def _truth_of(self, t: Target, by_box: dict, targets: list[Target]) -> Optional[int]:
        """The truth object of a tracker output: a coasted target's track's, else its box's
        (the measured box, or the input box it overlaps most when the tracker changed it)."""
        if t.flags & FLAG_PREDICTED:
            return self._owner.get(t.track_id)
        oid = by_box.get(_box_key(t.box_xyxy))
        if oid is not None or not targets:
            return oid
        same = [s for s in targets if s.class_id == t.class_id]
        if not same:
            return None
        iou = box_iou_xyxy(np.array([t.box_xyxy], np.float64), np.array([s.box_xyxy for s in same], np.float64))[0]
        k = int(np.argmax(iou))
        return by_box.get(_box_key(same[k].box_xyxy)) if iou[k] >= 0.3 else None


def _rms(errs: list) -> Optional[float]:
    return float(np.sqrt(np.mean(np.square([e for e, _ in errs])))) if errs else None


def _med(errs: list) -> Optional[float]:
    return float(np.median(np.abs([e for e, _ in errs]))) if errs else None


def _cover(errs: list, k: float) -> Optional[float]:
    with_sigma = [(e, s) for e, s in errs if s is not None and s > 0]
    return float(np.mean([abs(e) <= k * s for e, s in with_sigma])) if with_sigma else None


def _persistent_rms(by_object: dict) -> Optional[float]:
    """RMS over all raw ranges of each one's object's mean raw error."""
    errs = [e for e in by_object.values() if e]
    if not errs:
        return None
    return float(np.sqrt(sum(len(e) * np.mean(e) ** 2 for e in errs) / sum(len(e) for e in errs)))


def _running_mean_rms(by_object: dict) -> Optional[float]:
    """RMS over all raw ranges of the mean of the object's raw errors up to and including that
    one: what averaging each object's own ranges so far, with equal weights, would have sent."""
    errs = [np.cumsum(e) / np.arange(1, len(e) + 1) for e in by_object.values() if e]
    return float(np.sqrt(np.mean(np.square(np.concatenate(errs))))) if errs else None


def figures(t: Tally) -> dict[str, Optional[float]]:
    return {
        "n": float(len(t.raw)),
        "raw_rms": _rms(t.raw), "raw_med": _med(t.raw), "raw_rel": float(np.median(t.rel)) if t.rel else None,
        "pers_rms": _persistent_rms(t.by_object), "cmean_rms": _running_mean_rms(t.by_object),
        "filt_rms": _rms(t.filtered), "filt_med": _med(t.filtered),
        "ma4_rms": _rms(t.ma4), "ma4_med": _med(t.ma4), "filt4_rms": _rms(t.filtered4),
        "raw_1s": _cover(t.raw, 1), "raw_2s": _cover(t.raw, 2),
        "filt_1s": _cover(t.filtered, 1), "filt_2s": _cover(t.filtered, 2),
        "sw_100": 100.0 * t.switches / t.tracked_frames if t.tracked_frames else None,
        "ok": t.ranged / t.detections if t.detections else None,
    }


def run_sequence(scene: str, seed: int, frames: int, args, camera_detector=None) -> dict:
    """Figures by (class, method) of one sequence."""
    runs = {m: MethodRun(scene, m, args.spreads) for m in method_columns(scene)}
    camera = next(iter(runs.values())).camera
    seq = Sequence(scene, seed, frames, camera)
    oracle = OracleDetector(seed, args.jitter_px, args.cut_p, args.drop_p, NAMES, args.max_range_m)
    w, h = camera.image_size_wh
    blank = np.zeros((h, w, 3), np.uint8)
    for sf in seq.frames(image=camera_detector is not None):
        truth_range = {t.object_id: float(np.linalg.norm(t.centre_cam_m)) for t in sf.truths}
        truth_range = {k: r for k, r in truth_range.items() if r <= args.max_range_m}
        if camera_detector is None:
            dets, oids = oracle.detect(sf.truths, (w, h))
            image = blank
        else:
            image = sf.image
            dets = camera_detector.detect(image)
            oids = match_detections(dets, sf.truths)
        frame = Frame(image, int(round(sf.t_s * 1e9)), sf.index, truth=sf.truths, source=f"seq://{scene}/{seed}")
        for run in runs.values():
            run.step(frame, dets, oids, truth_range)
    return {(cls, m): figures(tally) for m, run in runs.items() for cls, tally in run.tallies.items()}


COLUMNS = (("n", "{:6.0f}"), ("raw_rms", "{:8.3f}"), ("raw_med", "{:8.3f}"), ("raw_rel", "{:7.1%}"),
           ("pers_rms", "{:8.3f}"), ("cmean_rms", "{:9.3f}"), ("filt_rms", "{:8.3f}"),
           ("filt_med", "{:8.3f}"), ("ma4_rms", "{:8.3f}"), ("ma4_med", "{:8.3f}"), ("filt4_rms", "{:9.3f}"), ("raw_1s", "{:6.0%}"),
           ("raw_2s", "{:6.0%}"), ("filt_1s", "{:7.0%}"), ("filt_2s", "{:7.0%}"), ("sw_100", "{:7.2f}"),
           ("ok", "{:5.0%}"))


def median_over_seeds(per_seed: list[dict]) -> dict:
    keys = sorted({k for d in per_seed for k in d})
    out = {}
    for k in keys:
        out[k] = {}
        for col, _ in COLUMNS:
            vals = [d[k][col] for d in per_seed if k in d and d[k][col] is not None]
            out[k][col] = float(np.median(vals)) if vals else None
    return out


def format_table(scene: str, table: dict) -> str:
    head = f"{'class':7s} {'method':13s}" + "".join(f" {c:>{len(f.format(0.0))}s}" for c, f in COLUMNS)
    lines = [f"== {scene}", head]
    for (cls, method), figs in table.items():
        cells = "".join(" " + (f.format(figs[c]) if figs[c] is not None else f"{'-':>{len(f.format(0.0))}s}")
                        for c, f in COLUMNS)
        lines.append(f"{cls:7s} {method:13s}{cells}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="agv,harvester")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--jitter-px", type=float, default=1.0)
    ap.add_argument("--cut-p", type=float, default=0.02)
    ap.add_argument("--drop-p", type=float, default=0.05)
    ap.add_argument("--max-range-m", type=float, default=12.0)
    ap.add_argument("--detector", choices=("oracle", "bundled"), default="oracle")
    ap.add_argument("--spreads", choices=("robot", "default"), default="robot",
                    help="camera attitude spreads in the configs: the simulated robot's, or the config defaults")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures (per seed and medians) here")
    args = ap.parse_args(argv)
    scenes = [s for s in args.scenes.split(",") if s]
    for s in scenes:
        if s not in ENTRIES:
            ap.error(f"--scenes: unknown scene {s!r}; choose from {sorted(ENTRIES)}")
    seeds = [int(s) for s in args.seeds.split(",") if s]
    t0 = time.perf_counter()
    print(f"tracking_accuracy: seeds {seeds} x {args.frames} frames, detector {args.detector}, jitter "
          f"{args.jitter_px} px, cut p {args.cut_p}, drop p {args.drop_p}, objects within {args.max_range_m} m; "
          "errors in m, medians over seeds")
    for scene in scenes:
        p, r = attitude_spread_deg(scene)
        print(f"{scene}: camera pitch / roll spread {p:.2f} / {r:.2f} deg; configs use "
              + ("these (--spreads robot)" if args.spreads == "robot" else "the defaults (--spreads default)"))
    dump = {}
    for scene in scenes:
        detector = build_detector(build_config(scene, method_columns(scene)[0])) if args.detector == "bundled" else None
        per_seed = [run_sequence(scene, seed, args.frames, args, detector) for seed in seeds]
        table = median_over_seeds(per_seed)
        print(format_table(scene, table))
        dump[scene] = {"median": {f"{c}/{m}": v for (c, m), v in table.items()},
                       "per_seed": [{f"{c}/{m}": v for (c, m), v in d.items()} for d in per_seed]}
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args.json is not None:
        args.json.write_text(json.dumps(dump, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
