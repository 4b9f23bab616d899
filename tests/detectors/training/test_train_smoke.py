"""Assignment, loss, augmentation and a one-step training run with checkpoint and resume."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from detectors.training import augment as A  # noqa: E402
from detectors.training.assign import TaskAlignedAssigner, box_iou_xyxy  # noqa: E402
from detectors.training.evaluate import average_precision  # noqa: E402
from detectors.training.loss import pad_targets  # noqa: E402
from detectors.training.train import ModelEMA, ThreadChooser, init_from, parse_args, train  # noqa: E402


def test_iou_hand_values() -> None:
    a = torch.tensor([[0.0, 0, 10, 10]])
    b = torch.tensor([[5.0, 0, 15, 10]])  # overlap 50, union 150
    assert box_iou_xyxy(a, b).item() == pytest.approx(1 / 3, rel=1e-6)
    # CIoU of equal-shape boxes: IoU - centre distance^2 / enclosing diagonal^2 = 1/3 - 25/325
    assert box_iou_xyxy(a, b, ciou=True).item() == pytest.approx(1 / 3 - 25 / 325, rel=1e-5)


def test_assigner_positives_inside_the_box() -> None:
    ys, xs = torch.meshgrid(torch.arange(8) * 8 + 4.0, torch.arange(8) * 8 + 4.0, indexing="ij")
    anchors = torch.stack((xs, ys), -1).view(-1, 2)  # 64 anchors on a 64x64 image
    gt = torch.tensor([[[10.0, 10, 40, 30]]])
    pred = torch.cat((anchors - 8, anchors + 8), -1)[None]
    scores = torch.full((1, 64, 2), 0.5)
    t_xyxy, t_scores, fg = TaskAlignedAssigner(topk=4)(scores, pred, anchors, torch.tensor([[1]]), gt,
                                                       torch.tensor([[True]]))
    pos = anchors[fg[0]]
    assert 1 <= len(pos) <= 4
    assert ((pos[:, 0] > 10) & (pos[:, 0] < 40) & (pos[:, 1] > 10) & (pos[:, 1] < 30)).all()
    assert (t_scores[0, fg[0], 0] == 0).all() and (t_scores[0, fg[0], 1] > 0).all()
    assert t_scores[0, fg[0], 1].max() <= 1.0 and (t_scores[0, ~fg[0]] == 0).all()
    torch.testing.assert_close(t_xyxy[0, fg[0]], gt[0].expand(len(pos), 4))


def test_pad_targets() -> None:
    t = torch.tensor([[1, 2, 0, 0, 4, 4], [0, 1, 1, 1, 2, 2], [1, 0, 5, 5, 6, 6]], dtype=torch.float32)
    cls, xyxy, mask = pad_targets(t, 3)
    assert cls.shape == (3, 2) and mask.tolist() == [[True, False], [True, True], [False, False]]
    assert cls[1].tolist() == [2, 0] and xyxy[1, 1].tolist() == [5, 5, 6, 6]


def _stripe_image(size_wh=(120, 90)) -> tuple[np.ndarray, np.ndarray]:
    img = np.zeros((size_wh[1], size_wh[0], 3), np.uint8)
    img[20:60, 30:90] = (255, 255, 255)
    return img, np.array([[30, 20, 90, 60]], np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mosaic_affine_boxes_follow_pixels(seed: int) -> None:
    rng = np.random.default_rng(seed)
    img, box = _stripe_image()
    cls = np.array([0])
    m, b, c = A.mosaic4([img] * 4, [box] * 4, [cls] * 4, 128, rng)
    out, b2, c2 = A.random_affine(m, b, c, 128, A.AugmentConfig(), rng)
    assert out.shape == (128, 128, 3) and len(b2) == len(c2)
    for x1, y1, x2, y2 in b2:
        inner = out[int(np.ceil(y1)) + 1:int(y2) - 1, int(np.ceil(x1)) + 1:int(x2) - 1]
        if inner.size:
            assert inner.min() > 200  # the white rectangle is where the box says


def _white_extent(img: np.ndarray) -> np.ndarray:
    """Sub-pixel x1, y1, x2, y2 (pixel edges) of a white rectangle on the pad grey: its area
    over its fullest column / row gives the size, the brightness centroid the centre."""
    v = (img[:, :, 0].astype(np.float64) - A.PAD_VALUE) / (255.0 - A.PAD_VALUE)
    cols, rows = v.sum(0), v.sum(1)
    area = v.sum()
    w, h = area / cols.max(), area / rows.max()
    cx = (cols * (np.arange(cols.size) + 0.5)).sum() / area
    cy = (rows * (np.arange(rows.size) + 0.5)).sum() / area
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


@pytest.mark.parametrize("seed", [3, 4, 11])  # scales 0.71, 1.31, 0.74
def test_affine_and_resize_move_boxes_with_their_pixels_to_a_hundredth(seed: int) -> None:
    """Independent truth: a drawn rectangle, measured in the warped / resized image."""
    img = np.full((120, 160, 3), A.PAD_VALUE, np.uint8)
    x1, y1, x2, y2 = 41, 33, 101, 77  # pixels 41..100 x 33..76: edges 41..101 x 33..77
    img[y1:y2, x1:x2] = 255
    box = np.array([[x1, y1, x2, y2]], np.float32)
    rng = np.random.default_rng(seed)
    cfg = A.AugmentConfig(scale=0.35, translate=0.0)
    out, b, _ = A.random_affine(img, box, np.array([0]), 192, cfg, rng)
    scale = np.random.default_rng(seed).uniform(1 - cfg.scale, 1 + cfg.scale)
    assert abs(1 - scale) > 0.25  # the half-pixel term 0.5 * (1 - scale) is > 0.12 px here
    _same_box(b[0], _white_extent(out))
    for size in (200, 97):  # 160 -> 200 (x1.25), 160 -> 97 (120 * 97/160 = 72.75 -> 73 rows)
        out, b = A.resize_longest(img, box, size)
        _same_box(b[0], _white_extent(out))


def _same_box(got: np.ndarray, measured: np.ndarray) -> None:
    """Centres to 0.06 px (the brightness centroid of the uint8 interpolated image; without the
    affine's half-pixel term the centres were 0.10-0.17 px off at these seeds), sizes to 0.2 px
    (the area / fullest-row estimate blurs at interpolated edges)."""
    np.testing.assert_allclose((got[:2] + got[2:]) / 2, (measured[:2] + measured[2:]) / 2, atol=0.06)
    np.testing.assert_allclose(got[2:] - got[:2], measured[2:] - measured[:2], atol=0.2)


def test_letterbox_inverse() -> None:
    img = np.zeros((100, 200, 3), np.uint8)
    out, r, (px, py) = A.letterbox(img, (64, 64))
    assert out.shape == (64, 64, 3) and r == pytest.approx(0.32)
    assert (px, py) == (0.0, 16.0)


def test_average_precision_hand_case() -> None:
    gts = [(np.array([[0, 0, 10, 10], [20, 20, 30, 30]], np.float32), np.array([0, 0]))]
    # ranked: TP (0.9), FP (0.8), TP (0.7): precision at recall 0.5 = 1, at recall 1 = 2/3
    preds = [(np.array([[0, 0, 10, 10], [50, 50, 60, 60], [20, 20, 30, 30]], np.float32),
              np.array([0.9, 0.8, 0.7], np.float32), np.array([0, 0, 0]))]
    (ap,) = average_precision(preds, gts, 0, (0.5,))
    expected = (51 * 1.0 + 50 * (2 / 3)) / 101  # 101 recall points 0..0.5 and 0.51..1
    assert ap == pytest.approx(expected, rel=1e-6)


def _tiny_voc(folder: Path) -> None:
    (folder / "images").mkdir(parents=True)
    (folder / "annotations").mkdir()
    for i in range(2):
        img, box = _stripe_image((80, 60))
        cv2.imwrite(str(folder / "images" / f"t{i}.jpg"), img)
        (folder / "annotations" / f"t{i}.xml").write_text(
            "<annotation><size><width>80</width><height>60</height></size><object><name>tomato</name>"
            "<bndbox><xmin>30</xmin><ymin>20</ymin><xmax>80</xmax><ymax>60</ymax></bndbox></object></annotation>")


def test_one_step_training_checkpoint_and_resume(tmp_path: Path) -> None:
    _tiny_voc(tmp_path / "data")
    run = tmp_path / "run"
    common = ["--run-dir", str(run), "--real", str(tmp_path / "data"), "--val", str(tmp_path / "data"),
              "--synth", str(tmp_path / "none"), "--synth-heldout", str(tmp_path / "none"),
              "--imgsz", "64", "--batch", "2", "--widths", "8", "8", "16", "16", "32",
              "--depths", "1", "1", "1", "1", "--export-out", "", "--threads", "1", "--no-bf16"]
    import io

    from edge import progress

    err = io.StringIO()
    progress.enable(err)
    try:
        metrics = train(parse_args(common + ["--max-iters", "1"]))
    finally:
        progress.enable(None)
    # the epoch's batches are counted on stderr (off a terminal: every 100 and at the epoch's end)
    assert err.getvalue().splitlines()[-1].startswith("training epoch 0: 1 batches, ")
    ck = torch.load(str(run / "last.pt"), map_location="cpu", weights_only=False)
    assert ck["iters"] == 1 and ck["epoch"] == 0
    assert all(np.isfinite(v) for k, v in ck["history"][0].items() if k.startswith("loss_"))
    assert (run / "edgerange-n.onnx").is_file() and (run / "final_metrics.json").is_file()
    assert "tomato" in metrics["val_tomato"]
    train(parse_args(common + ["--max-iters", "2", "--resume"]))
    ck2 = torch.load(str(run / "last.pt"), map_location="cpu", weights_only=False)
    assert ck2["iters"] == 2 and ck2["epoch"] == 1
    changed = any(not torch.equal(ck["model"][k], ck2["model"][k]) for k in ck["model"]
                  if ck["model"][k].dtype.is_floating_point)
    assert changed

    # fine-tune that run into a stride-4 (P2) model: the old layers start from its weights
    run2 = tmp_path / "run_p2"
    common2 = [a if a != str(run) else str(run2) for a in common]
    train(parse_args(common2 + ["--max-iters", "1", "--p2", "--init-weights", str(run / "last.pt")]))
    ck3 = torch.load(str(run2 / "last.pt"), map_location="cpu", weights_only=False)
    assert ck3["model_cfg"]["p2"] is True
    assert any(k.startswith("head2.") for k in ck3["model"])
    # the warm start itself: every old weight exactly the checkpoint's EMA, the branch fresh
    from detectors.training.model import Detector, ModelConfig
    from detectors.training.train import ModelEMA, init_from

    model = Detector(ModelConfig(**{**ck2["model_cfg"], "widths": tuple(ck2["model_cfg"]["widths"]),
                                    "depths": tuple(ck2["model_cfg"]["depths"]), "p2": True}))
    ema = ModelEMA(model)
    assert init_from(model, ema, run / "last.pt") == ["head2", "up2"]
    sd = model.state_dict()
    for k, v in ck2["ema"].items():
        assert torch.equal(sd[k], v), k
    assert ema.updates == 0  # a new branch: the EMA restarts its warm-up
    plain = Detector(ModelConfig(**{**ck2["model_cfg"], "widths": tuple(ck2["model_cfg"]["widths"]),
                                    "depths": tuple(ck2["model_cfg"]["depths"])}))
    ema_plain = ModelEMA(plain)
    assert init_from(plain, ema_plain, run / "last.pt") == []
    assert ema_plain.updates == ck2["ema_updates"]  # the same network: the EMA goes on
    other = Detector(ModelConfig(nc=3, widths=(8, 8, 16, 16, 64), depths=(1, 1, 1, 1)))
    with pytest.raises(SystemExit, match="not the same network"):
        init_from(other, ModelEMA(other), run / "last.pt")


def test_the_time_budget_ends_a_run_inside_an_epoch(tmp_path: Path) -> None:
    # 2 photos x 50 repeats = 50 batches in an epoch; a budget spent after the first batch stops
    # the run there (a slow or busy CPU must not overrun the budget by most of an epoch).
    _tiny_voc(tmp_path / "data")
    run = tmp_path / "run"
    train(parse_args(["--run-dir", str(run), "--real", str(tmp_path / "data"), "--val", str(tmp_path / "data"),
                      "--synth", str(tmp_path / "none"), "--synth-heldout", str(tmp_path / "none"),
                      "--real-repeat", "50", "--imgsz", "64", "--batch", "2", "--widths", "8", "8", "16", "16", "32",
                      "--depths", "1", "1", "1", "1", "--export-out", "", "--threads", "1", "--no-bf16",
                      "--time-budget-min", "0.00001"]))
    ck = torch.load(str(run / "last.pt"), map_location="cpu", weights_only=False)
    assert ck["epoch"] == 0 and ck["iters"] == 1
    assert (run / "final_metrics.json").is_file()


def test_thin_stride4_branch_with_fewer_bins_trains_and_exports_what_it_decodes(tmp_path: Path) -> None:
    """``--p2 --p2-width 8 --p2-bins 4``: a fine-tune from a model without the branch starts only
    the branch fresh; the ONNX export decodes the 4-bin level on its own and gives the torch
    decoding of the padded bins; the DFL targets of that level stop at its last bin."""
    import onnxruntime as ort

    from detectors.training.export import export_onnx, load_checkpoint_model
    from detectors.training.loss import DetectionLoss
    from detectors.training.model import Detector, ModelConfig

    _tiny_voc(tmp_path / "data")
    common = ["--real", str(tmp_path / "data"), "--val", str(tmp_path / "data"),
              "--synth", str(tmp_path / "none"), "--synth-heldout", str(tmp_path / "none"),
              "--imgsz", "64", "--batch", "2", "--widths", "8", "8", "16", "16", "32",
              "--depths", "1", "1", "1", "1", "--threads", "1", "--no-bf16", "--max-iters", "1"]
    train(parse_args(["--run-dir", str(tmp_path / "a")] + common))
    train(parse_args(["--run-dir", str(tmp_path / "b"), "--p2", "--p2-width", "8", "--p2-bins", "4",
                      "--init-weights", str(tmp_path / "a" / "last.pt")] + common))
    model, ck = load_checkpoint_model(tmp_path / "b" / "last.pt")
    assert model.cfg.level_bins == (4, 16, 16, 16) and model.cfg.p2_width == 8
    assert model.head2.box[0][-1].out_channels == 4 * 4

    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        maps = model(x)
        box, cls, anchors, strides = model.flatten(maps)
        assert torch.all(box[0, : 16 * 24, :, 4:] <= -1e3)  # the stride-4 cells: bins 4.. unused
        d = model.dfl_distances(box) * strides
        ref = torch.cat((anchors + (d[..., 2:] - d[..., :2]) / 2, d[..., :2] + d[..., 2:], cls.sigmoid()),
                        -1).permute(0, 2, 1).numpy()
    onnx_path = export_onnx(model, tmp_path / "p2.onnx", (64, 96))
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    assert sess.get_modelmeta().custom_metadata_map["strides"] == "[4, 8, 16, 32]"
    out = sess.run(None, {"images": x.numpy()})[0]
    assert out.shape == (1, 7, 16 * 24 + 8 * 12 + 4 * 6 + 2 * 3)
    np.testing.assert_allclose(out, ref, atol=1e-3)
    # a stride-4 level of 4 bins reaches 4 cells (16 px) per side at most
    assert float(d[0, : 16 * 24].max()) <= 4 * 3 + 1e-4

    # a 24 px box: the assigner gives it stride-4 anchors (their fresh 4-bin boxes overlap it
    # best), some further than 4 cells from a side; their DFL targets stop at the last bin
    loss = DetectionLoss(model.train())
    total, parts = loss(model(torch.rand(1, 3, 64, 96)), torch.tensor([[0, 1, 20.0, 20.0, 44.0, 44.0]]))
    assert torch.isfinite(total) and torch.all(torch.isfinite(parts))
    assert float(parts[2]) < 20  # a target past a level's last bin would cost ~1e4 (NO_BIN_LOGIT)
    total.backward()
    assert model.head2.box[0][-1].weight.grad is not None
    with pytest.raises(ValueError, match="p2_bins"):
        Detector(ModelConfig(p2=True, p2_bins=17))
    with pytest.raises(SystemExit):
        parse_args(["--p2-bins", "4"])  # needs --p2


def test_a_training_run_leaves_the_bundled_model_alone_unless_told_to_copy(tmp_path: Path) -> None:
    """The run's ONNX goes into its run folder; only ``--export-out`` copies it elsewhere (a
    default that wrote over the bundled file would replace the shipped int8 file with a float one
    on every fine-tune)."""
    import hashlib

    from detectors.training.train import REPO_ROOT

    bundled = REPO_ROOT / "detectors" / "models" / "edgerange-n.onnx"
    digest = hashlib.sha256(bundled.read_bytes()).hexdigest() if bundled.is_file() else None
    _tiny_voc(tmp_path / "data")
    common = ["--real", str(tmp_path / "data"), "--val", str(tmp_path / "data"),
              "--synth", str(tmp_path / "none"), "--synth-heldout", str(tmp_path / "none"),
              "--imgsz", "64", "--batch", "2", "--widths", "8", "8", "16", "16", "32",
              "--depths", "1", "1", "1", "1", "--threads", "1", "--no-bf16", "--max-iters", "1"]
    args = parse_args(["--run-dir", str(tmp_path / "a")] + common)
    assert args.export_out is None
    metrics = train(args)
    assert (tmp_path / "a" / "edgerange-n.onnx").is_file() and "exported_to" not in metrics
    if digest is not None:
        assert hashlib.sha256(bundled.read_bytes()).hexdigest() == digest
    copy = tmp_path / "out" / "model.onnx"
    metrics = train(parse_args(["--run-dir", str(tmp_path / "b"), "--export-out", str(copy)] + common))
    assert metrics["exported_to"] == str(copy)
    assert copy.read_bytes() == (tmp_path / "b" / "edgerange-n.onnx").read_bytes()
    assert parse_args(["--export-out", ""]).export_out is None


def test_assigner_gives_a_box_smaller_than_a_cell_an_anchor() -> None:
    """A 5x5 px box lying between stride-8 anchor centres has no anchor strictly inside it; with
    the strides given it gets the nearest fine-level anchor (centre at most half a stride off),
    and no coarse-level anchor."""
    fine_y, fine_x = torch.meshgrid(torch.arange(8) * 8 + 4.0, torch.arange(8) * 8 + 4.0, indexing="ij")
    coarse_y, coarse_x = torch.meshgrid(torch.arange(4) * 16 + 8.0, torch.arange(4) * 16 + 8.0, indexing="ij")
    anchors = torch.cat((torch.stack((fine_x, fine_y), -1).view(-1, 2),
                         torch.stack((coarse_x, coarse_y), -1).view(-1, 2)))
    strides = torch.cat((torch.full((64, 1), 8.0), torch.full((16, 1), 16.0)))
    gt = torch.tensor([[[13.0, 28.5, 18.0, 33.5]]])  # centre (15.5, 31), no anchor centre inside
    pred = torch.cat((anchors - 3, anchors + 3), -1)[None]
    scores = torch.full((1, 80, 2), 0.5)
    args = (scores, pred, anchors, torch.tensor([[0]]), gt, torch.tensor([[True]]))
    _, _, fg_strict = TaskAlignedAssigner(topk=10)(*args)
    assert not fg_strict.any()
    t_xyxy, _, fg = TaskAlignedAssigner(topk=10)(*args, strides)
    pos = anchors[fg[0]]
    assert len(pos) >= 1 and (strides[fg[0]] == 8).all()
    assert ((pos - torch.tensor([15.5, 31.0])).abs() <= 4.0).all()
    torch.testing.assert_close(t_xyxy[0, fg[0]], gt[0].expand(len(pos), 4))


def _loss_parts(model, targets, class_weights=()):
    from detectors.training.loss import DetectionLoss, LossGains

    torch.manual_seed(0)
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        maps = model(x)
    loss = DetectionLoss(model, LossGains(class_weights=tuple(class_weights)))
    total, parts = loss(maps, torch.tensor(targets, dtype=torch.float32).reshape(-1, 6))
    return total, parts


def test_class_weights_scale_their_class_terms_only() -> None:
    from detectors.training.model import Detector, ModelConfig

    torch.manual_seed(0)
    model = Detector(ModelConfig(nc=3, widths=(8, 8, 16, 16, 32), depths=(1, 1, 1, 1), reg_max=8)).eval()
    label = [[0, 1, 8, 8, 30, 30], [1, 1, 20, 4, 60, 40]]  # two class-1 objects
    _, plain = _loss_parts(model, label)
    _, ones = _loss_parts(model, label, (1.0, 1.0, 1.0))
    _, twice = _loss_parts(model, label, (2.0, 2.0, 2.0))
    _, lab2 = _loss_parts(model, label, (1.0, 2.0, 1.0))
    _, box2 = _loss_parts(model, label, (1.0, 1.0, 2.0))
    torch.testing.assert_close(ones, plain)
    torch.testing.assert_close(twice, 2 * plain)  # every term scaled, normaliser unchanged
    # only class-1 objects: their box and DFL terms double with class 1's weight, not with class 2's
    torch.testing.assert_close(lab2[[0, 2]], 2 * plain[[0, 2]])
    torch.testing.assert_close(box2[[0, 2]], plain[[0, 2]])
    # the class term: class 1's BCE (its positives and negatives) doubles, the others' stay
    assert plain[1] < lab2[1] < 2 * plain[1] and plain[1] < box2[1] < 2 * plain[1]
    # each class's share of the class term is what doubling its weight adds; the shares sum to it
    _, tom2 = _loss_parts(model, label, (2.0, 1.0, 1.0))
    shares = [w2[1] - plain[1] for w2 in (tom2, lab2, box2)]
    assert all(sh > 0 for sh in shares)
    assert sum(shares).item() == pytest.approx(plain[1].item(), rel=1e-5)
    for bad in [(1.0, 2.0), (1.0, 0.0, 1.0), (1.0, -1.0, 1.0)]:
        with pytest.raises(ValueError, match="class_weights"):
            _loss_parts(model, label, bad)


def test_class_weights_option_needs_one_positive_weight_per_class(capsys) -> None:
    assert parse_args(["--class-weights", "1", "2", "1"]).class_weights == [1.0, 2.0, 1.0]
    assert parse_args([]).class_weights is None
    for bad, msg in [(["1", "2"], "2 weights for 3 classes"), (["1", "0", "1"], "0.0 is not a positive"),
                     (["1", "nan", "1"], "nan is not a positive")]:
        with pytest.raises(SystemExit) as e:
            parse_args(["--class-weights", *bad])
        assert e.value.code == 2
        assert msg in capsys.readouterr().err


def test_ignore_boxes_silence_the_class_loss_of_the_anchors_inside() -> None:
    from detectors.training.model import Detector, ModelConfig

    torch.manual_seed(0)
    model = Detector(ModelConfig(nc=3, widths=(8, 8, 16, 16, 32), depths=(1, 1, 1, 1), reg_max=8)).eval()
    with torch.no_grad():  # every anchor scores about 0.5: a real negative loss everywhere
        for cls in model.head.cls:
            cls[-1].bias.zero_()
    obj = [0, 2, 8, 8, 30, 30]                     # image 0: a labelled box
    _, only_obj = _loss_parts(model, [obj])
    _, none = _loss_parts(model, [])
    # image 1 entirely covered by ignore boxes of all three classes: its anchors are all quiet
    whole = [[1, c, 0, 0, 64, 64] for c in (-1, -2, -3)]
    _, ign_all = _loss_parts(model, [obj, *whole])
    # a quarter of image 1 ignored
    _, ign_part = _loss_parts(model, [obj] + [[1, c, 0, 0, 32, 32] for c in (-1, -2, -3)])
    cls_obj, cls_all, cls_part = only_obj[1].item(), ign_all[1].item(), ign_part[1].item()
    assert cls_all < cls_part < cls_obj
    # image 1's share of the negative loss is about half of the total here: all of it goes
    assert cls_all == pytest.approx(cls_obj / 2, rel=0.1)
    # an ignore box silences its own class only (every anchor scores about 0.5 for every class,
    # so each class is about a third of image 1's share): one class over image 1 takes a sixth
    _, ign_box = _loss_parts(model, [obj, [1, -3, 0, 0, 64, 64]])
    assert ign_box[1].item() == pytest.approx(cls_obj * 5 / 6, rel=0.03)
    _, ign_two = _loss_parts(model, [obj, [1, -3, 0, 0, 64, 64], [1, -2, 0, 0, 64, 64]])
    assert ign_two[1].item() == pytest.approx(cls_obj * 4 / 6, rel=0.03)
    # the labelled box is still learnt: its box and DFL losses do not change
    assert ign_all[0].item() == pytest.approx(only_obj[0].item()) and ign_all[2].item() == pytest.approx(only_obj[2].item())
    # an ignore box over the labelled one silences only the anchors no object claims
    _, over = _loss_parts(model, [obj, [0, -3, 0, 0, 64, 64], [0, -2, 0, 0, 64, 64], [0, -1, 0, 0, 64, 64]])
    assert over[0].item() == pytest.approx(only_obj[0].item())
    assert 0 < over[1].item() < cls_obj
    assert none[1].item() > 0


def test_cache_images_carries_ignore_boxes_as_negative_classes(tmp_path: Path) -> None:
    from detectors.datasets import LabelledImage
    from detectors.training.data import cache_images, ignore_class, to_tensor_batch

    cv2.imwrite(str(tmp_path / "a.png"), np.full((100, 200, 3), 90, np.uint8))
    item = LabelledImage(tmp_path / "a.png", np.array([[10, 10, 50, 50]], np.float32), np.array([1]),
                         np.array([[100, 20, 140, 60], [0, 0, 4, 4]], np.float32), np.array([2, 0]))
    (c,) = cache_images([item], 100, "synth")  # longest side 200 -> 100: boxes halve
    np.testing.assert_allclose(c.xyxy, [[5, 5, 25, 25], [50, 10, 70, 30], [0, 0, 2, 2]])
    assert c.cls.tolist() == [1, -3, -1] and ignore_class(np.array([0, 1, 2])).tolist() == [-1, -2, -3]
    (plain,) = cache_images([item], 100, "synth", with_ignore=False)
    assert plain.cls.tolist() == [1]
    _, t = to_tensor_batch([(c.image, c.xyxy, c.cls)])
    assert t[:, 1].tolist() == [1, -3, -1]


def test_scale_option_bounds_the_random_scale_of_a_sample() -> None:
    from detectors.training.data import CachedImage, TrainPool

    with pytest.raises(SystemExit) as e:
        parse_args(["--scale", "1.2"])
    assert e.value.code == 2
    assert parse_args(["--scale", "0.2"]).scale == 0.2
    img, box = _stripe_image()  # a 60 px wide box in a 120x90 image
    letterboxed_w = 60 * 128 / 120  # its width in a 128x128 letterbox, before the random scale
    cached = CachedImage(img, box, np.array([0]), "synth")
    for scale in (0.0, 0.2):
        pool = TrainPool([], [cached], 128, synth_per_epoch=1, aug=A.AugmentConfig(scale=scale, translate=0.0))
        rng = np.random.default_rng(0)
        ratio = []
        for _ in range(40):
            _, b, _ = pool.sample(("synth", 0), rng, mosaic=False)
            ratio.append((b[0, 2] - b[0, 0]) / letterboxed_w)
        assert min(ratio) >= 1 - scale - 1e-3 and max(ratio) <= 1 + scale + 1e-3
        if scale:
            assert max(ratio) - min(ratio) > scale  # drawn across the range, not fixed


def _random_assignment_case(seed: int, b: int = 3, m: int = 40, size: int = 160, nc: int = 3):
    from detectors.training.model import make_anchors

    g = torch.Generator().manual_seed(seed)
    strides_px = (4, 8, 16, 32)
    anchors, strides = make_anchors([torch.zeros(1, 1, size // s, size // s) for s in strides_px], strides_px)
    n = len(anchors)
    scores = torch.rand(b, n, nc, generator=g)
    half = torch.rand(b, n, 2, generator=g) * 30 + 1
    jitter = torch.randn(b, n, 2, generator=g) * 3
    pred = torch.cat((anchors + jitter - half, anchors + jitter + half), -1)
    centre = torch.rand(b, m, 2, generator=g) * size
    gwh = torch.exp(torch.rand(b, m, 2, generator=g) * 4) + 1  # 2 to 56 px: many overlap, some < a cell
    gt = torch.cat((centre - gwh / 2, centre + gwh / 2), -1)
    cls = torch.randint(0, nc, (b, m), generator=g)
    mask = torch.rand(b, m, generator=g) < 0.8
    return scores, pred, anchors, cls, gt, mask, strides


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pairwise_assigner_matches_the_dense_reference(seed: int) -> None:
    """The assigner works on (object, anchor) pairs; on crowded random scenes over four levels
    (overlapping objects, boxes smaller than a cell, padding slots) it gives the positives, soft
    scores and box targets of the dense objects x anchors form, with and without strides, and
    with the anchors shuffled (no grid layout: tested anchor by anchor)."""
    from tests.detectors.training.dense_tal import DenseTaskAlignedAssigner

    scores, pred, anchors, cls, gt, mask, strides = _random_assignment_case(seed)
    for with_strides in (True, False):
        st = strides if with_strides else None
        want = DenseTaskAlignedAssigner()(scores, pred, anchors, cls, gt, mask, st)
        got = TaskAlignedAssigner()(scores, pred, anchors, cls, gt, mask, st)
        fg = want[2]
        assert fg.sum() > 100 and torch.equal(got[2], fg)
        torch.testing.assert_close(got[1], want[1], atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(got[0][fg], want[0][fg])
    perm = torch.randperm(len(anchors), generator=torch.Generator().manual_seed(seed))
    for st in (strides, None):
        want = DenseTaskAlignedAssigner()(scores, pred, anchors, cls, gt, mask, st)
        got = TaskAlignedAssigner()(scores[:, perm], pred[:, perm], anchors[perm], cls, gt, mask,
                                    None if st is None else st[perm])
        assert torch.equal(got[2], want[2][:, perm])
        torch.testing.assert_close(got[1], want[1][:, perm], atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(got[0][got[2]], want[0][:, perm][got[2]])


def test_pairwise_assigner_edge_cases_match_the_dense_reference() -> None:
    """Two objects with the same box and different classes (an anchor both claim overlaps both
    equally and goes to the first), an object off the image (no candidates), an image with only
    padding slots, and a batch with no objects at all."""
    from tests.detectors.training.dense_tal import DenseTaskAlignedAssigner

    scores, pred, anchors, cls, gt, mask, strides = _random_assignment_case(0, b=2, m=4)
    gt[0, 1] = gt[0, 0]
    cls[0, 1] = (cls[0, 0] + 1) % 3
    gt[0, 2] = torch.tensor([500.0, 500, 520, 520])
    mask[0, :3] = True
    mask[1] = False
    want = DenseTaskAlignedAssigner()(scores, pred, anchors, cls, gt, mask, strides)
    got = TaskAlignedAssigner()(scores, pred, anchors, cls, gt, mask, strides)
    assert want[2][0].any() and not want[2][1].any() and torch.equal(got[2], want[2])
    torch.testing.assert_close(got[1], want[1], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(got[0][got[2]], want[0][want[2]])
    empty = TaskAlignedAssigner()(scores, pred, anchors, cls[:, :0], gt[:, :0], mask[:, :0], strides)
    assert not empty[2].any() and not empty[1].any()


def _drive(chooser: ThreadChooser, seconds_for, iters: int) -> list[int]:
    """Run ``iters`` iterations whose time is ``seconds_for(i, threads)``; the thread counts used."""
    used, prev = [], -1
    for i in range(iters):
        n = chooser.next()
        chooser.record(n, seconds_for(i, n), warm=n == prev)
        used.append(n)
        prev = n
    return used


def test_thread_chooser_keeps_the_faster_count_through_one_stall_but_follows_a_lasting_change() -> None:
    idle = {2: 0.9, 1: 1.9}  # two threads twice as fast on idle cores

    # one iteration of 60 s (the process was paused) at 2 threads: the choice stays 2
    c = ThreadChooser("auto")
    used = _drive(c, lambda i, n: 60.0 if (i, n) == (30, 2) else idle[n], 240)
    assert used[30] == 2
    assert c.best == 2 and used[180:240].count(2) == 60 - c.probe_len  # only the probes use 1
    assert c.s_per_iter[2] < 1.2

    # the cores become shared for good at iteration 100: 2 threads stall (4 s), 1 does not
    c = ThreadChooser("auto")
    used = _drive(c, lambda i, n: (4.0 if n == 2 else 2.0) if i >= 100 else idle[n], 400)
    assert used[:100].count(2) > 90 and c.best == 1
    assert used[340:400].count(1) == 60 - c.probe_len

    # a fixed setting is never probed
    c = ThreadChooser("1")
    assert set(_drive(c, lambda i, n: idle[n], 100)) == {1}


def test_bf16_autocast_defaults_to_the_cpus_native_support(tmp_path: Path) -> None:
    from detectors.training.train import cpu_has_native_bf16, parse_args

    zen2 = tmp_path / "zen2"  # AVX2 only: bfloat16 is emulated (12x slower than float32 here)
    zen2.write_text("processor\t: 0\nflags\t\t: fpu sse sse2 avx avx2 fma f16c\n\n"
                    "processor\t: 1\nflags\t\t: fpu sse sse2 avx avx2 fma f16c\n")
    zen4 = tmp_path / "zen4"
    zen4.write_text("processor\t: 0\nflags\t\t: avx2 avx512f avx512_vnni avx512_bf16\n")
    arm = tmp_path / "arm"  # aarch64 lists "Features"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd asimddp sve bf16 i8mm\n")
    pi4 = tmp_path / "pi4"
    pi4.write_text("processor\t: 0\nFeatures\t: fp asimd evtstrm crc32 cpuid\n")
    assert not cpu_has_native_bf16(zen2)
    assert cpu_has_native_bf16(zen4)
    assert cpu_has_native_bf16(arm)
    assert not cpu_has_native_bf16(pi4)
    assert not cpu_has_native_bf16(tmp_path / "missing")
    assert parse_args([]).bf16 is None  # decided by the CPU at training time
    assert parse_args(["--bf16"]).bf16 is True and parse_args(["--no-bf16"]).bf16 is False
