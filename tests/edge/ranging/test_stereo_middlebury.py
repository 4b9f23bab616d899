"""ROI stereo on real pairs (Middlebury 2001-2006) against their ground-truth disparity, with
full-frame SGBM's box median measured in the same run as the baseline.

Boxes are laid from the ground truth (stereo_truth): flat boxes on one smooth surface, and
object boxes where a near object fills 50-85 % of the box in front of a farther background.
The ranger's disparity is read back from its depth: d = f·B/Z (any f, B: the ranger inverts it).
"""

from __future__ import annotations

import numpy as np
import pytest

from edge.camera_model import CameraModel
from edge.ranging.stereo import StereoRanger
from edge.types import Frame

import stereo_truth as st

pytestmark = pytest.mark.skipif(st.data_missing() is not None, reason=st.data_missing() or "")

F_PX, B_M = 1000.0, 0.1
N_BOXES = 50  # per scene and kind: 200 flat and 200 object boxes over the four scenes


@pytest.fixture(scope="module")
def measured():
    """Per kind: (ROI errors px, full-frame errors px) over all four scenes; plus pixel stats."""
    out = {"flat": ([], []), "object": ([], [])}
    sigma_d = []  # (error, reported 1-sigma) in disparity pixels, both kinds
    pixel_stats = []
    for name in st.SCENES:
        sc = st.load(name)
        h, w = sc.gt_px.shape
        cam = CameraModel(np.array([[F_PX, 0, (w - 1) / 2], [0, F_PX, (h - 1) / 2], [0, 0, 1]]), np.zeros(5), (w, h))
        ranger = StereoRanger(cam, B_M, max_disparity_px=st.MAX_DISP_PX, block_size=5)
        frame = Frame(sc.left, 0, 0, right=sc.right)
        full = st.full_frame_sgbm(sc, block_size=5)
        valid = np.isfinite(sc.gt_px)
        valid[:, : st.MAX_DISP_PX] = False
        matched = np.isfinite(full[valid])
        e_all = np.abs(full - sc.gt_px)[valid][matched]
        inside = []
        for kind, boxes in (("flat", st.flat_boxes(sc, N_BOXES, seed=11)), ("object", st.object_boxes(sc, N_BOXES, seed=12))):
            assert len(boxes) >= N_BOXES // 2, f"{name}: only {len(boxes)} {kind} boxes could be laid"
            for tb in boxes:
                res = ranger.estimate(np.array(tb.box_xyxy), frame)
                d = F_PX * B_M / res.xyz_cam_m[2] if res.ok else np.nan
                out[kind][0].append(d - tb.truth_px)
                if res.ok:  # the range's sigma back to disparity: sigma_d = sigma_Z·f·B/Z² (|ray| = R/Z)
                    z = res.xyz_cam_m[2]
                    sigma_d.append((d - tb.truth_px, res.sigma_m * z / res.range_m * F_PX * B_M / z**2))
                out[kind][1].append(st.box_median(full, tb.box_xyxy) - tb.truth_px)
                px = ranger._pixel_box(np.array(tb.box_xyxy))
                sub, _ = ranger.box_disparity(px, frame)
                g = sc.gt_px[px[1]:px[3], px[0]:px[2]]
                inside.append(np.abs(sub - g)[np.isfinite(g) & np.isfinite(sub)])
        e_in = np.concatenate(inside)
        pixel_stats.append((name, np.mean(matched), np.median(e_all), np.mean(e_all > 1), np.mean(e_all > 2), np.median(e_in), np.mean(e_in > 1), np.mean(e_in > 2)))
    print("\nper-pixel |error| (px) where both are known, full frame vs ROI fine pass inside the boxes:")
    for row in pixel_stats:
        print("  %-8s full (%.3f matched): median %.3f  >1px %.3f  >2px %.3f | ROI in boxes: median %.3f  >1px %.3f  >2px %.3f" % row)
    got = {k: (np.array(a), np.array(b)) for k, (a, b) in out.items()}
    got["sigma"] = np.array(sigma_d)
    return got


def _figures(err: np.ndarray) -> tuple[float, float]:
    a = np.abs(err)
    return float(np.nanmedian(a)), float(np.mean(~(a <= 1.0)))  # a failed box counts as off


@pytest.mark.parametrize(
    "kind, max_median_px, max_off_share",
    [
        ("flat", 0.15, 0.02),
        ("object", 0.25, 0.05),
    ],
)
def test_box_disparity_against_ground_truth(measured, kind, max_median_px, max_off_share):
    roi, full = measured[kind]
    med, off = _figures(roi)
    fmed, foff = _figures(full)
    print(f"\n{kind}: {roi.size} boxes; ROI median |err| {med:.3f} px, {off:.1%} off by > 1 px; "
          f"full-frame SGBM box median: {fmed:.3f} px, {foff:.1%} off by > 1 px")
    assert med <= max_median_px
    assert off <= max_off_share


def test_object_boxes_beat_the_full_frame_box_median(measured):
    roi, full = measured["object"]
    assert _figures(roi)[0] < _figures(full)[0]
    assert np.mean(np.abs(roi) > 1.0) <= np.mean(np.abs(full) > 1.0)


def test_the_reported_sigma_covers_the_disparity_error(measured):
    """Sigma coverage on real pairs (the calibration term is 0 here: the pairs are exactly
    rectified): 76 % of the box errors within 1 sigma, 95 % within 2 (measured)
    (a normal error: 68.3 / 95.4 %; a 0.1 px sigma floor would give 49 / 78 %)."""
    err, sig = measured["sigma"].T
    z = np.abs(err) / sig
    c1, c2 = float(np.mean(z <= 1)), float(np.mean(z <= 2))
    print(f"\nstereo sigma coverage on Middlebury: {len(z)} boxes, {c1:.1%} within 1 sigma, {c2:.1%} within 2")
    assert 0.60 <= c1 <= 0.80 and 0.90 <= c2 <= 0.98
