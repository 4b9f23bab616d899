"""Per-box time of the mono rangers, one box at a time (``estimate``) and all boxes of a frame at
once (``estimate_many``), for each method and shape, on perfect boxes through a strongly
distorted lens (k1 = -0.3, 640x480, f = 500 px) from a tilted mount.

    python benchmarks/ranging_speed.py [--baseline REV] [--repeats N]

``--baseline REV`` also times the rangers as they were at git revision REV (their modules are
read with ``git show`` into a temporary package), in the same run, and prints the ratio and the
largest difference between the two results. Medians; the load average is printed because the
figures depend on it.
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.camera_model import CameraModel, MountPose  # noqa: E402
from edge.ranging import base as new_base  # noqa: E402
from edge.ranging import fusion as new_fusion  # noqa: E402
from edge.ranging import ground_plane as new_gp  # noqa: E402
from edge.ranging import known_size as new_ks  # noqa: E402
from edge.ranging import outline as new_outline  # noqa: E402
from edge.ranging import row_curve as new_rc  # noqa: E402

MODULES = ("base", "outline", "known_size", "ground_plane", "row_curve", "fusion")
W, H, F_PX = 640, 480, 500.0
CAMERA = CameraModel(np.array([[F_PX, 0, (W - 1) / 2], [0, F_PX, (H - 1) / 2], [0, 0, 1]]),
                     np.array([-0.3, 0.1, 0.0008, -0.0005, 0.0]), (W, H))
MOUNT = MountPose(x_m=0.2, y_m=0.05, z_m=1.1, roll_deg=2.0, pitch_deg=18.0, yaw_deg=4.0)
CURVE = new_rc.RowCurve("poly3", (3.0, -0.005, 0.0, 0.0), (100.0, 470.0), 0.01)


def load_revision(rev: str):
    """The ranging modules at git revision ``rev`` as a temporary package; a namespace of them."""
    pkg = "_ranging_at_" + "".join(ch for ch in rev if ch.isalnum())
    tmp = Path(tempfile.mkdtemp(prefix="ranging_speed_"))
    (tmp / pkg).mkdir()
    (tmp / pkg / "__init__.py").write_text("")
    for name in MODULES:
        text = subprocess.run(["git", "show", f"{rev}:edge/ranging/{name}.py"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout
        (tmp / pkg / f"{name}.py").write_text(text.replace("edge.ranging.", f"{pkg}."))
    sys.path.insert(0, str(tmp))
    return {name: importlib.import_module(f"{pkg}.{name}") for name in MODULES}


def new_modules():
    return {"base": new_base, "outline": new_outline, "known_size": new_ks, "ground_plane": new_gp,
            "row_curve": new_rc, "fusion": new_fusion}


# ----- scenes ------------------------------------------------------------------------------------
SHAPES = {
    "sphere": ("sphere", 0.12, None, None, "robot"),
    "plate": ("plate", 0.16, 0.10, None, "robot"),
    "cuboid": ("cuboid", 0.16, 0.10, 0.12, "robot"),
    "plate_facing_camera": ("plate", 0.16, 0.10, None, "camera"),
    "plate_width_only": ("plate", 0.16, None, None, "robot"),
}


def _perfect_boxes(shape, centres: np.ndarray) -> np.ndarray:
    om = new_outline.OutlineModel(CAMERA, shape, MOUNT)
    w, h = shape.size_wh_m
    hv = np.full(len(centres), h if h is not None else 0.10)
    boxes = om.boxes(centres, np.full(len(centres), w), hv)
    inside = (boxes[:, 0] > 2) & (boxes[:, 1] > 2) & (boxes[:, 2] < W - 3) & (boxes[:, 3] < H - 3)
    return boxes[inside]


def known_size_boxes(shape) -> np.ndarray:
    """Boxes at 10 image positions (centre, edges, corners) 1.6 m away."""
    pix = np.array([(320, 240), (60, 240), (580, 240), (320, 50), (320, 430),
                    (45, 45), (595, 45), (45, 435), (595, 435), (150, 380)], dtype=float)
    return _perfect_boxes(shape, CAMERA.pixel_to_ray(pix) * 1.6)


def floor_boxes(shape) -> np.ndarray:
    """Boxes of objects resting on the floor, 1.3 to 4 m ahead, across the view."""
    xy = np.array([(1.3, 0.0), (1.6, 0.6), (1.8, -0.7), (2.2, 0.9), (2.5, -1.0), (3.0, 0.0),
                   (3.2, 1.3), (3.5, -1.2), (4.0, 0.5), (2.0, 0.2)])
    radius = shape.size_wh_m[1] / 2.0
    centres = MOUNT.robot_to_cam(np.column_stack([xy, np.full(len(xy), radius)]))
    return _perfect_boxes(shape, centres)


def cases(mods) -> list[tuple[str, Callable[[], object], np.ndarray]]:
    """(name, ranger factory, boxes) for one implementation."""
    ks, gp, rc, fu, ol = mods["known_size"], mods["ground_plane"], mods["row_curve"], mods["fusion"], mods["outline"]
    out = []
    for name, (kind, w, h, d, facing) in SHAPES.items():
        shape = ol.ObjectShape(kind, w, h, d, facing=facing)
        out.append((f"known_size {name}", lambda s=shape: ks.KnownSizeRanger(CAMERA, s, MOUNT),
                    known_size_boxes(new_outline.ObjectShape(kind, w, h, d, facing=facing))))
    ball = ol.ObjectShape("sphere", 0.2)
    crate = ol.ObjectShape("cuboid", 0.4, 0.3, 0.35)
    ball_boxes = floor_boxes(new_outline.ObjectShape("sphere", 0.2))
    crate_boxes = floor_boxes(new_outline.ObjectShape("cuboid", 0.4, 0.3, 0.35))
    out += [
        ("ground_plane point", lambda: gp.GroundPlaneRanger(CAMERA, MOUNT), crate_boxes),
        ("ground_plane sphere", lambda: gp.GroundPlaneRanger(CAMERA, MOUNT, ball), ball_boxes),
        ("ground_plane cuboid", lambda: gp.GroundPlaneRanger(CAMERA, MOUNT, crate), crate_boxes),
        ("row_curve", lambda: rc.RowCurveRanger(CAMERA, MOUNT, rc.RowCurve(*CURVE.to_dict().values()), 0.15),
         crate_boxes),
        ("fused known_size+ground_plane sphere",
         lambda: fu.FusedRanger([ks.KnownSizeRanger(CAMERA, ball, MOUNT), gp.GroundPlaneRanger(CAMERA, MOUNT, ball)]),
         ball_boxes),
    ]
    return out


# ----- timing ------------------------------------------------------------------------------------
def time_single(ranger, boxes: np.ndarray, repeats: int) -> tuple[float, list]:
    results = [ranger.estimate(b) for b in boxes]  # warm-up, and the results
    ts = []
    for _ in range(repeats):
        for b in boxes:
            t0 = time.perf_counter()
            ranger.estimate(b)
            ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), results


def time_batched(ranger, boxes: np.ndarray, repeats: int) -> Optional[float]:
    many = getattr(ranger, "estimate_many", None)
    if many is None:
        return None
    many(boxes)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        many(boxes)
        ts.append((time.perf_counter() - t0) / len(boxes))
    return float(np.median(ts))


def max_rel_diff(a: list, b: list) -> float:
    worst = 0.0
    for ra, rb in zip(a, b):
        if ra.ok != rb.ok:
            return float("inf")
        if ra.ok:
            xa, xb = np.array(ra.xyz_cam_m), np.array(rb.xyz_cam_m)
            worst = max(worst, float(np.linalg.norm(xa - xb) / np.linalg.norm(xb)))
    return worst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", help="git revision to compare with (e.g. the commit before a change)")
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args(argv)
    old = cases(load_revision(args.baseline)) if args.baseline else None
    new = cases(new_modules())
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs; "
          f"per-box medians in ms; {args.repeats} repeats")
    head = f"{'case':40s} {'boxes':>5s} {'single':>8s} {'batched':>8s}"
    if old:
        head += f" {'old':>8s} {'old/single':>10s} {'old/batched':>11s} {'max rel diff':>12s}"
    print(head)
    for k, (name, make, boxes) in enumerate(new):
        single, res_new = time_single(make(), boxes, args.repeats)
        batched = time_batched(make(), boxes, args.repeats)
        line = f"{name:40s} {len(boxes):5d} {single * 1e3:8.3f} {batched * 1e3 if batched else float('nan'):8.3f}"
        if old:
            t_old, res_old = time_single(old[k][1](), boxes, max(3, args.repeats // 3))
            line += (f" {t_old * 1e3:8.3f} {t_old / single:10.1f}x {t_old / batched if batched else float('nan'):10.1f}x"
                     f" {max_rel_diff(res_new, res_old):12.1e}")
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
