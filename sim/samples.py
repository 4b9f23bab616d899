"""Synthetic training samples: one random scene, camera, mount and image quality per seed, with the
boxes of the labelling rule (``edge.types.truth_to_gt``) and its ignore boxes."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.types import truth_to_gt
from sim.rays import valid_radius
from sim.scenes import SCENE_KINDS, make_scene
from sim.truth import CLASS_IDS

_TRAIN_POOL = 16


@lru_cache(maxsize=64)
def _training_camera(index: int, size_wh: tuple[int, int]) -> CameraModel:
    rng = np.random.default_rng([77, index])
    w, h = size_wh
    for _ in range(20):
        hfov = rng.uniform(55, 90)
        k1 = -rng.uniform(0.02, 0.4)
        k2 = rng.uniform(0.5, 1.2) * k1 * k1 + rng.uniform(0.0, 0.05)
        p = rng.normal(0, 0.0015, 2)
        k3 = rng.uniform(-0.01, 0.01)
        cam = CameraModel.from_fov(w, h, hfov, [k1, k2, p[0], p[1], k3])
        K = cam.K.copy()
        K[0, 2] += rng.normal(0, 0.01 * w)
        K[1, 2] += rng.normal(0, 0.01 * h)
        K[1, 1] *= 1 + rng.normal(0, 0.003)
        cam = CameraModel(K, cam.dist, (w, h))
        corner_r = float(np.max(np.linalg.norm(cam.undistort_normalized(
            np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64)), axis=1)))
        if corner_r < valid_radius(cam) * 0.95:
            return cam
    return CameraModel.from_fov(w, h, 70, [-0.1, 0.02, 0, 0, 0])


def training_sample(seed: int, size_wh: tuple[int, int] = (640, 480)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One random synthetic training image with its boxes: (BGR uint8 image, xyxy (N, 4) float32,
    class_id (N,) int64; tomato 0, label 1, box 2). See :func:`training_sample_with_ignore`."""
    image, xyxy, cls, _, _ = training_sample_with_ignore(seed, size_wh)
    return image, xyxy, cls


def training_sample_with_ignore(
    seed: int, size_wh: tuple[int, int] = (640, 480),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One random synthetic training image: (BGR uint8 image, xyxy (N, 4) float32, class_id (N,)
    int64, ignore_xyxy (M, 4) float32, ignore_class_id (M,) int64); tomato 0, label 1, box 2.
    Ignore boxes are the objects in view that the labelling rule leaves out (``label_box_xyxy``):
    present in the image, but neither to be found nor a false positive when found.

    The scene kind, the camera (one of 16 cameras per image size: 55-90 deg horizontal field of
    view, k1 from -0.02 to -0.4, small tangential terms, principal point jitter), the mount
    (height, pitch, yaw), light, blur, noise and JPEG quality are all drawn from ``seed``.
    Labelling rule (``TruthObject.is_labelled``): an object is labelled when at least 30 % of
    it is seen (``seen_fraction``: not hidden by nearer objects, not outside the image) and its
    box, clipped to the image, has an area of at least 30 px² and both sides at least 3 px.
    """
    rng = np.random.default_rng([int(seed), 99])
    kind = SCENE_KINDS[int(rng.integers(0, 2))]
    cam = _training_camera(int(rng.integers(0, _TRAIN_POOL)), (int(size_wh[0]), int(size_wh[1])))
    if kind == "greenhouse":
        mount = MountPose(z_m=float(rng.uniform(0.4, 1.5)), pitch_deg=float(rng.uniform(-15, 20)),
                          roll_deg=float(rng.normal(0, 2)), yaw_deg=float(rng.normal(0, 5)))
    else:
        mount = MountPose(z_m=float(rng.uniform(0.2, 1.3)), pitch_deg=float(rng.uniform(-5, 25)),
                          roll_deg=float(rng.normal(0, 2)), yaw_deg=float(rng.normal(0, 5)))
    opts = {"blur_sigma": float(rng.choice([0.0, rng.uniform(0.3, 1.6)])),
            "noise_sigma": float(rng.uniform(0.5, 7.0)),
            "jpeg_quality": int(rng.choice([0, int(rng.integers(35, 96))]))}
    scene = make_scene(kind, int(rng.integers(0, 2**31)), cam, mount, **opts)
    image, truths = scene.render(t_s=float(rng.uniform(0, 5)), noise=True)
    names = sorted(CLASS_IDS, key=CLASS_IDS.__getitem__)
    return (image, *truth_to_gt(truths, names))
