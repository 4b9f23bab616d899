"""PnP against known_size on the simulator's labels (their printed code regions: EAN-13
barcodes with digits, QR-like symbols), with the truth boxes and each label's true size.

    python benchmarks/pnp_labels.py [--layout warehouse|turned] [--seeds 30] [--width 640] [--min-side-px 0]
        [--box-noise-px 0]

``--layout warehouse``: the warehouse scenes (labels on shelf beams, boxes and pillars, 1-16 m);
``turned``: :func:`sim.turned_labels_scene`, six labels 0.5-1.6 m from a level camera 1 m up,
each turned by up to 60 degrees from facing it (shelf labels seen from an aisle).

For every label in view, whole (at least 95 % seen, not cut by the border), both methods range
its truth box (``sim.truth``: the tight box of the code region's outline through the lens) with
the label's own width and height; the truth is the distance to the label's centre. The turn is
the angle between the label's normal and its line of sight. Printed per method and turn bin:
the count, the mean, median and 90th percentile of |range error| in per cent, and the share within 1
and 2 sigma; ``pnp`` is what the method sends (known_size where it falls back), ``pnp corners``
the boxes where the corners were found, with ``known_size`` on those same boxes beside it, and
the fallback reasons. ``--width`` renders with the sim camera scaled to that width (more pixels
per label); ``--min-side-px`` keeps labels whose box is at least that big; ``--box-noise-px``
adds Gaussian noise of that 1-sigma to each box edge (a detector's boxes are not the truth), and
both methods then take it as their ``sigma_px`` (at least 1 px).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.camera_model import CameraModel, MountPose  # noqa: E402
from edge.ranging import KnownSizeRanger, ObjectShape  # noqa: E402
from edge.ranging.pnp import PnPRanger  # noqa: E402
from edge.types import Frame  # noqa: E402
from sim import default_mount, make_scene, turned_labels_scene  # noqa: E402

BINS = ((0, 15), (15, 30), (30, 45), (45, 60), (60, 90))
SIGMA_PX = 1.0  # the box-edge noise of known_size (and of pnp's fallback): the config's default

TURNED_MOUNT = MountPose(z_m=1.0, pitch_deg=0.0)


def collect(seeds: int, width: int, min_side_px: float, layout: str = "warehouse", box_noise_px: float = 0.0):
    base = CameraModel.from_yaml(ROOT / "config" / "sim_camera.yaml")
    w0, h0 = base.image_size_wh
    camera = base.scaled_to(width, int(round(h0 * width / w0)))
    mount = default_mount("warehouse") if layout == "warehouse" else TURNED_MOUNT
    rows = []
    fallbacks = Counter()
    noise = np.random.default_rng(12345)
    for seed in range(seeds):
        scene = (make_scene("warehouse", seed, camera, mount) if layout == "warehouse"
                 else turned_labels_scene(seed, camera, mount))
        image, truths = scene.render(0.0)
        frame = Frame(image, 0, seed)
        for t in truths:
            if t.class_name != "label" or t.box_xyxy is None or t.seen_fraction < 0.95 or t.in_frame_fraction < 1.0:
                continue
            box = np.array(t.box_xyxy)
            if min(box[2] - box[0], box[3] - box[1]) < min_side_px:
                continue
            box = box + noise.normal(0.0, box_noise_px, 4) if box_noise_px > 0 else box
            w, h, _ = t.size_m
            centre = np.array(t.centre_cam_m)
            truth = float(np.linalg.norm(centre))
            turn = math.degrees(math.acos(min(1.0, abs(float(np.dot(t.normal_cam, -centre / truth))))))
            sigma_px = max(SIGMA_PX, box_noise_px)
            out = PnPRanger(camera, w, h, mount, sigma_px=sigma_px).solve(box, frame)
            known = KnownSizeRanger(camera, ObjectShape("plate", w, h), mount, sigma_px=sigma_px).estimate(box)
            fallbacks[out.fallback or "none"] += 1
            rows.append((turn, out.fallback is None, _err(out.result, truth), _err(known, truth)))
    return rows, fallbacks


def _err(result, truth: float):
    if not result.ok:
        return None
    return 100.0 * (result.range_m - truth) / truth, 100.0 * result.sigma_m / truth


def _line(name: str, errs: list) -> str:
    errs = [e for e in errs if e is not None]
    if not errs:
        return f"  {name:12s}    0"
    e = np.array([abs(v) for v, _ in errs])
    s = np.array([sg for _, sg in errs])
    return (f"  {name:12s} {len(e):4d}  mean {np.mean(e):6.2f} %  median {np.median(e):6.2f} %  "
            f"p90 {np.percentile(e, 90):6.2f} %  "
            f"within 1 sigma {100 * np.mean(e <= s):5.1f} %  2 sigma {100 * np.mean(e <= 2 * s):5.1f} %")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--min-side-px", type=float, default=0.0)
    ap.add_argument("--layout", choices=("warehouse", "turned"), default="warehouse")
    ap.add_argument("--box-noise-px", type=float, default=0.0,
                    help="add this Gaussian noise (px, 1 sigma) to each truth box edge; sigma_px follows it")
    args = ap.parse_args(argv)
    rows, fallbacks = collect(args.seeds, args.width, args.min_side_px, args.layout, args.box_noise_px)
    print(f"{args.layout} seeds 0-{args.seeds - 1}, {args.width} px wide, box noise {args.box_noise_px:g} px, "
          f"{len(rows)} labels; "
          f"fallbacks: {dict(fallbacks)}")
    for bin_ in BINS + (None,):
        lo, hi = bin_ if bin_ else (None, None)
        sel = rows if lo is None else [r for r in rows if lo <= r[0] < hi or (hi == 90 and r[0] >= 90)]
        if not sel:
            continue
        print("all turns" if lo is None else f"turn {lo}-{hi} deg")
        print(_line("pnp", [r[2] for r in sel]))
        print(_line("known_size", [r[3] for r in sel]))
        found = [r for r in sel if r[1]]
        print(_line("pnp corners", [r[2] for r in found]))
        print(_line("  known_size", [r[3] for r in found]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
