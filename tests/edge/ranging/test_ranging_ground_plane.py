"""ground_plane against hand geometry, distortion, shapes resting on the floor, and failures."""

from __future__ import annotations

import math

import numpy as np
import pytest
import ranging_truth as rt

from edge.camera_model import MountPose
from edge.ranging import GroundPlaneRanger, ObjectShape

H_M, PITCH_DEG = 1.0, 30.0
MOUNT = MountPose(z_m=H_M, pitch_deg=PITCH_DEG)


def _box_above(u: float, v: float, half_w: float = 10.0, tall: float = 30.0) -> np.ndarray:
    return np.array([u - half_w, v - tall, u + half_w, v])


@pytest.mark.parametrize("forward_m", [1.2, 2.0, 3.5, 8.0])
def test_hand_geometry_on_axis(forward_m):
    # Camera 1 m up, pitched 30 deg down; a floor point straight ahead at x lies atan(1/x) below
    # the horizon, i.e. atan(1/x) - 30 deg below the optical axis: row cy + f·tan(that angle).
    below_axis = math.atan2(H_M, forward_m) - math.radians(PITCH_DEG)
    v = rt.CY + rt.F_PX * math.tan(below_axis)
    res = GroundPlaneRanger(rt.pinhole(), MOUNT).estimate(_box_above(rt.CX, v))
    assert res.ok
    slant = math.hypot(forward_m, H_M)
    assert res.range_m == pytest.approx(slant, rel=1e-9)
    # in the camera frame: along the axis slant·cos, below it (camera y down) slant·sin
    np.testing.assert_allclose(res.xyz_cam_m, (0.0, slant * math.sin(below_axis), slant * math.cos(below_axis)), atol=1e-9)


@pytest.mark.parametrize("xy_robot", [(1.5, 0.0), (2.0, 0.9), (3.0, -1.4), (1.6, -0.7), (6.0, 2.0)])
def test_floor_points_through_a_distorted_tilted_lens(xy_robot):
    camera, mount = rt.distorted(), rt.TILTED_MOUNT
    floor_cam = mount.robot_to_cam(np.array([*xy_robot, 0.0]))
    u, v = camera.project(floor_cam[None, :])[0]
    assert 5 < u < rt.W - 5 and 5 < v < rt.H - 5, "test set-up: the point must be in view"
    res = GroundPlaneRanger(camera, mount).estimate(_box_above(u, v))
    assert res.ok
    np.testing.assert_allclose(res.xyz_cam_m, floor_cam, atol=1e-7)


def test_sigma_hand_formula():
    # R = h/sin(phi), phi = pitch + atan((v - cy)/f) the angle below the horizon;
    # dR/dv = -h·cos(phi)/sin(phi)^2 · (1/f)/(1 + ((v-cy)/f)^2); dR/dpitch = -h·cos(phi)/sin(phi)^2.
    v = rt.CY + 40.0
    phi = math.radians(PITCH_DEG) + math.atan(40.0 / rt.F_PX)
    dr_dphi = H_M * math.cos(phi) / math.sin(phi) ** 2
    dr_dv = dr_dphi / rt.F_PX / (1 + (40.0 / rt.F_PX) ** 2)
    box = _box_above(rt.CX, v)
    quiet = {"roll_sigma_deg": 0.0, "height_sigma_m": 0.0}
    only_px = GroundPlaneRanger(rt.pinhole(), MOUNT, sigma_px=1.5, pitch_sigma_deg=0.0, **quiet).estimate(box)
    assert only_px.sigma_m == pytest.approx(dr_dv * 1.5, rel=1e-4)
    # the pitch term is the range at pitch +-0.5 deg: (R(phi - s) - R(phi + s))/2, about dR/dphi·s
    both = GroundPlaneRanger(rt.pinhole(), MOUNT, sigma_px=1.5, pitch_sigma_deg=0.5, **quiet).estimate(box)
    s = math.radians(0.5)
    pitch_term = (H_M / math.sin(phi - s) - H_M / math.sin(phi + s)) / 2
    assert pitch_term == pytest.approx(dr_dphi * s, rel=0.01)
    assert both.sigma_m == pytest.approx(math.hypot(dr_dv * 1.5, pitch_term), rel=1e-4)


def test_sigma_grows_with_distance():
    r = GroundPlaneRanger(rt.pinhole(), MountPose(z_m=0.5, pitch_deg=5.0))
    sig = [r.estimate(_box_above(rt.CX, v)).sigma_m for v in (460.0, 380.0, 300.0, 250.0)]
    assert sig == sorted(sig) and sig[-1] > 10 * sig[0]


@pytest.mark.parametrize("v, status", [
    (140.0, "above_horizon"),  # the horizon is at cy - f·tan(10 deg) = 151.3
    (151.6, "above_horizon"),  # just below the horizon: meets the floor beyond 50 m
    (200.0, "ok"),
    (479.0, "box_at_border"),  # bottom edge on the image's last row: contact not visible
])
def test_horizon_and_border(v, status):
    res = GroundPlaneRanger(rt.pinhole(), MountPose(z_m=1.0, pitch_deg=10.0)).estimate(_box_above(rt.CX, v, tall=20))
    assert res.status == status
    assert (res.xyz_cam_m is None) == (status != "ok")


def _resting_sphere(camera, mount, xy_robot, radius):
    centre = mount.robot_to_cam(np.array([*xy_robot, radius]))
    return centre, rt.box_of(camera, rt.sphere_outline(centre, radius))


@pytest.mark.parametrize("xy_robot", [(1.4, 0.0), (2.0, 0.8), (2.5, -1.0), (1.6, 0.6), (4.0, 1.6)])
def test_sphere_on_floor_exact_with_shape(xy_robot):
    camera, mount = rt.distorted(), rt.TILTED_MOUNT
    centre, box = _resting_sphere(camera, mount, xy_robot, 0.1)
    assert rt.inside(box)
    res = GroundPlaneRanger(camera, mount, ObjectShape("sphere", 0.2)).estimate(box)
    assert res.ok
    assert np.linalg.norm(np.array(res.xyz_cam_m) - centre) / np.linalg.norm(centre) < 1e-4


@pytest.mark.parametrize("xy_robot", [(1.5, 0.0), (2.2, 0.7), (3.0, -0.9), (1.3, -0.5)])
def test_cuboid_on_floor_exact_with_shape(xy_robot):
    camera, mount = rt.distorted(), rt.TILTED_MOUNT
    w, h, d = 0.4, 0.3, 0.35
    centre_robot = np.array([*xy_robot, h / 2])
    box = rt.box_of(camera, mount.robot_to_cam(rt.upright_box_points_robot(centre_robot, w, h, d)))
    assert rt.inside(box)
    res = GroundPlaneRanger(camera, mount, ObjectShape("cuboid", w, h, d)).estimate(box)
    assert res.ok
    centre = mount.robot_to_cam(centre_robot)
    assert np.linalg.norm(np.array(res.xyz_cam_m) - centre) / np.linalg.norm(centre) < 1e-4


@pytest.mark.parametrize("distance_m, radius_m", [(1.5, 0.1), (3.0, 0.1), (2.0, 0.3)])
def test_sphere_without_shape_has_the_grazing_ray_bias(distance_m, radius_m):
    # Without the shape, the silhouette's lowest point is taken as the contact. On the axis of a
    # pinhole camera (height h), that is the lower tangent ray from the camera to the circle of
    # centre (D, r): angle below horizontal atan2(h - r, D) + asin(r / L), L = |centre|; it meets
    # the floor at h / tan(angle), short of D.
    camera = rt.pinhole()
    centre, box = _resting_sphere(camera, MOUNT, (distance_m, 0.0), radius_m)
    L = math.hypot(distance_m, H_M - radius_m)
    hit_x = H_M / math.tan(math.atan2(H_M - radius_m, distance_m) + math.asin(radius_m / L))
    res = GroundPlaneRanger(camera, MOUNT).estimate(box)
    assert res.range_m == pytest.approx(math.hypot(hit_x, H_M), rel=1e-6)
    assert hit_x < distance_m
    # with the size known (but not the whole shape: nothing to fit) the point is lifted by r
    lifted = GroundPlaneRanger(camera, MOUNT, ObjectShape("plate", None, 2 * radius_m)).estimate(box)
    np.testing.assert_allclose(
        np.array(lifted.xyz_cam_m) - np.array(res.xyz_cam_m), MOUNT.floor_in_cam()[0] * radius_m, atol=1e-12
    )


def test_needs_the_camera_above_the_floor():
    with pytest.raises(ValueError, match="z_m"):
        GroundPlaneRanger(rt.pinhole(), MountPose(z_m=0.0))
