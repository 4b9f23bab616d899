"""Sigma coverage per ranging method: the share of range errors within 1, 2 and 3 reported sigmas
(a normal error: 68.3 %, 95.4 %, 99.7 %).

- ``known_size`` and ``ground_plane``: Monte Carlo on a level / tilted pinhole camera with the error
  sources drawn at the configured spreads (the config defaults unless given): box-edge noise, the
  object's real size against its class's, the camera's real pitch, roll and height.
- ``fused``: the two fused, with a share of the objects (``--shelf``) that ground_plane ranges as
  if they stood on the floor though they stand on a shelf (a wrong model, not noise).
- ``stereo``: real pairs with ground-truth disparity (Middlebury 2001-2006 under
  ../shared/data/stereo, skipped when absent), 50 flat and 50 object boxes per scene laid from
  the truth as in tests/edge/ranging/test_stereo_middlebury.py; the pairs are exactly rectified,
  so the calibration term is left out there.

    python benchmarks/sigma_coverage.py [--n 4000] [--seed 1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "edge" / "ranging"))  # the Middlebury loader and box layout

from edge.camera_model import CameraModel, MountPose  # noqa: E402
from edge.config_sections import RangingEntry  # noqa: E402
from edge.ranging import GroundPlaneRanger, KnownSizeRanger, ObjectShape, fuse_results  # noqa: E402
from edge.types import FLAG_METHODS_DISAGREE, RangeResult  # noqa: E402

F, CX, CY = 500.0, 319.5, 239.5
CAMERA = CameraModel(np.array([[F, 0, CX], [0, F, CY], [0, 0, 1]]), np.zeros(5), (640, 480))


def coverage(err, sigma) -> str:
    z = np.abs(np.asarray(err, float)) / np.asarray(sigma, float)
    return f"n {len(z):5d}  within 1 sigma {np.mean(z <= 1):6.1%}  2 sigma {np.mean(z <= 2):6.1%}  3 sigma {np.mean(z <= 3):6.1%}"


def known_size(rng, n, knobs):
    """Plates of 0.4 x 0.3 m at 2-8 m, parallel to a level camera's image (their box is exact)."""
    w, h = 0.4, 0.3
    z = rng.uniform(2.0, 8.0, n)
    c = np.column_stack([rng.uniform(-0.25, 0.25, n) * z, rng.uniform(-0.2, 0.2, n) * z, z])
    s = 1.0 + knobs.size_sigma_rel * rng.standard_normal(n)
    boxes = np.column_stack([CX + F * (c[:, 0] - s * w / 2) / z, CY + F * (c[:, 1] - s * h / 2) / z,
                             CX + F * (c[:, 0] + s * w / 2) / z, CY + F * (c[:, 1] + s * h / 2) / z])
    boxes += rng.normal(0.0, knobs.sigma_px, boxes.shape)
    ranger = KnownSizeRanger(CAMERA, ObjectShape("plate", w, h), MountPose(z_m=1.0), sigma_px=knobs.sigma_px,
                             size_sigma_rel=knobs.size_sigma_rel)
    return ranger.estimate_many(boxes), np.linalg.norm(c, axis=1)


def ground_plane(rng, n, knobs, nominal=MountPose(z_m=1.0, pitch_deg=12.0)):
    """Floor points 2-6 m ahead, +-1.2 m aside, seen by a camera whose real pose is the nominal one
    moved by the spreads."""
    boxes, truth = [], []
    for _ in range(n):
        true = MountPose(z_m=nominal.z_m + knobs.height_sigma_m * rng.standard_normal(),
                         pitch_deg=nominal.pitch_deg + knobs.pitch_sigma_deg * rng.standard_normal(),
                         roll_deg=knobs.roll_sigma_deg * rng.standard_normal())
        p = true.robot_to_cam(np.array([rng.uniform(2.0, 6.0), rng.uniform(-1.2, 1.2), 0.0]))
        u, v = CX + F * p[0] / p[2], CY + F * p[1] / p[2]
        boxes.append(np.array([u - 15, v - 30, u + 15, v]) + rng.normal(0.0, knobs.sigma_px, 4) * [1, 0, 1, 1])
        truth.append(np.linalg.norm(p))
    ranger = GroundPlaneRanger(CAMERA, nominal, sigma_px=knobs.sigma_px, pitch_sigma_deg=knobs.pitch_sigma_deg,
                               roll_sigma_deg=knobs.roll_sigma_deg, height_sigma_m=knobs.height_sigma_m)
    return ranger.estimate_many(np.array(boxes)), np.array(truth)


def fused(rng, n, knobs, shelf_share):
    """known_size and ground_plane on the same floor objects (0.4 x 0.3 m boxes standing on the
    floor); ``shelf_share`` of them stand 0.8 m up a shelf instead, which ground_plane cannot know."""
    nominal = MountPose(z_m=1.0, pitch_deg=12.0)
    w, h = 0.4, 0.3
    ks = KnownSizeRanger(CAMERA, ObjectShape("plate", w, h), nominal, sigma_px=knobs.sigma_px,
                         size_sigma_rel=knobs.size_sigma_rel)
    gp = GroundPlaneRanger(CAMERA, nominal, ObjectShape("plate", w, h), sigma_px=knobs.sigma_px,
                           pitch_sigma_deg=knobs.pitch_sigma_deg, roll_sigma_deg=knobs.roll_sigma_deg,
                           height_sigma_m=knobs.height_sigma_m)
    rows = {"known_size": ([], []), "ground_plane": ([], []), "fused": ([], [])}
    n_flag = 0
    for _ in range(n):
        true = MountPose(z_m=nominal.z_m + knobs.height_sigma_m * rng.standard_normal(),
                         pitch_deg=nominal.pitch_deg + knobs.pitch_sigma_deg * rng.standard_normal(),
                         roll_deg=knobs.roll_sigma_deg * rng.standard_normal())
        s = 1.0 + knobs.size_sigma_rel * rng.standard_normal()
        base = 0.8 if rng.random() < shelf_share else 0.0
        x, y = rng.uniform(2.0, 6.0), rng.uniform(-1.0, 1.0)
        # the plate's outline, upright and facing the robot, in the real camera's frame
        corners = np.array([[x, y + a * s * w / 2, base + b * s * h] for a in (-1, 1) for b in (0, 1)])
        cam = true.robot_to_cam(corners)
        centre = true.robot_to_cam(np.array([x, y, base + s * h / 2]))
        u, v = CX + F * cam[:, 0] / cam[:, 2], CY + F * cam[:, 1] / cam[:, 2]
        box = np.array([u.min(), v.min(), u.max(), v.max()]) + rng.normal(0.0, knobs.sigma_px, 4)
        a, b = ks.estimate(box), gp.estimate(box)
        if not (a.ok and b.ok):
            continue
        f = fuse_results([a, b])
        n_flag += bool(f.flags & FLAG_METHODS_DISAGREE)
        for key, res in (("known_size", a), ("ground_plane", b), ("fused", f)):
            rows[key][0].append(res.range_m - np.linalg.norm(centre))
            rows[key][1].append(res.sigma_m)
    return rows, n_flag


def stereo_middlebury():
    import stereo_truth as st
    from edge.ranging.stereo import StereoRanger
    from edge.types import Frame

    if st.data_missing():
        return None
    fb = 1000.0 * 0.1
    err, sig = [], []
    for name in st.SCENES:
        sc = st.load(name)
        h, w = sc.gt_px.shape
        cam = CameraModel(np.array([[1000.0, 0, (w - 1) / 2], [0, 1000.0, (h - 1) / 2], [0, 0, 1]]), np.zeros(5), (w, h))
        ranger = StereoRanger(cam, 0.1, max_disparity_px=st.MAX_DISP_PX, block_size=5, calibration_sigma_rel=0.0)
        frame = Frame(sc.left, 0, 0, right=sc.right)
        for tb in st.flat_boxes(sc, 50, seed=11) + st.object_boxes(sc, 50, seed=12):
            res = ranger.estimate(np.array(tb.box_xyxy), frame)
            if res.ok:
                ray = np.asarray(res.xyz_cam_m) / res.xyz_cam_m[2]
                err.append(res.range_m - fb / tb.truth_px * np.linalg.norm(ray))
                sig.append(res.sigma_m)
    return err, sig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--shelf", type=float, default=0.15, help="share of objects on a shelf in the fusion run")
    args = ap.parse_args(argv)
    knobs = RangingEntry(method="known_size", width_m=0.4)  # the config defaults
    print(f"defaults: sigma_px {knobs.sigma_px}, size_sigma_rel {knobs.size_sigma_rel}, pitch {knobs.pitch_sigma_deg} deg, "
          f"roll {knobs.roll_sigma_deg} deg, height {knobs.height_sigma_m} m")
    rng = np.random.default_rng(args.seed)
    for name, run in (("known_size", known_size), ("ground_plane", ground_plane)):
        got, truth = run(rng, args.n, knobs)
        ok = [i for i, r in enumerate(got) if r.ok]
        print(f"{name:13s} (simulated)   {coverage([got[i].range_m - truth[i] for i in ok], [got[i].sigma_m for i in ok])}")
    rows, n_flag = fused(rng, args.n, knobs, args.shelf)
    for key, (e, s) in rows.items():
        rel = np.median(np.abs(e))
        print(f"{key:13s} (shelf {args.shelf:.0%})   {coverage(e, s)}  median |err| {rel:.3f} m  RMS {np.sqrt(np.mean(np.square(e))):.3f} m")
    print(f"{'':13s} fused results flagged methods_disagree: {n_flag} of {len(rows['fused'][0])}")
    mb = stereo_middlebury()
    if mb is None:
        print("stereo        (Middlebury)  skipped: ../shared/data/stereo/middlebury-2001-2006 not found")
    else:
        print(f"stereo        (Middlebury)  {coverage(*mb)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
