"""``edge eval``: build the configured detector and evaluate it on a data set (:mod:`edge.evaluation`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional, TextIO

from edge.errors import ConfigError
from edge.evaluation import AP_DETECT_CONF, Detector, eval_and_print


def eval_main(args, *, detector: Optional[Detector] = None, stdout: Optional[TextIO] = None,
              stderr: Optional[TextIO] = None) -> int:
    """``edge eval DATA [--model M] [--config C] [--json] [--plot P] [--limit N] [--min-size PX]``.

    ``args`` is the argparse namespace (``data``, ``model``, ``config``, ``json``, ``plot``,
    ``limit``, ``min_size``). The configured ``detector.confidence`` is the operating point for precision and
    recall; the detector itself runs at :data:`AP_DETECT_CONF` with per-class thresholds off so
    AP sees the whole curve. The camera and mount of the config go to ``sim://`` scenes.
    ``detector`` replaces the configured one (tests).
    """
    from edge.app import build_detector, camera_from_config, mount_from_config
    from edge.config import default_config_path, load_config

    config_path = getattr(args, "config", None)
    config = load_config(Path(config_path) if config_path else default_config_path())
    conf_threshold = float(config.detector.confidence)
    if detector is None:
        update: dict = {"class_confidence": {}}
        if getattr(args, "model", None):
            update["model"] = Path(args.model)
        nms_iou = getattr(args, "nms_iou", None)
        if nms_iou is not None:
            if not (math.isfinite(nms_iou) and 0 < nms_iou <= 1):
                raise ConfigError(f"--nms-iou: {nms_iou} must be in (0, 1]")
            update["iou"] = float(nms_iou)
        eval_config = config.model_copy(update={"detector": config.detector.model_copy(update=update)})
        detector = build_detector(eval_config, confidence=AP_DETECT_CONF)
    plot = getattr(args, "plot", None)
    min_size = getattr(args, "min_size", None)
    min_size = 0.0 if min_size is None else float(min_size)
    if not (math.isfinite(min_size) and min_size >= 0):
        raise ConfigError(f"--min-size: {min_size} must be a size in pixels >= 0")
    return eval_and_print(
        str(args.data), detector, conf_threshold=conf_threshold, out_png=plot,
        as_json=bool(getattr(args, "json", False)), limit=getattr(args, "limit", None),
        camera=camera_from_config(config), mount=mount_from_config(config),
        min_size_px=min_size, interpolation="voc" if getattr(args, "ap", "coco") == "voc" else "coco-101",
        absent=tuple(getattr(args, "absent", None) or ()), stdout=stdout, stderr=stderr)
