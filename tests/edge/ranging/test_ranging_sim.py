"""The mono methods against the simulator's ground truth (the sim package), on its exact boxes
through a strongly distorted lens."""

from __future__ import annotations

import numpy as np
import pytest
import ranging_truth as rt

from edge.camera_model import MountPose
from edge.ranging import GroundPlaneRanger, KnownSizeRanger, ObjectShape

sim = pytest.importorskip("sim", reason="the sim package is not importable")

GREENHOUSE_MOUNT = MountPose(z_m=0.9, pitch_deg=5.0)
WAREHOUSE_MOUNT = MountPose(z_m=1.0, pitch_deg=15.0)


def _truths(kind: str, mount: MountPose, seeds):
    camera = rt.distorted()
    out = []
    for seed in seeds:
        _, truths = sim.make_scene(kind, seed, camera, mount).render(noise=False)
        out += [t for t in truths if t.box_xyxy is not None and rt.inside(np.array(t.box_xyxy), 2.0)]
    return camera, out


@pytest.fixture(scope="module")
def greenhouse():
    return _truths("greenhouse", GREENHOUSE_MOUNT, seeds=(0, 1, 2, 3))


@pytest.fixture(scope="module")
def warehouse():
    return _truths("warehouse", WAREHOUSE_MOUNT, seeds=(0, 1, 2))


def _rel(xyz, truth) -> float:
    truth = np.asarray(truth, dtype=float)
    return float(np.linalg.norm(np.asarray(xyz) - truth) / np.linalg.norm(truth))


def test_known_size_tomatoes_exact(greenhouse):
    camera, truths = greenhouse
    tomatoes = [t for t in truths if t.shape == "sphere"]
    assert len(tomatoes) >= 20, "test set-up: expected tomatoes fully in view"
    errors = [
        _rel(KnownSizeRanger(camera, ObjectShape("sphere", t.size_m[0])).estimate(np.array(t.box_xyxy)).xyz_cam_m,
             t.centre_cam_m)
        for t in tomatoes
    ]
    # the simulator samples each silhouette with 360 points; that is all that is left
    assert max(errors) < 5e-4


def test_ground_plane_boxes_on_the_floor(warehouse):
    camera, truths = warehouse
    on_floor = [t for t in truths if t.contact_cam_m is not None and t.shape == "cuboid"]
    assert len(on_floor) >= 5, "test set-up: expected boxes standing on the floor"
    point = GroundPlaneRanger(camera, WAREHOUSE_MOUNT)
    contact_err, centre_err = [], []
    for t in on_floor:
        box = np.array(t.box_xyxy)
        res = point.estimate(box)
        assert res.ok, res.status
        contact_err.append(abs(res.range_m - np.linalg.norm(t.contact_cam_m)) / np.linalg.norm(t.contact_cam_m))
        shaped = GroundPlaneRanger(camera, WAREHOUSE_MOUNT, ObjectShape("cuboid", *t.size_m)).estimate(box)
        centre_err.append(_rel(shaped.xyz_cam_m, t.centre_cam_m))
    # The simulator's boxes are turned up to ±0.5 rad away from facing the robot, so their lowest
    # image point is a near corner, not the front face's bottom centre: a few per cent remain.
    assert np.median(contact_err) < 0.03 and max(contact_err) < 0.08
    assert np.median(centre_err) < 0.03 and max(centre_err) < 0.08


def test_known_size_labels_and_boxes(warehouse):
    camera, truths = warehouse
    errors = {"plate": [], "cuboid": []}
    for t in truths:
        if t.shape not in errors:
            continue
        w, h, d = t.size_m
        shape = ObjectShape(t.shape, w, h, d if t.shape == "cuboid" else None)
        res = KnownSizeRanger(camera, shape, WAREHOUSE_MOUNT).estimate(np.array(t.box_xyxy))
        assert res.ok, res.status
        errors[t.shape].append(abs(res.range_m - np.linalg.norm(t.centre_cam_m)) / np.linalg.norm(t.centre_cam_m))
    assert len(errors["plate"]) >= 10 and len(errors["cuboid"]) >= 10, "test set-up: expected labels and boxes"
    # Their orientation is not known to the ranger (it assumes they face the robot); the error
    # grows with the turn, so only a bound on the typical case holds.
    assert np.median(errors["plate"]) < 0.05
    assert np.median(errors["cuboid"]) < 0.08
