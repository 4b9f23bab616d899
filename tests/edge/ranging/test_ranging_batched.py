"""The fast paths: the numpy lens model against OpenCV, ``estimate_many`` against ``estimate``
box by box, and exactness of the batched fit for perfect boxes anywhere in a k1 = -0.3 frame."""

from __future__ import annotations

import numpy as np
import pytest
import ranging_truth as rt

from edge.camera_model import CameraModel
from edge.ranging import FusedRanger, GroundPlaneRanger, KnownSizeRanger, ObjectShape, RowCurve, RowCurveRanger
from edge.ranging.base import Lens, estimate_boxes
from edge.types import RangeResult

DISTS = {
    "k1k2p1p2k3": [-0.3, 0.1, 0.0008, -0.0005, 0.01],
    "rational": [-0.25, 0.08, 0.001, 0.0005, 0.0, 0.05, 0.01, 0.002],
    "thin_prism": [-0.2, 0.05, 0.0, 0.001, 0.0, 0.0, 0.0, 0.0, 0.002, -0.001, 0.001, 0.0005],
    "tilted": [-0.2, 0.05, 0.0, 0.001, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.01, -0.005],
}


@pytest.mark.parametrize("name", list(DISTS))
def test_lens_matches_opencv(name):
    camera = CameraModel(rt.K, np.array(DISTS[name]), (rt.W, rt.H))
    lens = Lens(camera)
    rng = np.random.default_rng(0)
    uv = rng.uniform([0.0, 0.0], [rt.W - 1.0, rt.H - 1.0], size=(200, 2))
    xy = camera.undistort_normalized(uv)
    assert np.all(np.isfinite(xy)), "test set-up: the lens must be invertible over the image"
    pts = np.column_stack([xy, np.ones(len(xy))]) * rng.uniform(0.5, 5.0, size=(len(xy), 1))
    u, v = lens.project(pts[:, 0], pts[:, 1], pts[:, 2])
    np.testing.assert_allclose(np.column_stack([u, v]), camera.project(pts), atol=1e-9)
    x, y = lens.undistort(uv[:, 0].reshape(20, 10), uv[:, 1].reshape(20, 10))  # any array shape
    np.testing.assert_allclose(np.column_stack([x.ravel(), y.ravel()]), xy, atol=1e-11)


def test_lens_jacobian_matches_finite_differences():
    lens = Lens(CameraModel(rt.K, np.array(DISTS["thin_prism"]), (rt.W, rt.H)))
    x, y = np.array([-0.5, 0.1, 0.6]), np.array([0.4, -0.3, 0.5])
    _, _, a, b, c, d = lens.distort(x, y, jacobian=True)
    eps = 1e-6
    du_dx = [(p - m) / (2 * eps) for p, m in zip(lens.distort(x + eps, y), lens.distort(x - eps, y))]
    du_dy = [(p - m) / (2 * eps) for p, m in zip(lens.distort(x, y + eps), lens.distort(x, y - eps))]
    np.testing.assert_allclose(np.stack([a, c, b, d]), np.stack([*du_dx, *du_dy]), rtol=1e-6)


# ----- estimate_many is estimate, box by box ------------------------------------------------------
def _same(a: RangeResult, b: RangeResult) -> None:
    assert (a.method, a.status) == (b.method, b.status)
    if a.ok:
        np.testing.assert_allclose(a.xyz_cam_m, b.xyz_cam_m, rtol=1e-9, atol=1e-12)
        assert a.sigma_m == pytest.approx(b.sigma_m, rel=1e-6)


def _mixed_boxes(camera, mount):
    """Perfect boxes in view, one cut by the left border, one too small, one empty, one NaN."""
    boxes = []
    for u, v in ((320, 300), (60, 400), (590, 420), (200, 350)):
        centre = camera.pixel_to_ray(np.array([[u, v]], dtype=float))[0] * 2.0
        boxes.append(rt.box_of(camera, rt.sphere_outline(centre, 0.1, 4000)))
    boxes.append(np.array([-0.5, 300.0, 40.0, 360.0]))
    boxes.append(np.array([300.0, 300.0, 301.0, 360.0]))
    boxes.append(np.array([300.0, 300.0, 290.0, 360.0]))
    boxes.append(np.array([np.nan, 300.0, 320.0, 360.0]))
    return np.array(boxes)


def _rangers(camera, mount):
    curve = RowCurve("poly3", (3.0, -0.005, 0.0, 0.0), (100.0, 470.0), 0.01)
    return {
        "known_size sphere": KnownSizeRanger(camera, ObjectShape("sphere", 0.2), mount),
        "known_size plate": KnownSizeRanger(camera, ObjectShape("plate", 0.2, 0.2), mount),
        "known_size cuboid width only": KnownSizeRanger(camera, ObjectShape("cuboid", 0.2, None, 0.1), mount),
        "ground_plane point": GroundPlaneRanger(camera, mount),
        "ground_plane sphere": GroundPlaneRanger(camera, mount, ObjectShape("sphere", 0.2)),
        "ground_plane cuboid": GroundPlaneRanger(camera, mount, ObjectShape("cuboid", 0.2, 0.2, 0.2)),
        "row_curve": RowCurveRanger(camera, mount, curve, centre_height_m=0.1),
        "fused": FusedRanger([KnownSizeRanger(camera, ObjectShape("sphere", 0.2), mount),
                              GroundPlaneRanger(camera, mount, ObjectShape("sphere", 0.2))]),
    }


@pytest.mark.parametrize("name", list(_rangers(rt.distorted(), rt.TILTED_MOUNT)))
def test_estimate_many_is_estimate_box_by_box(name):
    camera, mount = rt.distorted(), rt.TILTED_MOUNT
    ranger = _rangers(camera, mount)[name]
    boxes = _mixed_boxes(camera, mount)
    many = ranger.estimate_many(boxes)
    assert len(many) == len(boxes)
    for box, res in zip(boxes, many):
        _same(res, ranger.estimate(box))
    assert sum(r.ok for r in many) >= 3, "test set-up: most perfect boxes should range"
    assert ranger.estimate_many(np.zeros((0, 4))) == []


def test_estimate_boxes_falls_back_to_estimate():
    class OneByOne:
        method = "fake"
        estimate_many = None

        def estimate(self, box_xyxy, frame=None):
            return RangeResult("fake", "ok", (0.0, 0.0, float(box_xyxy[2])), 0.1)

    out = estimate_boxes(OneByOne(), [[0, 0, 1, 1], [0, 0, 5, 5]])
    assert [r.xyz_cam_m[2] for r in out] == [1.0, 5.0]


# ----- exactness of the batched fit ----------------------------------------------------------------
def _truth(kind, camera, mount, centre):
    if kind == "sphere":
        return rt.box_of(camera, rt.sphere_outline(centre, 0.06))
    depth = 0.12 if kind == "cuboid" else 0.0
    pts = rt.upright_box_points_robot(mount.cam_to_robot(centre), 0.16, 0.10, depth)
    return rt.box_of(camera, mount.robot_to_cam(pts))


@pytest.mark.parametrize("kind, shape", [
    ("sphere", ObjectShape("sphere", 0.12)),
    ("plate", ObjectShape("plate", 0.16, 0.10)),
    ("cuboid", ObjectShape("cuboid", 0.16, 0.10, 0.12)),
])
def test_batched_perfect_boxes_are_exact_at_any_position_and_distance(kind, shape):
    camera, mount = rt.distorted(), rt.TILTED_MOUNT
    rng = np.random.default_rng(5)
    centres, boxes = [], []
    while len(boxes) < 16:
        uv = rng.uniform([25.0, 25.0], [rt.W - 25.0, rt.H - 25.0])
        centre = camera.pixel_to_ray(uv[None, :])[0] * rng.uniform(0.5, 4.0)
        box = _truth(kind, camera, mount, centre)
        if rt.inside(box):
            centres.append(centre)
            boxes.append(box)
    results = KnownSizeRanger(camera, shape, mount).estimate_many(np.array(boxes))
    errors = [np.linalg.norm(np.array(r.xyz_cam_m) - c) / np.linalg.norm(c) for r, c in zip(results, centres)]
    assert max(errors) < 1e-6
