"""ROI stereo on simulated greenhouse pairs (6 cm baseline, 640x480, 70 degree lens): tomato
centre range against the simulator's truth (sphere centre, like known_size reports); and, with a
small independent renderer, single spheres whose outline is blurred alike in both views."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.camera_model import CameraModel
from edge.ranging.outline import ObjectShape
from edge.ranging.stereo import StereoRanger
from edge.types import Frame
from sim import default_mount, make_scene

BASELINE_M = 0.06
SEEDS = (0, 1, 2, 3, 4, 5)


@pytest.fixture(scope="module")
def tomato_errors():
    cam = CameraModel.from_fov(640, 480, 70.0)
    ranger = StereoRanger(cam, BASELINE_M, shape=ObjectShape("sphere", width_m=0.075))
    rows = []
    for seed in SEEDS:
        scene = make_scene("greenhouse", seed, cam, default_mount("greenhouse"))
        left, right, _, truths = scene.render_stereo(BASELINE_M)
        frame = Frame(left, 0, seed, right=right)
        for t in truths:
            if t.class_name != "tomato" or t.box_xyxy is None or t.visible_fraction < 0.7:
                continue
            true_range = float(np.linalg.norm(t.centre_cam_m))
            if not 0.3 <= true_range <= 1.5:
                continue
            res = ranger.estimate(np.array(t.box_xyxy), frame)
            rows.append((true_range, res.range_m / true_range - 1.0 if res.ok else np.nan, res.status))
    return rows


def _figures(rows):
    rel = np.array([r[1] for r in rows])
    ok = np.isfinite(rel)
    return rel, ok, float(np.median(np.abs(rel[ok])))


def test_tomato_centre_range_regression_guard(tomato_errors):
    rel, ok, med = _figures(tomato_errors)
    print(f"\n{rel.size} tomatoes at 0.3-1.5 m, {ok.mean():.0%} ranged: median |range error| {med:.2%}, "
          f"signed {np.median(rel[ok]):+.2%}, 90th percentile {np.percentile(np.abs(rel[ok]), 90):.2%}")
    assert ok.mean() >= 0.85
    assert abs(float(np.median(rel[ok]))) <= 0.005  # no steady pull towards far or near


def test_tomato_centre_range_within_one_percent(tomato_errors):
    rel, _, med = _figures(tomato_errors)
    assert rel.size >= 60
    assert med <= 0.01


def test_failures_are_border_or_no_disparity(tomato_errors):
    assert {r[2] for r in tomato_errors if not np.isfinite(r[1])} <= {"box_at_border", "no_valid_disparity"}


# ---- an outline blurred alike in both views must not pull the range (independent renderer) ----
def _sphere_scene_bgr(u: np.ndarray, v: np.ndarray, cam: CameraModel, origin_x_m: float, centre_m,
                      radius_m: float, bg_z_m: float) -> np.ndarray:
    """Colour (0..255) seen through image points (u, v): a red Lambertian sphere in front of a
    green-textured plane at depth bg_z_m, the camera at (origin_x_m, 0, 0)."""
    d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.array([origin_x_m, 0.0, 0.0])
    oc = np.asarray(centre_m) - o
    b = d @ oc
    disc = b * b - (oc @ oc - radius_m**2)
    hit = disc > 0
    t = np.where(hit, b - np.sqrt(np.where(hit, disc, 0.0)), 0.0)
    n = (o + d * t[..., None] - np.asarray(centre_m)) / radius_m
    light = np.array([-0.4, -0.6, -0.7]) / np.linalg.norm([-0.4, -0.6, -0.7])
    shade = 0.35 + 0.65 * np.clip(n @ light, 0.0, None)
    tb = bg_z_m / d[..., 2]
    bx, by = origin_x_m + d[..., 0] * tb, d[..., 1] * tb
    tex = 0.5 + 0.25 * np.sin(bx * 97.0) * np.cos(by * 131.0) + 0.2 * np.sin((bx + 2 * by) * 41.0)
    return 255.0 * np.where(hit[..., None], shade[..., None] * np.array([0.10, 0.12, 0.85]),
                            tex[..., None] * np.array([0.35, 0.75, 0.30]))


def _render_sphere_view(cam: CameraModel, origin_x_m: float, centre_m, radius_m: float, bg_z_m: float,
                        blur_sigma_px: float, box_xyxy: np.ndarray) -> np.ndarray:
    """The view, area-sampled like a sensor (4x4 per pixel within 12 px of the sphere's box in
    this view, which lies left of the left view's box by at most the disparity) and blurred."""
    w, h = cam.image_size_wh
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    img = _sphere_scene_bgr(u, v, cam, origin_x_m, centre_m, radius_m, bg_z_m)
    shift = cam.fx * origin_x_m / centre_m[2]
    x0, x1 = max(int(box_xyxy[0] - shift) - 12, 0), min(int(box_xyxy[2]) + 13, w)
    y0, y1 = max(int(box_xyxy[1]) - 12, 0), min(int(box_xyxy[3]) + 13, h)
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    vs = v[y0:y1, x0:x1, None, None] + sub[None, None, :, None]
    us = u[y0:y1, x0:x1, None, None] + sub[None, None, None, :]
    vs, us = np.broadcast_arrays(vs, us)
    img[y0:y1, x0:x1] = _sphere_scene_bgr(us, vs, cam, origin_x_m, centre_m, radius_m, bg_z_m).mean(axis=(2, 3))
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur_sigma_px)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _sphere_box(cam: CameraModel, centre_m, radius_m: float) -> np.ndarray:
    """The tight box of the sphere's outline (the tangent-cone circle), projected."""
    c = np.asarray(centre_m, dtype=np.float64)
    dist = np.linalg.norm(c)
    ring_c = c * (1 - radius_m**2 / dist**2)
    rho = radius_m * np.sqrt(dist**2 - radius_m**2) / dist
    e1 = np.cross(c, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(c / dist, e1)
    a = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    pts = ring_c + rho * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)
    uv = cam.project(pts)
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


SPHERES = (  # (centre in the left camera frame m, radius m)
    ((-0.12, 0.05, 0.55), 0.040),
    ((0.10, -0.08, 0.80), 0.035),
    ((0.25, 0.10, 1.10), 0.045),
    ((0.30, -0.10, 0.70), 0.030),
)


@pytest.mark.parametrize("blur_sigma_px", [0.0, 0.8])
def test_sphere_centre_unpulled_by_its_outline(blur_sigma_px):
    # Each camera sees the far-side limb more obliquely, so near the outline the same surface
    # points lie nearer the silhouette in one view than in the other; sampling across an outline
    # (interpolation, area sampling, blur) then blends more background into one view's samples
    # and a disc-only match reads the fruit 0.5-1.5 % too far.
    cam = CameraModel.from_fov(640, 480, 70.0)
    rel = []
    for centre_m, radius_m in SPHERES:
        box = _sphere_box(cam, centre_m, radius_m)
        left = _render_sphere_view(cam, 0.0, centre_m, radius_m, 2.5, blur_sigma_px, box)
        right = _render_sphere_view(cam, BASELINE_M, centre_m, radius_m, 2.5, blur_sigma_px, box)
        ranger = StereoRanger(cam, BASELINE_M, shape=ObjectShape("sphere", width_m=2 * radius_m))
        res = ranger.estimate(box, Frame(left, 0, 0, right=right))
        assert res.ok, res.status
        rel.append(res.range_m / float(np.linalg.norm(centre_m)) - 1.0)
    rel = np.array(rel)
    print(f"\nblur {blur_sigma_px} px: centre range errors {np.round(rel * 100, 2)} %")
    assert abs(float(np.median(rel))) <= 0.003
    assert np.max(np.abs(rel)) <= 0.0075


def test_fused_with_known_size_stereo_searches_its_window_and_misses_the_leaves_in_front():
    # tomatoes at 0.3-2.5 m at least 30 % visible, many behind leaves and stems: the nearest
    # cluster in the box is often the occluder; known_size's range +-3 sigma keeps it out of the
    # search (8 cm baseline, as the example rig)
    from edge.config import parse_config
    from edge.ranging import StereoContext, build_ranger

    b = 0.083
    cam = CameraModel.from_fov(640, 480, 70.0)
    cfg = parse_config({"camera": {"stereo": {"rectified": True, "baseline_m": b}},
                        "ranging": {"tomato": {"method": ["stereo", "known_size"], "shape": "sphere", "width_m": 0.075,
                                               "size_sigma_rel": 0.115}}}, base_dir=".")
    fused = build_ranger(cfg.ranging["tomato"], cam, default_mount("greenhouse"), stereo=StereoContext(cfg.camera.stereo, b))
    (stereo,) = [r for r in fused.rangers if r.method == "stereo"]
    alone = StereoRanger(cam, b, shape=ObjectShape("sphere", width_m=0.075))
    gross = {"fused's stereo": [], "stereo alone": []}
    for seed in range(8):
        scene = make_scene("greenhouse", seed, cam, default_mount("greenhouse"))
        left, right, _, truths = scene.render_stereo(b)
        frame = Frame(left, 0, seed, right=right)
        for t in truths:
            r = float(np.linalg.norm(t.centre_cam_m))
            if t.class_name != "tomato" or t.box_xyxy is None or t.visible_fraction < 0.3 or not 0.3 <= r <= 2.5:
                continue
            for name, ranger in (("fused's stereo", stereo), ("stereo alone", alone)):
                res = ranger.estimate(np.array(t.box_xyxy), frame)
                if res.ok:
                    gross[name].append(abs(res.range_m / r - 1) > 0.2)
    share = {k: float(np.mean(v)) for k, v in gross.items()}
    assert len(gross["fused's stereo"]) >= 150
    assert share["fused's stereo"] <= 0.04 and share["fused's stereo"] <= 0.5 * share["stereo alone"], share


@pytest.mark.parametrize("prior_sigma_rel", [0.05, 0.2, 0.4])
def test_a_wide_prior_leaves_the_window_to_the_coarse_pass_not_too_near(prior_sigma_rel):
    # A known-size prior as unsure as 20 % or 40 % (a cut box, a class of varied sizes) spans more
    # disparities than the search: the coarse pass finds the object, nothing is `too_near`
    from edge.types import RangeResult

    class Prior:
        method = "known_size"

        def estimate(self, box, frame):
            z = float(np.linalg.norm(centre_m))
            return RangeResult("known_size", "ok", tuple(np.asarray(centre_m) * 1.0), prior_sigma_rel * z)

    cam = CameraModel.from_fov(640, 480, 70.0)
    centre_m, radius_m = (0.05, 0.02, 0.40), 0.04  # disparity about 69 px of the 128 searched
    box = _sphere_box(cam, centre_m, radius_m)
    left = _render_sphere_view(cam, 0.0, centre_m, radius_m, 2.5, 0.0, box)
    right = _render_sphere_view(cam, BASELINE_M, centre_m, radius_m, 2.5, 0.0, box)
    ranger = StereoRanger(cam, BASELINE_M, shape=ObjectShape("sphere", width_m=2 * radius_m), prior=Prior())
    res = ranger.estimate(box, Frame(left, 0, 0, right=right))
    assert res.ok, res.status
    assert res.range_m == pytest.approx(float(np.linalg.norm(centre_m)), rel=0.01)
