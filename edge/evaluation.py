"""Detection evaluation for ``edge eval``: data sets, running a detector over them, the report.

- **Data sets** (:func:`iter_eval_data`): a VOC folder, a YOLO folder (with ignore boxes and a
  ``sources.json`` where it has them) or simulator scenes ``sim://KIND?seeds=A-B``. In a scene an
  object is ground truth when enough of it is seen (:func:`truth_to_gt`); a barely visible one is
  an *ignore* box, so detecting it is neither a hit nor a false positive.
- **Metrics**: matching and AP are :mod:`edge.metrics` (COCO's 101-point AP, or VOC's
  all-point AP); the report, with precision and recall at the configured confidence, per source
  and on images without a class, is :mod:`edge.eval_report`.
- **Running** (:func:`run_eval`, :func:`eval_and_print`) takes a built detector; the command
  line that builds one from a configuration is :mod:`edge.cli_eval`.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import Iterator, NamedTuple, Optional, Sequence, TextIO, Union

import numpy as np

from edge.camera_model import CameraModel
from edge.errors import ConfigError, EdgeError
from edge.eval_report import DetectionEvaluator, EvalReport, MissingPackageError, fmt_metric, plot_pr
from edge.interfaces import Detector
from edge.lazy import cv2 as _cv2
from edge.progress import track
from edge.results import strict_json
from edge.types import Detections, edges_to_centres, truth_to_gt
from edge.urls import parse_url

log = logging.getLogger(__name__)

# Run the detector this low for AP (full PR curve); the configured threshold is applied after.
AP_DETECT_CONF: float = 0.001
DEFAULT_SIM_SEEDS: tuple[int, ...] = tuple(range(1_000_000, 1_000_200))
# Camera for sim:// sets when none is given: 640x480, 70 degrees horizontal, no distortion.
DEFAULT_SIM_SIZE_WH: tuple[int, int] = (640, 480)
DEFAULT_SIM_HFOV_DEG: float = 70.0


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------

class EvalSample(NamedTuple):
    """One evaluation image: BGR uint8 image, ground truth (N, 4) float32 xyxy and (N,) int64
    class ids, boxes to ignore (barely visible simulated objects) and where it came from."""

    image_bgr: np.ndarray
    gt_xyxy: np.ndarray
    gt_cls: np.ndarray
    ignore_xyxy: np.ndarray
    ignore_cls: np.ndarray
    source: str
    # class ids the annotation covers (None: all) and the sources.json prefix ("" without one)
    annotated: Optional[frozenset] = None
    group: str = ""


def parse_seeds(text: str, where: str = "seeds") -> tuple[int, ...]:
    """``"5"``, ``"1,4,9"``, ``"1000000-1000199"`` (inclusive) or a mix, e.g. ``"1-3,7"``."""
    seeds: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        lo_s, dash, hi_s = part.partition("-")
        try:
            lo = int(lo_s)
            hi = int(hi_s) if dash else lo
        except ValueError:
            raise ConfigError(f"{where}: {part!r} is not a seed, a list 'a,b' or a range 'a-b'") from None
        if lo < 0 or hi < lo:
            raise ConfigError(f"{where}: {part!r} is not a range of non-negative seeds (a-b, a <= b)")
        seeds.extend(range(lo, hi + 1))
    if not seeds:
        raise ConfigError(f"{where}: no seeds in {text!r}")
    return tuple(seeds)


def _iter_sim(spec: str, names, camera, mount, limit) -> Iterator[EvalSample]:
    import sim  # local: the simulator is only needed for sim:// sets

    parsed = parse_url(spec, error=ConfigError)
    kind = parsed.target.strip("/").lower()
    if kind not in sim.SCENE_KINDS:
        raise ConfigError(f"{spec}: unknown scene {kind!r}; expected sim://KIND?seeds=A-B with KIND "
                          f"one of {list(sim.SCENE_KINDS)}")
    query = parsed.options.check(("seeds",), "an evaluation set")
    seeds = parse_seeds(",".join(query.all("seeds")), f"{spec}: seeds") if "seeds" in query else DEFAULT_SIM_SEEDS
    if camera is None:
        camera = CameraModel.from_fov(*DEFAULT_SIM_SIZE_WH, DEFAULT_SIM_HFOV_DEG)
    if mount is None:
        mount = sim.default_mount(kind)
    for k, seed in enumerate(seeds):
        if limit is not None and k >= limit:
            return
        image, truths = sim.make_scene(kind, seed, camera, mount).render()
        gt, gc, ig, ic = truth_to_gt(truths, names)
        yield EvalSample(image, gt, gc, ig, ic, f"sim://{kind}?seeds={seed}")


def _iter_folder(spec: str, names, limit) -> Iterator[EvalSample]:
    from detectors import datasets

    cv2 = _cv2()

    items = datasets.load_folder(Path(spec), list(names))
    for k, item in enumerate(items):
        if limit is not None and k >= limit:
            return
        image = cv2.imread(str(item.path), cv2.IMREAD_COLOR)
        if image is None:
            raise datasets.DatasetError(f"{item.path}: cannot decode image")
        # annotation files draw boxes in pixel edges; detections are in pixel centres
        yield EvalSample(image, edges_to_centres(item.xyxy),
                         np.asarray(item.class_id, np.int64).reshape(-1),
                         edges_to_centres(item.ignore_xyxy),
                         np.asarray(item.ignore_class_id, np.int64).reshape(-1), str(item.path),
                         item.annotated, item.source)


def iter_eval_data(spec: str, names: Sequence[str], *, camera=None, mount=None,
                   limit: Optional[int] = None) -> Iterator[EvalSample]:
    """Yield :class:`EvalSample` s from a VOC folder (``images/`` + ``annotations/*.xml``), a
    YOLO folder (``images/`` + ``labels/*.txt``, and ignore boxes from ``ignore/*.txt`` where
    the folder has them: ``render_synth`` writes them) or a ``sim://KIND?seeds=A-B`` scene set.

    ``names`` maps class names to ids (index). For ``sim://``, see :func:`truth_to_gt` for what
    counts as ground truth and what is ignored; ``camera`` (``None``: 640x480, 70 degrees, no
    distortion) and ``mount`` (``None``: the scene kind's default) go to the simulator; seeds
    default to 1000000-1000199 (training must not use them). ``limit`` caps the number of images.
    """
    if limit is not None and limit < 0:
        raise ConfigError(f"limit: {limit} is negative")
    if spec.startswith("sim://"):
        yield from _iter_sim(spec, names, camera, mount, limit)
        return
    if "://" in spec:
        raise ConfigError(f"{spec}: unknown data set scheme; expected a folder or sim://KIND?seeds=A-B")
    if not Path(spec).is_dir():
        raise ConfigError(f"{spec}: data set folder not found")
    yield from _iter_folder(spec, names, limit)


# --------------------------------------------------------------------------------------------
# Running a detector over a data set
# --------------------------------------------------------------------------------------------

def run_eval(
    data_spec: str,
    detector: Detector,
    names: Optional[Sequence[str]] = None,
    *,
    conf_threshold: float,
    out_png: Union[str, Path, None] = None,
    limit: Optional[int] = None,
    camera=None,
    mount=None,
    min_size_px: float = 0.0,
    interpolation: str = "coco-101",
    absent: Sequence[str] = (),
) -> EvalReport:
    """Run ``detector`` over a data set and measure it.

    The detector should be built with a low confidence threshold (:data:`AP_DETECT_CONF`) so AP
    sees the whole PR curve; precision, recall and ``n_pred`` use ``conf_threshold``. ``names``
    defaults to ``detector.names``. ``min_size_px`` leaves objects smaller than that out (see
    :meth:`DetectionEvaluator.add`). Writes the PR plot to ``out_png`` when given (raising
    :class:`EdgeError` if matplotlib is missing, after the metrics are computed).
    """
    names = tuple(names) if names is not None else tuple(detector.names)
    unknown = [a for a in absent if a not in names]
    if unknown:
        raise ConfigError(f"--absent: {unknown[0]!r} is not one of the classes {list(names)}")
    absent_ids = frozenset(names.index(a) for a in absent)
    ev = DetectionEvaluator(names, min_size_px=min_size_px, interpolation=interpolation)
    per_source: dict[str, DetectionEvaluator] = {}
    samples = iter_eval_data(data_spec, names, camera=camera, mount=mount, limit=limit)
    for sample in track(samples, "edge eval: images", total=limit):
        if sample.annotated is not None and sample.annotated & absent_ids:
            both = names[min(sample.annotated & absent_ids)]
            raise ConfigError(f"--absent {both}: source {sample.group!r} of {data_spec} annotates {both!r}, "
                              f"so it is not absent from these images")
        det = detector.detect(sample.image_bgr)
        ann = None if sample.annotated is None else sample.annotated | absent_ids
        kw = dict(ignore_xyxy=sample.ignore_xyxy, ignore_cls=sample.ignore_cls, annotated=ann)
        ev.add(det.xyxy, det.confidence, det.class_id, sample.gt_xyxy, sample.gt_cls, **kw)
        if sample.group:
            sub = per_source.setdefault(sample.group, DetectionEvaluator(
                names, min_size_px=min_size_px, interpolation=interpolation))
            sub.add(det.xyxy, det.confidence, det.class_id, sample.gt_xyxy, sample.gt_cls, **kw)
    if ev.n_images == 0:
        raise ConfigError(f"{data_spec}: no images to evaluate")
    report = ev.report(conf_threshold, source=data_spec)
    if per_source:
        report = replace(report, per_source=tuple(
            (name, sub.report(conf_threshold, source=name)) for name, sub in sorted(per_source.items())))
    log.info("%s: %d images, mAP50 %s, mAP50-95 %s", data_spec, report.n_images,
             fmt_metric(report.map50), fmt_metric(report.map50_95))
    if out_png is not None:
        plot_pr(report, out_png)
    return report


def eval_and_print(
    data_spec: str,
    detector: Detector,
    names: Optional[Sequence[str]] = None,
    *,
    conf_threshold: float,
    out_png: Union[str, Path, None] = None,
    as_json: bool = False,
    limit: Optional[int] = None,
    camera=None,
    mount=None,
    min_size_px: float = 0.0,
    interpolation: str = "coco-101",
    absent: Sequence[str] = (),
    stdout: Optional[TextIO] = None,
    stderr: Optional[TextIO] = None,
) -> int:
    """Evaluate, print the table (or JSON), write the plot when ``out_png`` is given; returns the
    exit code. The metrics are printed even when the plot cannot be written: a one-line warning
    and exit 0 without matplotlib, exit 1 when the file cannot be written."""
    out = stdout if stdout is not None else sys.stdout
    err = stderr if stderr is not None else sys.stderr
    report = run_eval(data_spec, detector, names, conf_threshold=conf_threshold, limit=limit,
                      camera=camera, mount=mount, min_size_px=min_size_px,
                      interpolation=interpolation, absent=absent)
    out.write((strict_json(report.to_dict(), indent=2) if as_json else report.format_table()) + "\n")
    out.flush()
    if out_png is None:
        return 0
    try:
        plot_pr(report, out_png)
    except MissingPackageError as exc:  # the metrics are the answer; the plot is an extra
        err.write(f"edge eval: warning: {exc}\n")
        return 0
    except EdgeError as exc:
        err.write(f"edge eval: {exc}\n")
        return 1
    if not as_json:
        out.write(f"precision-recall plot: {out_png}\n")
    return 0

