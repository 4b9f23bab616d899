"""Inverse-variance fusion and build_ranger from config entries."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import ranging_truth as rt
import yaml

from edge.camera_model import MountPose
from edge.errors import ConfigError
from edge.ranging import (
    FusedRanger,
    GroundPlaneRanger,
    KnownSizeRanger,
    RowCurveRanger,
    build_ranger,
    fuse_results,
)
from edge.types import FLAG_METHODS_DISAGREE, RangeResult

MOUNT = MountPose(z_m=1.0, pitch_deg=15.0)


class FixedRanger:
    """A fake ranger returning a fixed result, passed in through the constructor."""

    def __init__(self, result: RangeResult) -> None:
        self.method = result.method
        self.result = result
        self.calls = 0

    def estimate(self, box_xyxy, frame=None) -> RangeResult:
        self.calls += 1
        return self.result


def test_inverse_variance_weights():
    # weights 1/0.1² = 100 and 1/0.2² = 25: z = (100·2.0 + 25·2.3)/125 = 2.06, sigma = 1/sqrt(125)
    a = RangeResult("known_size", "ok", (0.1, 0.0, 2.0), 0.1)
    b = RangeResult("ground_plane", "ok", (0.2, 0.5, 2.3), 0.2)
    fused = FusedRanger([FixedRanger(a), FixedRanger(b)]).estimate(np.array([0.0, 0, 10, 10]))
    assert (fused.method, fused.status) == ("fused", "ok")
    np.testing.assert_allclose(fused.xyz_cam_m, (0.12, 0.1, 2.06), atol=1e-12)
    assert fused.sigma_m == pytest.approx(1 / math.sqrt(125))


class _Const:
    def __init__(self, method, result):
        self.method, self.result = method, result

    def estimate(self, box_xyxy, frame=None):
        return self.result

    def estimate_many(self, boxes_xyxy, frame=None):
        return [self.result for _ in boxes_xyxy]


def test_a_members_fallback_supersedes_the_other_members_estimate_of_the_same_box():
    # pnp found no corners and ranged the box as a turned plate, by known_size's geometry: the
    # same four box edges as the known_size member's facing plate, not a second measurement
    facing = RangeResult("known_size", "ok", (0.0, 0.0, 2.4), 0.1)
    turned = RangeResult("known_size", "ok", (0.0, 0.0, 2.0), 0.15)
    gp = RangeResult("ground_plane", "ok", (0.0, 0.0, 2.1), 0.2)
    box = np.array([0.0, 0, 10, 10])
    fused = FusedRanger([_Const("known_size", facing), _Const("pnp", turned)])
    assert fused.estimate(box) == fuse_results([turned]) == dataclasses.replace(turned, method="fused", sigma_frame_m=0.15)
    assert fused.estimate_many(box[None]) == [fused.estimate(box)]
    # with corners, pnp's own result is a second measurement and both count
    corners = RangeResult("pnp", "ok", (0.0, 0.0, 2.0), 0.1)
    both = FusedRanger([_Const("known_size", facing), _Const("pnp", corners)]).estimate(box)
    assert both.sigma_m == pytest.approx(0.1 / math.sqrt(2)) and both.xyz_cam_m[2] == pytest.approx(2.2)
    # a third method is fused with what is left
    three = FusedRanger([_Const("known_size", facing), _Const("pnp", turned), _Const("ground_plane", gp)]).estimate(box)
    assert three == fuse_results([turned, gp])


def test_a_fallback_to_another_members_method_counts_once():
    # pnp found no quad and ranged by known_size: the same estimate as the known_size member's,
    # so the fused sigma is that one sigma, not 1/sqrt(2) of it.
    ks = RangeResult("known_size", "ok", (0.1, 0.0, 2.0), 0.1)
    fallback = RangeResult("known_size", "ok", (0.1, 0.0, 2.0), 0.1)
    gp = RangeResult("ground_plane", "ok", (0.1, 0.0, 2.3), 0.2)
    assert fuse_results([ks, fallback]).sigma_m == pytest.approx(0.1)
    both = fuse_results([ks, fallback, gp])  # weights 100 and 25, as above
    assert both.sigma_m == pytest.approx(1 / math.sqrt(125))
    assert both.xyz_cam_m[2] == pytest.approx(2.06)
    # two members of one method with different estimates are two estimates
    other = RangeResult("known_size", "ok", (0.1, 0.0, 2.1), 0.1)
    assert fuse_results([ks, other]).sigma_m == pytest.approx(0.1 / math.sqrt(2))


def test_failed_members_are_left_out():
    ok = RangeResult("row_curve", "ok", (0.0, 0.3, 1.7), 0.05)
    fused = fuse_results([RangeResult.fail("known_size", "box_at_border"), ok])
    assert (fused.method, fused.xyz_cam_m, fused.sigma_m) == ("fused", ok.xyz_cam_m, ok.sigma_m)


@pytest.mark.parametrize("statuses, expected", [
    (("box_at_border", "box_at_border"), "box_at_border"),
    (("box_at_border", "above_horizon"), "known_size:box_at_border,ground_plane:above_horizon"),
])
def test_all_failed(statuses, expected):
    results = [RangeResult.fail(m, s) for m, s in zip(("known_size", "ground_plane"), statuses)]
    fused = fuse_results(results)
    assert (fused.ok, fused.status, fused.method) == (False, expected, "fused")


def test_fused_real_rangers_agree_on_a_resting_sphere():
    # known_size and ground_plane report the same point (the centre), so fusing is meaningful
    camera = rt.distorted()
    centre = MOUNT.robot_to_cam(np.array([2.0, 0.4, 0.1]))
    box = rt.box_of(camera, rt.sphere_outline(centre, 0.1))
    entry = rt.Entry(method=("known_size", "ground_plane"), width_m=0.2, shape="sphere")
    ranger = build_ranger(entry, camera, MOUNT)
    each = ranger.estimate_each(box)
    fused = ranger.estimate(box)
    for r in (*each, fused):
        np.testing.assert_allclose(r.xyz_cam_m, centre, atol=1e-5)
    assert fused.sigma_m < min(r.sigma_m for r in each)


CURVE = {"model": "poly3", "coeffs": [3.0, -0.005, 0.0, 0.0], "valid_rows": [100.0, 470.0], "rms_m": 0.01}


@pytest.mark.parametrize("entry, kind", [
    (rt.Entry(method="known_size", width_m=0.3, height_m=0.2), KnownSizeRanger),
    (rt.Entry(method=("ground_plane",)), GroundPlaneRanger),
    (rt.Entry(method="row_curve", row_curve=CURVE), RowCurveRanger),
    (rt.Entry(method=("known_size", "ground_plane"), width_m=0.07, shape="sphere"), FusedRanger),
])
def test_build_ranger_picks_the_method(entry, kind):
    assert isinstance(build_ranger(entry, rt.pinhole(), MOUNT), kind)


def test_build_ranger_reads_a_curve_file(tmp_path):
    path = tmp_path / "row_curve.yaml"
    path.write_text(yaml.safe_dump(CURVE))
    r = build_ranger(rt.Entry(method="row_curve", curve_file=path), rt.pinhole(), MOUNT)
    assert r.curve.coeffs == (3.0, -0.005, 0.0, 0.0)


@pytest.mark.parametrize("entry, match", [
    (rt.Entry(method="known_size"), "width_m"),
    (rt.Entry(method="row_curve"), "curve_file"),
    (rt.Entry(method="stereo"), "needs camera.stereo"),
    (rt.Entry(method="pnp", width_m=0.1), "pnp needs a plate"),
    (rt.Entry(method="planar"), "not available"),
    (rt.Entry(method=(), width_m=0.2), "at least one"),
    (rt.Entry(method="known_size", width_m=-0.2), "positive"),
])
def test_build_ranger_errors(entry, match):
    with pytest.raises(ConfigError, match=match):
        build_ranger(entry, rt.pinhole(), MOUNT)


def test_build_ranger_from_the_config_entry():
    # the real config model (pydantic) has the same attributes
    config = pytest.importorskip("edge.config")
    entry = config.RangingEntry.model_validate(
        {"method": ["known_size", "row_curve"], "shape": "cuboid", "width_m": 0.4, "height_m": 0.3,
         "depth_m": 0.3, "row_curve": CURVE, "sigma_px": 1.5}
    )
    ranger = build_ranger(entry, rt.pinhole(), MOUNT)
    assert isinstance(ranger, FusedRanger)
    ks, rc = ranger.rangers
    assert (ks.shape.shape, ks.shape.depth_m, ks.sigma_px) == ("cuboid", 0.3, 1.5)
    assert rc.curve.coeffs == (3.0, -0.005, 0.0, 0.0) and rc.centre_height_m == 0.15


@pytest.mark.parametrize("entry", [
    rt.Entry(method="known_size", width_m=0.3),
    rt.Entry(method="ground_plane"),
    rt.Entry(method="row_curve", row_curve=CURVE),
    rt.Entry(method=("known_size", "ground_plane"), width_m=0.3),
])
def test_every_built_ranger_is_a_ranger(entry):
    from edge.ranging import Ranger

    ranger = build_ranger(entry, rt.pinhole(), MOUNT)
    assert isinstance(ranger, Ranger)
    assert ranger.method in ("known_size", "ground_plane", "row_curve", "fused")


def test_results_that_disagree_keep_the_most_reliable_flagged_with_a_wider_sigma():
    # known_size: 2.0 m +- 0.05; ground_plane on a shelf box: 4.0 m +- 0.3 -> 2.0 m apart, the
    # combined sigma is sqrt(0.05² + 0.3²) = 0.304 m: 6.6 sigmas, more than the 3 allowed
    a = RangeResult("known_size", "ok", (0.0, 0.0, 2.0), 0.05)
    b = RangeResult("ground_plane", "ok", (0.0, 0.0, 4.0), 0.3)
    fused = fuse_results([a, b])
    # kept: the smaller sigma's point; sigma widened so the other lies at 2 sigma: hypot(0.05, 2.0/2)
    assert (fused.ok, fused.status, fused.xyz_cam_m) == (True, "ok", (0.0, 0.0, 2.0))
    assert fused.sigma_m == pytest.approx(math.hypot(0.05, 1.0)) and fused.flags == FLAG_METHODS_DISAGREE
    # 0.9 m apart with the same sigmas: 2.96 sigmas, consistent -> averaged, no flag
    c = RangeResult("ground_plane", "ok", (0.0, 0.0, 2.9), 0.3)
    w1, w2 = 1 / 0.05**2, 1 / 0.3**2
    got = fuse_results([a, c])
    assert got.ok and got.flags == 0 and got.xyz_cam_m[2] == pytest.approx((w1 * 2.0 + w2 * 2.9) / (w1 + w2))
    assert got.sigma_m == pytest.approx(1 / math.sqrt(w1 + w2))


def test_the_results_that_agree_with_each_other_outvote_a_more_confident_outlier():
    # two methods at 3.0 and 3.05 m (+-0.1) agree; a third says 2.0 m +- 0.02 (sure, but alone):
    # the pair is kept (inverse-variance mean 3.025 m, sigma 0.1/sqrt(2)), widened by the outlier
    a = RangeResult("known_size", "ok", (0.0, 0.0, 3.0), 0.1)
    b = RangeResult("stereo", "ok", (0.0, 0.0, 3.05), 0.1)
    odd = RangeResult("ground_plane", "ok", (0.0, 0.0, 2.0), 0.02)
    got = fuse_results([a, odd, b])
    assert got.ok and got.flags == FLAG_METHODS_DISAGREE
    assert got.xyz_cam_m[2] == pytest.approx(3.025)
    assert got.sigma_m == pytest.approx(math.hypot(0.1 / math.sqrt(2), 1.025 / 2))

