"""ROI stereo against full-frame SGBM on simulated greenhouse pairs (640x480, 6 cm baseline,
70 degree lens), same maximum disparity, same boxes, in one run.

For 1, 2, 4, 8 and 16 tomato boxes (each under 5 % of the image, from the simulator's truth):
the time to range all of them with ``StereoRanger`` (coarse pass, narrowed fine pass with its
left-right check, cluster statistic, sphere alignment) against one full-frame SGBM (3-way, SGBM's
own LR check) plus the boxes' median disparity; medians over repeats. Accuracy: the tomato
centre's range error, ROI vs the full-frame box median (the method of Buribayev et al.,
"Calculating Distance to Tomato Using Stereo Vision for Automatic Harvesting").

    python benchmarks/stereo_roi.py [--threads 1] [--repeats 7] [--max-disparity 128]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge.camera_model import CameraModel  # noqa: E402
from edge.ranging.outline import ObjectShape  # noqa: E402
from edge.ranging.stereo import StereoRanger  # noqa: E402
from edge.types import Frame  # noqa: E402
from sim import default_mount, make_scene  # noqa: E402

BASELINE_M = 0.06
BOX_COUNTS = (1, 2, 4, 8, 16)


def full_frame(frame: Frame, max_disp: int, block: int) -> np.ndarray:
    import cv2

    area = block * block
    sg = cv2.StereoSGBM_create(0, max_disp, block, P1=8 * area, P2=32 * area, disp12MaxDiff=1, uniquenessRatio=10,
                               speckleWindowSize=60, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    raw = sg.compute(cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY), cv2.cvtColor(frame.right, cv2.COLOR_BGR2GRAY))
    d = raw.astype(np.float32) / 16.0
    d[raw < 0] = np.nan
    return d


def box_median_range(disp: np.ndarray, box, cam: CameraModel) -> float:
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    v = disp[max(y0, 0):y1 + 1, max(x0, 0):x1 + 1]
    v = v[np.isfinite(v)]
    if not v.size:
        return float("nan")
    z = cam.fx * BASELINE_M / float(np.median(v))
    u, w = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
    return z * float(np.linalg.norm([(u - cam.cx) / cam.fx, (w - cam.cy) / cam.fy, 1.0]))


def main(argv=None) -> int:
    import cv2

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads for both methods (default 1)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--max-disparity", type=int, default=128)
    ap.add_argument("--block", type=int, default=5)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args(argv)
    cv2.setNumThreads(args.threads)
    cam = CameraModel.from_fov(640, 480, 70.0)
    ranger = StereoRanger(cam, BASELINE_M, max_disparity_px=args.max_disparity, block_size=args.block,
                          shape=ObjectShape("sphere", width_m=0.075))
    w, h = cam.image_size_wh
    scenes = []  # (frame, [(box, true_range)])
    for seed in args.seeds:
        left, right, _, truths = make_scene("greenhouse", seed, cam, default_mount("greenhouse")).render_stereo(BASELINE_M)
        boxes = []
        for t in truths:
            if t.class_name != "tomato" or t.box_xyxy is None or t.visible_fraction < 0.7:
                continue
            x0, y0, x1, y1 = t.box_xyxy
            if x0 < 1 or y0 < 1 or x1 > w - 2 or y1 > h - 2 or (x1 - x0) * (y1 - y0) >= 0.05 * w * h:
                continue
            r = float(np.linalg.norm(t.centre_cam_m))
            if 0.3 <= r <= 1.5:
                boxes.append((np.array(t.box_xyxy), r))
        scenes.append((Frame(left, 0, seed, right=right), boxes))
    print(f"cv2 threads {cv2.getNumThreads()}, max disparity {args.max_disparity} px, block {args.block}, "
          f"{len(scenes)} frames, repeats {args.repeats}")
    print(f"{'boxes':>5} {'box area':>9} {'ROI ms':>8} {'full ms':>8} {'speed-up':>8} {'ROI |err|':>10} {'full |err|':>10}")
    for n in BOX_COUNTS:
        roi_t, full_t, roi_e, full_e, areas = [], [], [], [], []
        for frame, boxes in scenes:
            if not boxes:
                continue
            sel = [boxes[i % len(boxes)] for i in range(n)]
            areas += [float((b[2] - b[0]) * (b[3] - b[1])) / (w * h) for b, _ in sel]
            for rep in range(args.repeats):
                t0 = time.perf_counter()
                res = [ranger.estimate(b, frame) for b, _ in sel]
                t1 = time.perf_counter()
                disp = full_frame(frame, args.max_disparity, args.block)
                fres = [box_median_range(disp, b, cam) for b, _ in sel]
                t2 = time.perf_counter()
                roi_t.append(t1 - t0)
                full_t.append(t2 - t1)
            roi_e += [abs(r.range_m / tr - 1) if r.ok else np.nan for r, (_, tr) in zip(res, sel)]
            full_e += [abs(f / tr - 1) for f, (_, tr) in zip(fres, sel)]
        rt, ft = 1e3 * float(np.median(roi_t)), 1e3 * float(np.median(full_t))
        print(f"{n:5d} {np.max(areas):9.1%} {rt:8.2f} {ft:8.2f} {ft / rt:7.1f}x {np.nanmedian(roi_e):9.2%} {np.nanmedian(full_e):9.2%}")
    print("box area: the largest box's share of the image; |err|: median tomato-centre range error")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
