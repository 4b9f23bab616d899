"""The row-curve command: CSV samples in, fit (edge.ranging.row_curve.fit_row_curve), residuals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.calibration.rowcurve import fit_samples, read_samples
from edge.errors import CalibrationError, ConfigError


def projection_samples(h_m=0.5, pitch_deg=20.0, f_px=500.0, cy=239.5, dists=np.linspace(0.6, 3.0, 12)):
    """The projection model of Said, Sundaraj and Wahab (2012) by hand: a floor point d ahead is seen at angle atan(h/d)
    below the horizon, pitch_deg of which the tilt takes up."""
    rows = [cy + f_px * math.tan(math.atan2(h_m, d) - math.radians(pitch_deg)) for d in dists]
    return np.array(rows), np.asarray(dists)


# Said, Sundaraj and Wahab (2012) report ±1.56 % for its exp2 fit over 10-155 cm; the cubic fits such curves worse.
@pytest.mark.parametrize("model, tol_rel", [("exp2", 0.02), ("poly3", 0.10)])
def test_fit_follows_the_projection_model(model, tol_rel):
    rows, dist = projection_samples()
    res = fit_samples(rows, dist, model=model)
    assert np.max(np.abs(res.residuals_m) / dist) < tol_rel
    assert res.valid_rows == (pytest.approx(rows.min()), pytest.approx(rows.max()))
    d = res.to_dict()
    assert d["model"] == model and len(d["coeffs"]) == 4 and len(d["samples"]) == len(rows)
    # the file loads as the config's curve_file
    from edge.config import RowCurve

    RowCurve.model_validate({k: d[k] for k in ("model", "coeffs", "valid_rows", "rms_m")})


def test_exp2_beats_the_cubic_on_a_projection_curve():
    rows, dist = projection_samples()
    worst = {m: np.max(np.abs(fit_samples(rows, dist, m).residuals_m)) for m in ("exp2", "poly3")}
    assert worst["exp2"] < worst["poly3"]


def test_exact_exp2_samples_give_zero_residual():
    rows = np.linspace(250, 470, 10)
    dist = 900.0 * np.exp(-0.025 * rows) + 5.0 * np.exp(-0.004 * rows)
    res = fit_samples(rows, dist, "exp2")
    assert np.max(np.abs(res.residuals_m)) < 1e-4


def test_read_samples(tmp_path):
    p = tmp_path / "s.csv"
    p.write_text("row_px,distance_m\n# comment\n470, 0.62\n\n430,0.75\n")
    rows, dist = read_samples(p)
    np.testing.assert_allclose(rows, [470, 430])
    np.testing.assert_allclose(dist, [0.62, 0.75])


@pytest.mark.parametrize(
    "text, match",
    [("row_px,distance_m\n", "no samples"), ("470,0.6\n430,abc\n", ":2:"), ("470\n", "expected row_px"), ("470,-1\n", "distance_m > 0")],
)
def test_read_samples_rejects(tmp_path, text, match):
    p = tmp_path / "s.csv"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        read_samples(p)


def test_too_few_samples():
    with pytest.raises(CalibrationError):
        fit_samples([400, 410, 420], [1.0, 0.9, 0.8])


# ----- the curve file through the config to the ranger, at another resolution -------------------

MOUNT_ROW = dict(z_m=0.5, pitch_deg=22.0)


def _floor_rows(camera, mount, dists_m):
    """Distorted pixels of floor points straight ahead of the camera's foot, by projection."""
    pts = np.column_stack([mount.x_m + np.asarray(dists_m), np.full(len(dists_m), mount.y_m), np.zeros(len(dists_m))])
    return camera.project(mount.robot_to_cam(pts))


@pytest.fixture()
def curve_config(tmp_path):
    """A curve fitted at 640x480 (written as `edge calibrate row-curve --image-size 640x480`
    writes it) and a config that reads it through curve_file."""
    import yaml

    from edge.calibration.cli import write_yaml
    from edge.camera_model import MountPose
    from tests.edge.calibration.sim_boards import TRUE_CAMERA

    mount = MountPose(**MOUNT_ROW)
    dists = np.linspace(0.7, 3.0, 14)
    rows = _floor_rows(TRUE_CAMERA, mount, dists)[:, 1]
    res = fit_samples(rows, dists, "exp2", image_size_wh=(640, 480))
    write_yaml(tmp_path / "curve.yaml", res.to_dict())
    (tmp_path / "cam.yaml").write_text(yaml.safe_dump(TRUE_CAMERA.to_dict()))
    (tmp_path / "robot.yaml").write_text(
        "camera:\n  intrinsics: cam.yaml\n  mount: {z_m: %g, pitch_deg: %g}\n"
        "ranging:\n  box: {method: row_curve, curve_file: curve.yaml}\n" % (MOUNT_ROW["z_m"], MOUNT_ROW["pitch_deg"])
    )
    return tmp_path


def test_curve_file_keeps_its_image_size(curve_config):
    from edge.config import load_config, load_row_curve

    assert load_row_curve(curve_config / "curve.yaml").image_size_wh == (640, 480)
    cfg = load_config(curve_config / "robot.yaml")
    assert cfg.ranging["box"].row_curve.image_size_wh == (640, 480)


@pytest.mark.parametrize("size_wh", [(640, 480), (320, 240), (1280, 960)])
def test_curve_fitted_at_640x480_ranges_right_at_other_resolutions(curve_config, size_wh):
    from edge.config import load_config
    from edge.ranging import build_ranger
    from tests.edge.calibration.sim_boards import TRUE_CAMERA

    cfg = load_config(curve_config / "robot.yaml")
    mount = cfg.camera.mount.to_pose()
    camera = TRUE_CAMERA.scaled_to(*size_wh)
    ranger = build_ranger(cfg.ranging["box"], camera, mount)
    dists = np.array([1.0, 1.7, 2.5])
    uv = _floor_rows(camera, mount, dists)
    half = 0.03 * size_wh[0]
    truth_cam = mount.robot_to_cam(np.column_stack([dists, np.zeros(3), np.zeros(3)]))
    for (u, v), truth, d in zip(uv, truth_cam, dists):
        res = ranger.estimate(np.array([u - half, v - 4 * half, u + half, v]))
        assert res.status == "ok", (size_wh, d, res.status)
        # the exp2 fit of a projection curve is good to a few mm over this span
        np.testing.assert_allclose(res.xyz_cam_m, truth, atol=0.01 * d)


@pytest.mark.parametrize(
    "value, match",
    [([640], "image_size_wh"), ([640, 0], "image_size_wh"), ([640, 480, 3], "image_size_wh"), (["w", 480], "image_size_wh")],
)
def test_curve_file_rejects_a_bad_image_size(tmp_path, value, match):
    import yaml

    from edge.config import load_row_curve

    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump({"model": "poly3", "coeffs": [3.0, -0.005, 0.0, 0.0], "valid_rows": [100, 400],
                                 "rms_m": 0.01, "image_size_wh": value}))
    with pytest.raises(ConfigError, match=match):
        load_row_curve(p)
