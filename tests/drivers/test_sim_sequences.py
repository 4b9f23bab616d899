"""Sequences of a moving robot (sim.sequences): the truth of every frame against independent
geometry (the distance driven, the disturbances seen in the floor contacts, projections), and a
smoke run of benchmarks/tracking_accuracy.py."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from edge.camera_model import CameraModel
from sim.sequences import MOTIONS, N_WAVES, Sequence

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cam() -> CameraModel:
    return CameraModel.from_yaml(ROOT / "config" / "sim_camera.yaml").scaled_to(320, 240)


def _by_id(frame):
    return {t.object_id: t for t in frame.truths}


def test_static_objects_move_back_by_the_distance_driven(cam):
    seq = Sequence("agv", 3, 12, cam, vibration_deg=0.0, slope_deg=0.0)
    lo, hi = MOTIONS["agv"].speed_mps
    frames = list(seq.frames())
    checked = 0
    for a, b in zip(frames, frames[1:]):
        dt = b.t_s - a.t_s
        v_mid = seq.speed_at((a.t_s + b.t_s) / 2)
        assert lo <= v_mid <= hi
        assert b.pose.x_m - a.pose.x_m == pytest.approx(v_mid * dt, rel=1e-4)
        ta, tb = _by_id(a), _by_id(b)
        for oid in set(ta) & set(tb):
            pa, pb = np.array(ta[oid].centre_robot_m), np.array(tb[oid].centre_robot_m)
            if ta[oid].class_name != "box" or ta[oid].in_frame_fraction < 1 or tb[oid].in_frame_fraction < 1:
                continue  # a crate's reference point is its face toward the camera, the same face here
            # level robot, straight path: x shrinks by the distance, y and z stay
            assert pa[0] - pb[0] == pytest.approx(v_mid * dt, rel=1e-4, abs=1e-6)
            assert pb[1:] == pytest.approx(pa[1:], abs=1e-9)
            checked += 1
    assert checked >= 20


def test_the_disturbance_is_what_the_floor_contacts_show(cam):
    """The floor plane fitted through the crates' floor contacts (camera frame) is the one the
    recorded pose puts there: its normal and the camera's height above it."""
    seq = Sequence("agv", 1, 60, cam)
    mount = seq.mount
    fitted = 0
    for i in range(0, 60, 6):
        f = seq.frame(i)
        pts = np.array([t.contact_cam_m for t in f.truths if t.contact_cam_m is not None])
        if len(pts) < 3:
            continue
        centre = pts.mean(axis=0)
        normal = np.linalg.svd(pts - centre)[2][2]
        p = f.pose
        R_wr = Rotation.from_euler("ZYX", [p.yaw_deg, p.pitch_deg, p.roll_deg], degrees=True).as_matrix()
        up_cam = mount.R_robot_cam.T @ R_wr.T @ np.array([0.0, 0, 1])
        normal = normal if normal @ up_cam > 0 else -normal
        assert normal == pytest.approx(up_cam, abs=1e-6)
        cam_height = (R_wr @ mount.t_robot_m + np.array([p.x_m, p.y_m, p.z_m]))[2]
        assert -float(normal @ centre) == pytest.approx(cam_height, abs=1e-6)
        # and the disturbance is really there: the floor is not where the nominal mount has it
        n0, _ = mount.floor_in_cam()
        assert math.degrees(math.acos(min(1.0, float(n0 @ normal)))) > 0.01
        fitted += 1
    assert fitted >= 5


@pytest.mark.parametrize("motion", ["agv", "harvester"])
def test_vibration_and_slope_stay_in_their_spread(cam, motion):
    m = MOTIONS[motion]
    seq = Sequence(motion, 5, 300, cam)
    poses = [seq.pose(seq.t_of(i)) for i in range(300)]
    bound = math.sqrt(2 * N_WAVES)  # the sum of the K sinusoids' amplitudes, in standard deviations
    for key, sigma in (("vibration_pitch_deg", m.vibration_deg), ("vibration_roll_deg", m.vibration_deg)):
        v = np.array([getattr(p, key) for p in poses])
        assert np.abs(v).max() <= bound * sigma
        assert 0.6 * sigma <= v.std() <= 1.4 * sigma, key
        # smooth: no step larger than the fastest wave allows in one frame
        assert np.abs(np.diff(v)).max() <= bound * sigma * 2 * math.pi * m.vibration_hz[1] / m.fps
    slope = np.array([p.slope_pitch_deg for p in poses])
    assert np.abs(slope).max() <= bound * m.slope_deg * 1.001
    assert np.array([p.pitch_deg for p in poses]) == pytest.approx(
        np.array([p.vibration_pitch_deg + p.slope_pitch_deg for p in poses]))


@pytest.mark.parametrize("motion", ["agv", "harvester"])
def test_truth_boxes_hold_the_projected_centres(cam, motion):
    seq = Sequence(motion, 2, 40, cam)
    n = 0
    classes = set()
    for i in (0, 20, 39):
        for t in seq.frame(i).truths:
            classes.add(t.class_name)
            if t.in_frame_fraction < 1:
                continue
            u, v = cam.project(np.array([t.centre_cam_m]))[0]
            x1, y1, x2, y2 = t.box_xyxy
            assert x1 <= u <= x2 and y1 <= v <= y2, t
            assert t.centre_robot_m == pytest.approx(tuple(seq.mount.cam_to_robot(np.array(t.centre_cam_m))))
            n += 1
    assert n >= 10
    assert classes == ({"box", "label"} if motion == "agv" else {"tomato"})


def test_sequences_are_deterministic_per_seed(cam):
    a = Sequence("harvester", 4, 10, cam).frame(7)
    b = Sequence("harvester", 4, 10, cam).frame(7)
    c = Sequence("harvester", 5, 10, cam).frame(7)
    assert a.truths == b.truths and a.pose == b.pose
    assert a.pose != c.pose
    img = Sequence("agv", 4, 10, cam).frame(3, image=True).image
    assert img.shape == (240, 320, 3) and img.std() > 5


def _benchmark():
    name = "tracking_accuracy"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / "tracking_accuracy.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod  # its dataclasses look their module up there
        spec.loader.exec_module(mod)
    return sys.modules[name]


def test_oracle_detector_jitters_cuts_and_drops(cam):
    bench = _benchmark()
    truths = Sequence("agv", 0, 1, cam).frame(0).truths
    labelled = {t.object_id: t for t in truths if t.is_labelled()}
    assert len(labelled) >= 5
    exact, oids = bench.OracleDetector(0, 0.0, 0.0, 0.0, bench.NAMES).detect(truths, cam.image_size_wh)
    assert sorted(oids) == sorted(labelled)
    for box, oid in zip(exact.xyxy, oids):
        assert box == pytest.approx(np.float32(labelled[oid].label_box_xyxy))
    cut, oids = bench.OracleDetector(0, 0.0, 1.0, 0.0, bench.NAMES).detect(truths, cam.image_size_wh)
    for box, oid in zip(cut.xyxy, oids):
        x1, y1, x2, y2 = labelled[oid].label_box_xyxy
        kept = (box[2] - box[0]) * (box[3] - box[1]) / ((x2 - x1) * (y2 - y1))
        assert 0.39 <= kept <= 0.71
    assert np.all(cut.confidence < 0.5)
    none, _ = bench.OracleDetector(0, 0.0, 0.0, 1.0, bench.NAMES).detect(truths, cam.image_size_wh)
    assert len(none) == 0


def test_persistent_rms_is_the_rms_of_each_objects_mean_error():
    bench = _benchmark()
    # object 1 is always 1 m off (persistent), object 2 alternates +-2 m (averages out)
    assert bench._persistent_rms({1: [1.0, 1.0, 1.0], 2: [2.0, -2.0]}) == pytest.approx(np.sqrt(3 / 5))
    rng = np.random.default_rng(0)
    noise = {k: list(rng.normal(0.0, 1.0, 400)) for k in range(5)}
    assert bench._persistent_rms(noise) < 0.1  # frame-to-frame noise leaves about 1/sqrt(400)
    biased = {k: [b] * 7 for k, b in enumerate((0.3, -0.5, 0.2))}
    assert bench._persistent_rms(biased) == pytest.approx(np.sqrt(np.mean(np.square([0.3, -0.5, 0.2]))))
    assert bench._persistent_rms({}) is None


def test_running_mean_rms_averages_each_objects_errors_so_far():
    bench = _benchmark()
    # object 1: errors 2, 0, 1 -> running means 2, 1, 1; object 2: -3 -> -3
    assert bench._running_mean_rms({1: [2.0, 0.0, 1.0], 2: [-3.0]}) == pytest.approx(np.sqrt((4 + 1 + 1 + 9) / 4))
    # a persistent error stays whole; noise shrinks as 1 / sqrt(frames so far), not to zero
    assert bench._running_mean_rms({1: [0.5] * 10}) == pytest.approx(0.5)
    rng = np.random.default_rng(0)
    noise = {k: list(rng.normal(0.0, 1.0, 100)) for k in range(1000)}
    expected = np.sqrt(np.mean(1.0 / np.arange(1, 101)))  # E[mean of n]^2 = 1 / n
    assert bench._running_mean_rms(noise) == pytest.approx(expected, rel=0.1)
    assert bench._running_mean_rms({}) is None


def test_benchmark_smoke(capsys):
    bench = _benchmark()
    assert bench.main(["--scenes", "agv", "--seeds", "0", "--frames", "4"]) == 0
    out = capsys.readouterr().out
    rows = {tuple(line.split()[:2]): line.split()[2:] for line in out.splitlines() if line.startswith(("box", "label"))}
    assert set(rows) >= {("box", "known_size"), ("box", "ground_plane"), ("box", "fused"), ("label", "known_size")}
    assert all(float(cells[0]) > 0 for cells in rows.values())  # n raw ranges


def test_sim_source_motion_option_drives_the_sequence(cam):
    from drivers.sim import SimSource
    from drivers.sim_url import MOTION_SCENES

    assert MOTION_SCENES == {name: m.scene for name, m in MOTIONS.items()}
    with SimSource("sim://warehouse?motion=agv&seed=3&fps=0&loop=0&period=0.14&noise=0", cam) as src:
        frames = []
        while (f := src.read(5.0)) is not None:
            frames.append(f)
    assert len(frames) == 3  # t = 0, 1/15, 2/15 s
    seq = Sequence("agv", 3, 3, cam, noise=False)
    for f in frames:
        want = seq.frame(f.seq, image=True)
        assert f.truth == want.truths
        assert np.array_equal(f.image, want.image)
    assert frames[0].truth != frames[2].truth  # the robot moved


def test_sim_source_motion_must_fit_the_scene(cam):
    from drivers.sim import SimSource
    from edge.errors import CameraError

    with pytest.raises(CameraError, match="motion 'agv' is not a motion of this scene"):
        SimSource("sim://greenhouse?motion=agv", cam)
    with pytest.raises(CameraError, match="sim://greenhouse\\?motion=harvester"):
        SimSource("sim://warehouse?motion=tractor", cam)
