"""The simulator: determinism, ground truth checked against independent geometry, stereo,
training samples, the chessboard renderer and the sim:// source."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

import sim
from drivers.sim import SimSource
from edge.camera_model import CameraModel, MountPose
from edge.errors import CameraError
from edge.types import TruthObject
from sim.truth import _in_frame_fraction, _seen_box

ROOT = Path(__file__).resolve().parents[2]
W, H = 320, 240


@pytest.fixture(scope="module")
def cam() -> CameraModel:
    # the default sim camera at half resolution: same field of view and distortion, 4x fewer rays
    return CameraModel.from_yaml(ROOT / "config" / "sim_camera.yaml").scaled_to(W, H)


@pytest.fixture(scope="module")
def pinhole(cam) -> CameraModel:
    return CameraModel(cam.K, np.zeros(5), cam.image_size_wh)


MOUNTS = {"greenhouse": MountPose(z_m=0.9, pitch_deg=5.0), "warehouse": MountPose(z_m=0.7, pitch_deg=10.0)}


@pytest.fixture(scope="module")
def renders(cam):
    out = {}
    for kind in sim.SCENE_KINDS:
        for seed in (1, 2):
            scene = sim.make_scene(kind, seed, cam, MOUNTS[kind])
            out[kind, seed] = (scene, *scene.render(0.0, noise=False))
    return out


def _up_cam(mount: MountPose) -> np.ndarray:
    return mount.R_robot_cam.T @ np.array([0.0, 0.0, 1.0])


def _corners(t, mount: MountPose) -> np.ndarray:
    """Corners of a plate or cuboid rebuilt from its truth alone (vertical faces)."""
    c = np.array(t.centre_cam_m)
    n = np.array(t.normal_cam)
    up = _up_cam(mount)
    a = np.cross(up, n)
    a /= np.linalg.norm(a)
    w, h, depth = t.size_m
    face = [c + sa * w / 2 * a + sb * h / 2 * up for sa in (-1, 1) for sb in (-1, 1)]
    if t.shape == "plate":
        return np.array(face)
    return np.array(face + [p - n * depth for p in face])


def test_same_seed_same_frame_other_seed_differs(cam, renders):
    scene, img, truths = renders["warehouse", 1]
    again = sim.make_scene("warehouse", 1, cam, MOUNTS["warehouse"])
    img2, truths2 = again.render(0.0, noise=False)
    assert np.array_equal(img, img2)
    assert truths == truths2
    noisy_a, _ = scene.render(0.5, noise=True)
    noisy_b, _ = again.render(0.5, noise=True)
    assert np.array_equal(noisy_a, noisy_b)
    other, _ = sim.make_scene("warehouse", 2, cam, MOUNTS["warehouse"]).render(0.0, noise=False)
    assert np.mean(np.abs(other.astype(int) - img.astype(int))) > 5


@pytest.mark.parametrize("kind,classes", [("greenhouse", {"tomato"}), ("warehouse", {"box", "label"})])
def test_scene_has_its_objects(renders, kind, classes):
    seen = set()
    for seed in (1, 2):
        _, img, truths = renders[kind, seed]
        assert img.dtype == np.uint8 and img.shape == (H, W, 3)
        seen |= {t.class_name for t in truths if t.visible_fraction >= 0.3}
        for t in truths:
            assert t.class_id == sim.CLASS_IDS[t.class_name]
            assert 0.0 <= t.visible_fraction <= 1.0
    assert seen == classes


def test_tomatoes_are_in_range_and_some_are_hidden(renders):
    truths = [t for s in (1, 2) for t in renders["greenhouse", s][2]]
    ranges = [np.linalg.norm(t.centre_cam_m) for t in truths]
    assert min(ranges) >= 0.25 and max(ranges) <= 1.9
    assert all(0.06 <= t.size_m[0] <= 0.09 for t in truths)
    vis = np.array([t.visible_fraction for t in truths])
    assert np.any(vis < 0.9) and np.any(vis > 0.95)


@pytest.mark.parametrize("kind", sim.SCENE_KINDS)
def test_projected_centre_lies_in_box_and_robot_frame_matches(renders, cam, kind):
    for seed in (1, 2):
        scene, _, truths = renders[kind, seed]
        for t in truths:
            c = np.array(t.centre_cam_m)
            np.testing.assert_allclose(scene.mount.cam_to_robot(c), t.centre_robot_m, atol=1e-9)
            uv = cam.project(c[None])[0]
            if c[2] > 0.05 and cam.in_image(uv[None])[0]:
                x1, y1, x2, y2 = t.box_xyxy
                assert x1 - 1e-6 <= uv[0] <= x2 + 1e-6 and y1 - 1e-6 <= uv[1] <= y2 + 1e-6, t


def _sphere_raster_box(cam: CameraModel, centre: np.ndarray, r: float, box) -> tuple:
    """Pixel-centre bounding box of the rays (from pixel_to_ray) that hit the sphere."""
    x1, y1, x2, y2 = box
    us = np.arange(max(0, int(x1) - 3), min(W, int(x2) + 4))
    vs = np.arange(max(0, int(y1) - 3), min(H, int(y2) + 4))
    uu, vv = np.meshgrid(us, vs)
    rays = cam.pixel_to_ray(np.column_stack([uu.ravel(), vv.ravel()]).astype(float))
    along = rays @ centre
    miss2 = centre @ centre - along**2  # squared distance of the centre from each ray
    hit = (miss2 <= r * r) & (along > 0)
    if not hit.any():
        return None
    hu, hv = uu.ravel()[hit], vv.ravel()[hit]
    return hu.min(), hv.min(), hu.max(), hv.max()


def test_sphere_box_matches_independent_raster(renders, cam):
    checked = 0
    for seed in (1, 2):
        _, _, truths = renders["greenhouse", seed]
        for t in truths:
            x1, y1, x2, y2 = t.box_xyxy
            if not (x1 > 1 and y1 > 1 and x2 < W - 2 and y2 < H - 2):
                continue  # cut by the border: the clipped box is tested elsewhere
            got = _sphere_raster_box(cam, np.array(t.centre_cam_m), t.size_m[0] / 2, t.box_xyxy)
            assert got is not None
            u0, v0, u1, v1 = got
            # pixel centres inside the silhouette lie at most one pixel inside the analytic box
            # (plus the sagitta of a half-pixel row offset, 0.125 / radius_px)
            tol = 1.0 + 0.25 / max(1.0, x2 - x1) + 0.02
            assert x1 - 0.01 <= u0 <= x1 + tol and y1 - 0.01 <= v0 <= y1 + tol, (t.box_xyxy, got)
            assert x2 - tol <= u1 <= x2 + 0.01 and y2 - tol <= v1 <= y2 + 0.01, (t.box_xyxy, got)
            checked += 1
    assert checked >= 5


def test_cuboid_and_plate_boxes_are_exact_on_a_pinhole_camera(pinhole):
    scene = sim.make_scene("warehouse", 3, pinhole, MOUNTS["warehouse"])
    _, truths = scene.render(0.0, noise=False)
    checked = 0
    for t in truths:
        corners = _corners(t, scene.mount)
        if np.any(corners[:, 2] < 0.05):
            continue
        uv = pinhole.project(corners)
        if not np.all(pinhole.in_image(uv)):
            continue
        np.testing.assert_allclose(t.box_xyxy, [*uv.min(axis=0), *uv.max(axis=0)], atol=1e-6)
        checked += 1
    assert checked >= 5


def test_distorted_boxes_contain_corners_and_bulge_beyond_them(renders, cam):
    bulge = 0.0
    for seed in (1, 2):
        scene, _, truths = renders["warehouse", seed]
        for t in truths:
            corners = _corners(t, scene.mount)
            if np.any(corners[:, 2] < 0.05):
                continue
            uv = cam.project(corners)
            if not np.all(cam.in_image(uv)):
                continue
            x1, y1, x2, y2 = t.box_xyxy
            assert np.all(uv[:, 0] >= x1 - 1e-6) and np.all(uv[:, 0] <= x2 + 1e-6)
            assert np.all(uv[:, 1] >= y1 - 1e-6) and np.all(uv[:, 1] <= y2 + 1e-6)
            bulge = max(bulge, (x2 - x1) - np.ptp(uv[:, 0]), (y2 - y1) - np.ptp(uv[:, 1]))
    assert bulge > 0.05  # barrel distortion bends the edges outward of the corners' box


def test_contact_point_is_on_the_floor_below_the_front_face(renders):
    n = 0
    for seed in (1, 2):
        scene, _, truths = renders["warehouse", seed]
        for t in truths:
            if t.contact_cam_m is None:
                continue
            c_r = scene.mount.cam_to_robot(np.array(t.centre_cam_m))
            p_r = scene.mount.cam_to_robot(np.array(t.contact_cam_m))
            assert abs(p_r[2]) < 1e-9
            np.testing.assert_allclose(p_r[:2], c_r[:2], atol=1e-9)
            assert c_r[2] == pytest.approx(t.size_m[1] / 2, abs=1e-9)  # box standing on the floor
            n += 1
    assert n >= 2


def test_objects_move_closer_as_the_robot_drives(cam):
    scene = sim.make_scene("warehouse", 1, cam, MOUNTS["warehouse"], speed_mps=0.5)
    _, t0 = scene.render(0.0, noise=False)
    _, t1 = scene.render(1.0, noise=False)
    r0 = {t.centre_robot_m[1:]: t.centre_robot_m[0] for t in t0}
    moved = [r0[t.centre_robot_m[1:]] - t.centre_robot_m[0] for t in t1 if t.centre_robot_m[1:] in r0]
    assert moved and np.allclose(moved, 0.5, atol=1e-9)


def test_stereo_disparity_matches_depth_and_views(cam):
    scene = sim.make_scene("warehouse", 1, cam, MOUNTS["warehouse"])
    B = 0.08
    left, right, disp, truths = scene.render_stereo(B, noise=False)
    assert left.shape == right.shape == (H, W, 3) and disp.dtype == np.float32
    assert np.isfinite(disp).mean() > 0.5
    # a box's front-face centre: disparity there is f·B/Z of that point
    pin = CameraModel(cam.K, np.zeros(5), cam.image_size_wh)
    checked = 0
    for t in truths:
        if t.class_name != "box" or t.visible_fraction < 0.99:
            continue
        c = np.array(t.centre_cam_m)
        u, v = pin.project(c[None])[0]
        if not (2 < u < W - 3 and 2 < v < H - 3):
            continue
        assert disp[int(round(v)), int(round(u))] == pytest.approx(pin.fx * B / c[2], rel=0.05)
        checked += 1
    assert checked >= 1
    # left(u, v) is seen in the right view at u - d
    vv, uu = np.nonzero(np.isfinite(disp) & (disp > 1))
    ur = uu - disp[vv, uu]
    ok = ur >= 1
    vv, uu, ur = vv[ok], uu[ok], ur[ok]
    u0 = np.floor(ur).astype(int)
    frac = (ur - u0)[:, None]
    mapped = right[vv, u0] * (1 - frac) + right[vv, np.minimum(u0 + 1, W - 1)] * frac
    err = np.abs(mapped.astype(float) - left[vv, uu].astype(float)).mean()
    shuffled = np.abs(mapped.astype(float) - left[vv, np.clip(uu + 7, 0, W - 1)].astype(float)).mean()
    assert err < 0.5 * shuffled
    with pytest.raises(ValueError):
        scene.render_stereo(0.0)


def test_training_sample_follows_its_rule_and_is_deterministic():
    img, xyxy, cls = sim.training_sample(5, size_wh=(W, H))
    img2, xyxy2, cls2 = sim.training_sample(5, size_wh=(W, H))
    assert np.array_equal(img, img2) and np.array_equal(xyxy, xyxy2) and np.array_equal(cls, cls2)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    assert xyxy.dtype == np.float32 and xyxy.shape == (len(cls), 4)
    assert len(cls) > 0 and set(cls.tolist()) <= {0, 1, 2}
    area = (xyxy[:, 2] - xyxy[:, 0]) * (xyxy[:, 3] - xyxy[:, 1])
    assert np.all(area >= 30)
    assert np.all(xyxy[:, :2] >= -0.5) and np.all(xyxy[:, 2] <= W - 0.5) and np.all(xyxy[:, 3] <= H - 0.5)
    other, _, _ = sim.training_sample(6, size_wh=(W, H))
    assert not np.array_equal(img, other)


def test_training_sample_ignore_boxes_are_the_objects_left_out(monkeypatch):
    seen = {}
    render = sim.SimScene.render

    def spy(self, *a, **k):
        out = render(self, *a, **k)
        seen["truths"] = out[1]
        return out

    monkeypatch.setattr(sim.SimScene, "render", spy)
    n_ignored = 0
    for seed in range(8):
        img, xyxy, cls, ig_xyxy, ig_cls = sim.training_sample_with_ignore(seed, size_wh=(W, H))
        img2, xyxy2, cls2 = sim.training_sample(seed, size_wh=(W, H))
        assert np.array_equal(img, img2) and np.array_equal(xyxy, xyxy2) and np.array_equal(cls, cls2)
        in_view = [t for t in seen["truths"] if t.box_xyxy is not None]
        left = [t for t in in_view if not t.is_labelled()]
        assert len(xyxy) + len(ig_xyxy) == len(in_view)
        assert ig_xyxy.dtype == np.float32 and ig_xyxy.shape == (len(left), 4)
        np.testing.assert_array_equal(ig_xyxy, np.array([t.label_box_xyxy for t in left], np.float32).reshape(-1, 4))
        assert ig_cls.tolist() == [t.class_id for t in left]
        # each one fails the rule: barely seen, or too small
        for t, b in zip(left, ig_xyxy):
            w, h = b[2] - b[0], b[3] - b[1]
            assert t.seen_fraction < 0.3 or w * h < 30 or min(w, h) < 3
        n_ignored += len(left)
    assert n_ignored > 0


def _board_pose(tilt_deg: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    a = math.radians(tilt_deg)
    R = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    t = np.array([-0.1, -0.06, z])
    return R, t


@pytest.mark.parametrize("tilt_deg,z", [(0.0, 0.45), (30.0, 0.5), (-25.0, 0.5)])
def test_chessboard_corners_are_where_detection_finds_them(cam, tilt_deg, z):
    img, truth = sim.render_chessboard(cam, _board_pose(tilt_deg, z), (9, 6), 0.025)
    assert truth.shape == (54, 2)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    found, corners = cv2.findChessboardCorners(gray, (9, 6))
    assert found
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)).reshape(-1, 2)
    d = np.linalg.norm(corners[:, None] - truth[None], axis=2)
    err = d.min(axis=1)
    # cornerSubPix itself is biased by up to ~0.05-0.09 px on ideal X-junctions (pixel locking),
    # so the mean is the meaningful figure; the renderer is checked exactly below
    assert err.mean() < 0.1 and err.max() < 0.25, (err.mean(), err.max())
    assert len(set(d.argmin(axis=1).tolist())) == 54


def test_chessboard_raster_matches_brute_force_area_sampling(cam):
    R, t = _board_pose(30.0, 0.5)
    img, truth = sim.render_chessboard(cam, (R, t), (9, 6), 0.025, supersample=8, blur_sigma=0.0)
    ss = 8
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    for k in (0, 22, 53):
        u0, v0 = np.round(truth[k]).astype(int)
        U, V = np.meshgrid(np.arange(u0 - 4, u0 + 5), np.arange(v0 - 4, v0 + 5))
        acc = np.zeros(U.shape)
        for du in offs:
            for dv in offs:
                rays = cam.pixel_to_ray(np.column_stack([(U + du).ravel(), (V + dv).ravel()]).astype(float))
                s = (R[:, 2] @ t) / (rays @ R[:, 2])
                P = rays * s[:, None] - t
                X, Y = P @ R[:, 0] / 0.025, P @ R[:, 1] / 0.025
                acc += np.where((np.floor(X) + np.floor(Y)) % 2 == 1, 25.0, 235.0).reshape(U.shape)
        acc /= ss * ss
        assert np.abs(acc - img[v0 - 4:v0 + 5, u0 - 4:u0 + 5, 0]).max() <= 6.0


def test_project_outline_keeps_folded_points_outside(cam):
    # a point far off-axis (beyond where the distortion polynomial folds back) must not land
    # inside the image, and neither may a point behind the camera
    k = cam.dist
    r = np.linspace(0, 4, 4001)
    rd = r * (1 + k[0] * r**2 + k[1] * r**4 + k[4] * r**6)
    beyond = r > r[np.argmax(rd)]
    r_fold = r[beyond][np.argmin(np.abs(rd[beyond] - 0.4))]  # folds back to 0.4 of the image
    far = np.array([[r_fold, 0.0, 1.0], [0.0, -r_fold, 1.0], [0.2, 0.1, -1.0]])
    folded = cam.project(far[:2])
    assert np.any(cam.in_image(folded))  # what plain projection would do
    assert not np.any(cam.in_image(sim.project_outline(cam, far)))


@pytest.mark.parametrize("url,err", [
    ("sim://garden", "unknown scene"),
    ("sim://warehouse?colour=3", "unknown option"),
    ("sim://warehouse?fps=abc", "bad option"),
])
def test_sim_url_errors(cam, url, err):
    with pytest.raises(CameraError, match=err):
        SimSource(url, cam)


def test_sim_source_frames(cam):
    with SimSource("sim://greenhouse?seed=4&fps=0&stereo=0.06&loop=0&period=0.2", cam) as src:
        frames = []
        while (f := src.read(1.0)) is not None:
            frames.append(f)
        assert src.state == "ended"
    assert len(frames) == 3  # t = 0, 1/15, 2/15 s of a 0.2 s drive
    assert [f.seq for f in frames] == [0, 1, 2]
    assert all(f.right is not None and f.truth for f in frames)
    assert frames[0].t_mono_ns < frames[1].t_mono_ns < frames[2].t_mono_ns
    assert src.stats.dropped == 0
    src.close()  # idempotent


def test_make_scene_rejects_unknown_kind(cam):
    with pytest.raises(ValueError, match="unknown scene kind"):
        sim.make_scene("moon", 0, cam, MountPose())


def _sphere_front_z(camera: CameraModel, u: int, v: int, centre, radius: float) -> float:
    """Z of the first hit of pixel (u, v)'s ray on a sphere, solved by hand: |t·d - c| = r."""
    d = camera.pixel_to_ray(np.array([[float(u), float(v)]]))[0]
    d = d / np.linalg.norm(d)
    c = np.asarray(centre, float)
    b = float(d @ c)
    disc = b * b - float(c @ c) + radius * radius
    assert disc > 0, "the ray through the silhouette centre must hit the sphere"
    return (b - math.sqrt(disc)) * float(d[2])


@pytest.mark.parametrize("kind", sim.SCENE_KINDS)
def test_sim_depth_at_sphere_centres_is_the_front_surface_z(cam, kind):
    with SimSource(f"sim://{kind}?seed=1&fps=0&depth=1&loop=0&period=0.07&noise=0", cam) as src:
        frame = src.read(5.0)
    assert frame.depth_m is not None
    assert frame.depth_m.dtype == np.float32 and frame.depth_m.shape == (H, W)
    checked = 0
    for t in frame.truth:
        if t.shape != "sphere" or t.visible_fraction < 0.99 or t.box_xyxy is None:
            continue
        x0, y0, x1, y1 = t.box_xyxy
        if x0 < 1 or y0 < 1 or x1 > W - 2 or y1 > H - 2:
            continue  # cut by the image border: the box centre is not the silhouette centre
        u, v = int(round((x0 + x1) / 2)), int(round((y0 + y1) / 2))
        want = _sphere_front_z(cam, u, v, t.centre_cam_m, t.size_m[0] / 2)
        assert float(frame.depth_m[v, u]) == pytest.approx(want, rel=1e-4)
        assert want < t.centre_cam_m[2]  # the front surface, not the centre
        checked += 1
    if kind == "greenhouse":
        assert checked >= 1  # tomatoes are spheres
    # the depth image is the image's: the same frame without depth is the same picture
    with SimSource(f"sim://{kind}?seed=1&fps=0&loop=0&period=0.07&noise=0", cam) as plain:
        assert np.array_equal(plain.read(5.0).image, frame.image)


def test_sim_depth_is_nan_where_nothing_is_hit_and_the_floor_z_is_its_plane(cam):
    mount = MountPose(z_m=1.0, pitch_deg=0.0)  # level: the top half sees over the floor
    scene = sim.make_scene("warehouse", 3, cam, mount)
    _, depth, _ = scene.render_depth(0.0, noise=False)
    rays = sim.camera_rays(cam)
    assert np.isnan(depth[0]).mean() > 0.5  # the top row looks over everything
    assert np.all(rays[np.isnan(depth)][:, 1] < 0)  # only rays above the horizon miss
    assert np.isfinite(depth[H // 2 + 2:]).all()  # every ray below it meets the floor or an object
    # floor pixels of the bottom row: the level camera 1 m up sees the floor at Z = h·fy/(v - cy)
    # on a pinhole camera; with distortion, use the pixel's own ray: Z = h / (ray_y / ray_z)
    v = H - 1
    for u in (W // 4, W // 2, 3 * W // 4):
        d = cam.pixel_to_ray(np.array([[float(u), float(v)]]))[0]
        z_floor = 1.0 / (d[1] / d[2])
        got = float(depth[v, u])
        assert got <= z_floor * (1 + 1e-4)  # the floor, or something standing on it in front
        if got > 0.98 * z_floor:
            assert got == pytest.approx(z_floor, rel=1e-4)


def test_sim_stereo_depth_is_the_left_views_z(cam):
    with SimSource("sim://warehouse?seed=2&fps=0&stereo=0.06&depth=1&loop=0&period=0.07&noise=0", cam) as src:
        f = src.read(5.0)
    scene = sim.make_scene("warehouse", 2, cam, sim.default_mount("warehouse"))
    _, _, disp, _ = scene.render_stereo(0.06, 0.0, noise=False)
    ok = np.isfinite(disp)
    assert ok.mean() > 0.5 and np.array_equal(ok, np.isfinite(f.depth_m))
    np.testing.assert_allclose(f.depth_m[ok], cam.fx * 0.06 / disp[ok], rtol=1e-5)


def test_in_frame_fraction_of_outlines_cut_by_the_border():
    w, h = 640, 480
    phi = np.linspace(0, 2 * np.pi, 721)[:-1]
    circle = np.column_stack([np.cos(phi), np.sin(phi)]) * 20.0
    # centred on the right pixel edge (x = w - 0.5): half of the disc is inside
    assert _in_frame_fraction(circle + (w - 0.5, 240), (w, h)) == pytest.approx(0.5, abs=1e-3)
    assert _in_frame_fraction(circle + (320, 240), (w, h)) == pytest.approx(1.0, abs=1e-9)
    # a 10 x 10 square with 3 px of its width inside the left edge (x = -0.5)
    sq = np.array([[-7.5, 100], [2.5, 100], [2.5, 110], [-7.5, 110]], float)
    assert _in_frame_fraction(sq, (w, h)) == pytest.approx(0.3, abs=1e-6)
    # the corner: a quarter of the disc
    assert _in_frame_fraction(circle + (-0.5, -0.5), (w, h)) == pytest.approx(0.25, abs=1e-3)


def test_objects_cut_by_the_border_report_it_and_slivers_are_not_labelled(renders, cam):
    w, h = cam.image_size_wh
    inside = cut = 0
    for (scene, _img, truths) in renders.values():
        for t in truths:
            x1, y1, x2, y2 = t.box_xyxy
            at_border = x1 <= -0.49 or y1 <= -0.49 or x2 >= w - 0.51 or y2 >= h - 0.51
            if at_border:
                cut += 1
                assert t.in_frame_fraction < 1.0
            else:
                inside += 1
                assert t.in_frame_fraction == pytest.approx(1.0, abs=1e-6)
            sx1, sy1, sx2, sy2 = t.label_box_xyxy
            assert t.is_labelled() == (t.visible_fraction * t.in_frame_fraction >= 0.3
                                       and (sx2 - sx1) * (sy2 - sy1) >= 30 and min(sx2 - sx1, sy2 - sy1) >= 3)
    assert inside > 10 and cut > 3
    # a tomato of which a 4 px sliver shows is no label, however unoccluded it is
    sliver = TruthObject("tomato", 0, "sphere", (0.065,) * 3, (0, 0, 1.0), (1.0, 0, 0), (w - 4.5, 40.0, w - 0.5, 66.0),
                             visible_fraction=1.0, in_frame_fraction=0.1)
    assert not sliver.is_labelled()


def test_seen_box_keeps_the_outline_where_seen_and_cuts_where_hidden():
    ids = np.full((60, 80), -1, np.int32)
    box = (10.3, 20.6, 30.2, 40.4)  # pixel centres 11..30 x 21..40 lie inside
    ids[21:41, 11:31] = 3
    assert _seen_box(box, ids, 3) == box  # unoccluded: the analytic outline, exact
    ids[21:41, 24:31] = 7  # a nearer object hides columns 24..30
    ids[21:26, 11:24] = 7  # and rows 21..25
    assert _seen_box(box, ids, 3) == pytest.approx((10.3, 25.5, 23.5, 40.4))
    ids[ids == 3] = 7
    assert _seen_box(box, ids, 3) is None  # nothing of it seen


def test_seen_boxes_of_scenes_lie_in_the_outline_box_and_equal_it_when_all_is_seen(renders, cam):
    w, h = cam.image_size_wh
    cut = 0
    for (scene, _img, truths) in renders.values():
        for t in truths:
            if t.seen_box_xyxy is None:
                assert t.visible_fraction == 0.0
                continue
            b, s = np.array(t.box_xyxy), np.array(t.seen_box_xyxy)
            assert (s[:2] >= b[:2] - 1e-9).all() and (s[2:] <= b[2:] + 1e-9).all()
            assert (s[2:] > s[:2]).all()
            if t.visible_fraction == 1.0 and t.in_frame_fraction == 1.0:
                np.testing.assert_allclose(s, b, atol=1e-9)
            elif t.visible_fraction < 0.7 and t.shape != "sphere":
                cut += int(np.abs(s - b).max() > 2.0)
    assert cut >= 3  # half-hidden boxes and plates get a smaller box


def test_ean13_symbol_follows_the_standard() -> None:
    # GS1's worked example 400638133393 -> check digit 1; first digit 4 -> parity LGLLGG
    assert sim.ean13_check_digit("400638133393") == "1"
    mods = sim.ean13_modules("4006381333931")
    assert len(mods) == 95 and mods[:3] == "101" and mods[45:50] == "01010" and mods[-3:] == "101"
    digit = [mods[3 + 7 * i:10 + 7 * i] for i in range(6)] + [mods[50 + 7 * i:57 + 7 * i] for i in range(6)]
    assert digit[0] == "0001101"    # 0 in L code
    assert digit[1] == "0100111"    # 0 in G code (parity G at the second place)
    assert digit[6] == "1000010"    # 3 in R code
    assert digit[11] == "1100110"   # 1 in R code
    with pytest.raises(ValueError):
        sim.ean13_modules("123")


def test_warehouse_labels_are_the_printed_code_region(cam) -> None:
    """Real barcode and QR labels are annotated as the code (bars and digits, or the QR), not the
    sticker around it: each clearly seen label's box holds dark ink and light paper in about
    equal shares, and every sticker is larger than the code on it."""
    checked = 0
    full = CameraModel.from_yaml(ROOT / "config" / "sim_camera.yaml")  # labels are small: full size
    for seed in range(1, 9):
        scene = sim.make_scene("warehouse", seed, full, sim.default_mount("warehouse"))
        image, truths = scene.render()
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float64)
        for t in truths:
            if t.class_name != "label" or not t.is_labelled() or t.box_xyxy is None:
                continue
            x1, y1, x2, y2 = t.label_box_xyxy
            if min(x2 - x1, y2 - y1) < 10 or t.visible_fraction < 0.95:
                continue
            inner = grey[int(y1) + 2:int(y2) - 1, int(x1) + 2:int(x2) - 1]
            lo, hi = np.percentile(inner, [10, 90])
            assert hi - lo > 40, f"seed {seed}: a label box without printed contrast"
            dark = np.mean(inner < (lo + hi) / 2)
            assert 0.2 < dark < 0.8, f"seed {seed}: ink share {dark:.2f} is not a code's"
            checked += 1
    assert checked >= 3


def test_turned_labels_scene_places_six_upright_labels_turned_within_the_limit(cam):
    mount = MountPose(z_m=1.0, pitch_deg=0.0)
    turns, seen = [], 0
    for seed in range(6):
        scene = sim.turned_labels_scene(seed, cam, mount, turn_max_deg=50.0, dist_m=(0.6, 1.2))
        image, truths = scene.render(0.0)
        labels = [t for t in truths if t.class_name == "label"]
        assert len(labels) == 6 and image.shape[:2] == (cam.image_size_wh[1], cam.image_size_wh[0])
        for t in labels:
            centre = np.array(t.centre_cam_m)
            r = float(np.linalg.norm(centre))
            # the camera is 1 m up and the rows 0.18 r above and below it, so the range is the
            # horizontal distance times up to sqrt(1 + 0.18^2); the code sits up to 3 cm off its
            # sticker's centre
            assert 0.6 - 0.03 <= r <= 1.2 * math.hypot(1.0, 0.18) + 0.03
            normal = np.array(t.normal_cam)
            assert abs(normal[1]) < 1e-9  # upright: the normal is level (camera y is down, camera level)
            # the turn from facing the camera, measured in the level plane
            flat = np.array([centre[0], 0.0, centre[2]])
            turns.append(math.degrees(math.acos(min(1.0, float(-normal @ flat) / np.linalg.norm(flat)))))
            seen += t.box_xyxy is not None and t.seen_fraction > 0.95
    # (seen from the code's centre rather than the sticker's: within a degree or two of the draw)
    assert max(turns) <= 52.0 and max(turns) > 35.0 and min(turns) < 15.0
    assert seen >= 30  # nearly all of the 36 in view and whole
