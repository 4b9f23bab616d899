"""session.run time of the shipped detector vs a YOLOv8n-sized reference, in one run.

    python benchmarks/model_speed.py [--model detectors/models/edgerange-n.onnx] [--runs 200]

The reference is built by our own torch code (detectors/training/model.py) from the published
YOLOv8n architecture (widths 16-256, C2f depths 1/2/2/1, SPPF, PAN neck, decoupled DFL heads,
80 classes: 3,157,184 parameters, the same count as the Ultralytics model), random weights,
exported at 320x320 with the decoding in the form an Ultralytics export has (the DFL bins
moved to their own axis, a softmax over them: ``export_onnx(reference_decode=True)``; ours is
exported channels-first, the same numbers with no transposes). Both run with onnxruntime,
interleaved, after warm-up, on 2 intra-op threads (what the issue compares) and on 1 (what the
overlapped loop gives the detector on a 2-core machine); the medians and ratios are printed. Intra-op threads do not spin-wait between
runs (``--spin`` lets them): with two sessions interleaved, one session's spinning threads steal the
cores the other is about to run on, which measures the contention rather than the models (on
this machine it nearly doubled both medians). Needs torch (the [train] extra) for the reference.
"""

from __future__ import annotations

import argparse
import ast
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

REPO = Path(__file__).resolve().parents[1]


def session(path: Path, threads: int, spin: bool = False) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    if not spin:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, nargs="+",
                    default=[REPO / "detectors" / "models" / "edgerange-n.onnx"],
                    help="one or more ONNX models, each timed against the reference")
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    ap.add_argument("--spin", action="store_true", help="let intra-op threads spin-wait between runs")
    args = ap.parse_args()
    sys.path.insert(0, str(REPO))
    import torch

    from detectors.training.export import export_onnx
    from detectors.training.model import YOLOV8N_REFERENCE, Detector, count_parameters

    torch.manual_seed(0)
    ref_model = Detector(YOLOV8N_REFERENCE)
    ref_name = "yolov8n-sized reference 320x320"
    from edge.bench import cpu_summary

    print(cpu_summary())
    print(f"onnxruntime {ort.__version__}, {args.runs} runs each, interleaved, "
          f"spin-wait {'on' if args.spin else 'off'}; reference parameters: {count_parameters(ref_model):,}")
    with tempfile.TemporaryDirectory() as tmp:
        ref_path = export_onnx(ref_model, Path(tmp) / "yolov8n_ref.onnx", (320, 320),
                               names=[f"c{i}" for i in range(80)], reference_decode=True)
        for threads in args.threads:
            sessions = {ref_name: session(ref_path, threads, args.spin)}
            for path in args.model:
                ours = session(path, threads, args.spin)
                meta = ours.get_modelmeta().custom_metadata_map
                hw = ast.literal_eval(meta["imgsz"])
                kind = "int8" if "quantization" in meta else "float"
                sessions[f"{path.name} {hw[0]}x{hw[1]} {kind}"] = ours
            inputs = {}
            rng = np.random.default_rng(0)
            for name, s in sessions.items():
                shape = s.get_inputs()[0].shape
                inputs[name] = {s.get_inputs()[0].name: rng.random(shape, dtype=np.float32)}
                for _ in range(20):
                    s.run(None, inputs[name])
            times = {name: [] for name in sessions}
            for _ in range(args.runs):
                for name, s in sessions.items():
                    t0 = time.perf_counter()
                    s.run(None, inputs[name])
                    times[name].append(time.perf_counter() - t0)
            ref_ms = np.median(times[ref_name]) * 1e3
            print(f"-- {threads} intra-op thread{'s' if threads > 1 else ''}")
            for name, t in times.items():
                ms = np.array(t) * 1e3
                print(f"{name:48s} median {np.median(ms):6.2f} ms   p90 {np.percentile(ms, 90):6.2f} ms   "
                      f"x{np.median(ms) / ref_ms:.3f} of the reference")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
