"""Export a trained checkpoint to ONNX in the YOLOv8 layout with Ultralytics-style metadata.

    python -m detectors.training.export --weights $CACHE/runs/edgerange-n/last.pt \
        --out detectors/models/edgerange-n.onnx

The graph takes ``images`` ``[1,3,H,W]`` (RGB, 0..1, letterboxed) and returns ``output0``
``[1, 4+nc, N]`` (xc, yc, w, h in input pixels, then sigmoid class scores). Metadata:
``names``, ``imgsz``, ``stride``, ``task``, ``version``, ``license``, ``description``, ``date``,
and ours: ``strides`` (the output levels, finest first).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import io
import json
import logging
import warnings
from pathlib import Path
from typing import Optional, Sequence

import torch

from detectors.training.model import Detector, ExportWrapper, ModelConfig, ReferenceExportWrapper

log = logging.getLogger(__name__)

DEFAULT_NAMES = ("tomato", "label", "box")
LICENSE = ("Apache-2.0 (weights trained by edgerange; data: Tomato Detection CC0 1.0, real label and box photos "
           "under their own licences (MODEL.md), edgerange simulator)")
DESCRIPTION = "edgerange-n: compact anchor-free YOLO-style detector for tomato, label, box"


def export_onnx(
    model: Detector,
    out_path: Path,
    imgsz_hw: tuple[int, int],
    names: Sequence[str] = DEFAULT_NAMES,
    version: str = "0.1.0",
    extra_metadata: Optional[dict] = None,
    opset: int = 17,
    reference_decode: bool = False,
) -> Path:
    """Write ``model`` as ONNX to ``out_path`` and attach the metadata; returns the path.
    ``reference_decode``: the decoding in :meth:`Detector.decode`'s form (softmax over the bins
    moved last), as the speed benchmark's stand-in for an Ultralytics export; default the
    channels-first form of :func:`~detectors.training.model.decode_branches` (same numbers)."""
    import onnx

    if len(names) != model.cfg.nc:
        raise ValueError(f"export: {len(names)} names for a model with nc={model.cfg.nc}")
    h, w = imgsz_hw
    if h % 32 or w % 32:
        raise ValueError(f"export: imgsz {imgsz_hw} must be multiples of 32")
    model = model.eval()
    wrapper = (ReferenceExportWrapper if reference_decode else ExportWrapper)(model).eval()
    dummy = torch.zeros(1, 3, h, w)
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # the TorchScript exporter (and helpers inside it) warn that they are deprecated in
        # favour of the dynamo exporter, which needs onnxscript (not a dependency); the legacy
        # path is stable for this plain conv graph, so silence only DeprecationWarnings here
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(wrapper, (dummy,), buf, input_names=["images"], output_names=["output0"],
                          opset_version=opset, do_constant_folding=True, dynamo=False)
    proto = onnx.load_from_string(buf.getvalue())
    meta = {
        "names": repr({i: n for i, n in enumerate(names)}),
        "imgsz": repr([h, w]),
        "stride": "32",
        "strides": repr(list(model.cfg.strides)),  # the output levels, finest first
        "task": "detect",
        "batch": "1",
        "version": version,
        "license": LICENSE,
        "description": DESCRIPTION,
        "author": "edgerange",
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        # the network's configuration (JSON), so that `from_onnx` can rebuild it for fine-tuning
        "model_cfg": json.dumps(model.cfg.to_dict(), separators=(",", ":")),
    }
    meta.update({k: str(v) for k, v in (extra_metadata or {}).items()})
    del proto.metadata_props[:]
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(proto)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_suffix(out_path.suffix + ".tmp")
    tmp.write_bytes(proto.SerializeToString())
    tmp.replace(out_path)
    log.info("exported %s (%d bytes, imgsz %s)", out_path, out_path.stat().st_size, [h, w])
    return out_path


def load_checkpoint_model(weights: Path, use_ema: bool = True) -> tuple[Detector, dict]:
    """Build the model from a checkpoint written by ``train.py``; returns (model, checkpoint)."""
    ckpt = torch.load(str(weights), map_location="cpu", weights_only=False)
    cfg = ModelConfig.from_dict(ckpt["model_cfg"])
    model = Detector(cfg)
    key = "ema" if use_ema and ckpt.get("ema") is not None else "model"
    model.load_state_dict(ckpt[key])
    return model.eval(), ckpt


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, required=True, help="checkpoint .pt from train.py")
    ap.add_argument("--out", type=Path, default=Path("detectors/models/edgerange-n.onnx"))
    ap.add_argument("--imgsz", type=int, nargs="+", default=None, help="H W (default: the training size)")
    ap.add_argument("--no-ema", action="store_true", help="export the raw weights instead of the EMA")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    model, ckpt = load_checkpoint_model(args.weights, use_ema=not args.no_ema)
    if args.imgsz:
        imgsz = (args.imgsz[0], args.imgsz[-1])
    else:
        s = ckpt.get("args", {}).get("imgsz", 320)
        imgsz = (s, s)
    extra = {"epochs": ckpt.get("epoch", -1) + 1, "train_images": ckpt.get("train_images", "")}
    source = ckpt.get("source_metadata")
    if ckpt.get("epoch", -1) < 0 and source:
        # weights recovered from an export (from_onnx) and not trained since: their training is
        # the source file's, so its record carries over, with where the weights came from
        extra = {"epochs": source.get("epochs", ""), "train_images": source.get("train_images", ""),
                 "weights": f"recovered by from_onnx from a file of {source.get('date', 'unknown date')}"
                            + (f" ({source['weights']})" if source.get("weights") else "")}
    export_onnx(model, args.out, imgsz, names=ckpt.get("names", DEFAULT_NAMES), extra_metadata=extra)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
