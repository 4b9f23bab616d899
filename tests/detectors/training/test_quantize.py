"""int8 static quantization of an exported detector, and the ReLU variant it is meant for."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from detectors.training.export import export_onnx  # noqa: E402
from detectors.training.model import Detector, ModelConfig  # noqa: E402
from detectors.training.quantize import (MAX_SHIFTED_RANGE, QuantizeError,  # noqa: E402
                                         calibration_images, fold_softmax_shift, main,
                                         quantize_model)
from detectors.training.train import ModelEMA, init_from  # noqa: E402
from tests.detectors.training.calib_images import image_folder, scene  # noqa: E402

TINY = ModelConfig(nc=3, widths=(8, 8, 16, 16, 32), depths=(1, 1, 1, 1), reg_max=8, act="relu")


def _varied_model(seed: int) -> Detector:
    """TINY with random BatchNorm statistics and zero class bias: outputs that vary over the image."""
    torch.manual_seed(seed)
    model = Detector(TINY)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
        for cls in model.head.cls:
            cls[-1].weight.mul_(20.0)
            cls[-1].bias.zero_()
    return model.eval()


def _run(path: Path, blob: np.ndarray) -> np.ndarray:
    s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return s.run(None, {s.get_inputs()[0].name: blob})[0]


def test_relu_model_has_relu_only() -> None:
    acts = {type(m).__name__ for m in Detector(TINY).modules() if isinstance(m, (torch.nn.ReLU, torch.nn.SiLU))}
    assert acts == {"ReLU"}
    silu = ModelConfig(**{**TINY.to_dict(), "act": "silu"})
    assert {type(m).__name__ for m in Detector(silu).modules() if isinstance(m, (torch.nn.ReLU, torch.nn.SiLU))} == {"SiLU"}
    assert ModelConfig.from_dict(TINY.to_dict()).act == "relu"
    assert ModelConfig.from_dict({k: v for k, v in silu.to_dict().items() if k != "act"}).act == "silu"
    with pytest.raises(ValueError, match="act 'gelu'"):
        Detector(ModelConfig(**{**TINY.to_dict(), "act": "gelu"}))


def test_init_from_silu_checkpoint_restarts_ema(tmp_path: Path) -> None:
    silu_cfg = ModelConfig(**{**TINY.to_dict(), "act": "silu"})
    src = Detector(silu_cfg)
    for cfg, expected_updates in ((silu_cfg, 5000), (TINY, 0)):
        ck = tmp_path / f"{cfg.act}.pt"
        torch.save({"ema": src.state_dict(), "ema_updates": 5000, "model_cfg": silu_cfg.to_dict()}, ck)
        model = Detector(cfg)
        ema = ModelEMA(model)
        init_from(model, ema, ck)
        assert ema.updates == expected_updates
        for k, v in src.state_dict().items():  # the weights carry over either way
            assert torch.equal(model.state_dict()[k], v), k


def test_calibration_images_shares_and_errors(tmp_path: Path) -> None:
    a = image_folder(tmp_path / "a", 10, 0)
    b = image_folder(tmp_path / "b", 3, 1, sub="")
    picked = calibration_images([a, b], 8, seed=0)
    assert len(picked) == 7  # 4 + 4 asked; b holds only 3
    assert sum(p.parent == a / "images" for p in picked) == 4
    assert sum(p.parent == b for p in picked) == 3
    assert picked == calibration_images([a, b], 8, seed=0)
    assert calibration_images([a], 5, seed=0) != calibration_images([a], 5, seed=1)
    (tmp_path / "empty").mkdir()
    with pytest.raises(QuantizeError, match="empty holds no images"):
        calibration_images([tmp_path / "empty"], 4)
    with pytest.raises(QuantizeError, match="nowhere is not a folder"):
        calibration_images([tmp_path / "nowhere"], 4)
    with pytest.raises(QuantizeError, match="at least 1"):
        calibration_images([a], 0)


def test_quantized_model_matches_float(tmp_path: Path) -> None:
    model = _varied_model(0)
    fp = export_onnx(model, tmp_path / "fp.onnx", (64, 96), names=["tomato", "label", "box"],
                     extra_metadata={"epochs": 7})
    calib = calibration_images([image_folder(tmp_path / "calib", 24, 2)], 24)
    q = tmp_path / "int8.onnx"
    meta = quantize_model(fp, q, calib)

    # the same metadata, plus what was done
    m_fp, m_q = onnx.load(str(fp)), onnx.load(str(q))
    fp_meta = {p.key: p.value for p in m_fp.metadata_props}
    q_meta = {p.key: p.value for p in m_q.metadata_props}
    assert q_meta == meta and {k: v for k, v in q_meta.items() if k != "quantization"} == fp_meta
    assert "24 calibration images" in q_meta["quantization"]
    # only the opsets the nodes use (older onnxruntime refuses unknown ones, e.g. ai.onnx.ml 5)
    assert {(o.domain, o.version) for o in m_q.opset_import} == {(o.domain, o.version) for o in m_fp.opset_import}
    # every network convolution reads int8 weights; the decoding after the head stays float
    producers = {o: n for n in m_q.graph.node for o in n.output}
    init = {i.name for i in m_q.graph.initializer}
    convs = [n for n in m_q.graph.node if n.op_type == "Conv"]
    assert len(convs) == sum(n.op_type == "Conv" for n in m_fp.graph.node)
    network = [n for n in convs if n.name.startswith("/model/")]
    assert len(network) == len(convs)
    decoding = [n for n in m_q.graph.node if n.op_type == "MatMul"]
    assert len(decoding) == 2 * 3  # two fixed matrix products per level, float
    # the stem (reading the image, 3 channels) stays float: float weights, the image unquantized
    stem = [n for n in network if n.input[0] == m_q.graph.input[0].name]
    assert [n.name for n in stem] == ["/model/stem/conv/Conv"]
    assert stem[0].input[1] in init
    for n in (n for n in network if n is not stem[0]):
        w = producers.get(n.input[1])
        assert w is not None and w.op_type == "DequantizeLinear" and w.input[0] in init, n.name
    stem_act = [n for n in m_q.graph.node if n.input and n.input[0] == stem[0].output[0]]
    assert [n.op_type for n in stem_act] == ["Relu"]
    assert [n.op_type for n in m_q.graph.node if n.input and n.input[0] == stem_act[0].output[0]] == ["QuantizeLinear"]
    assert "stem convolution and box decoding float" in q_meta["quantization"]
    for n in decoding:
        assert n.input[0] in init, n.name  # a float constant, not dequantized
    exps = [n for n in m_q.graph.node if n.op_type == "Exp"]
    assert len(exps) == 3 and all(producers[n.input[0]].op_type == "Reshape" for n in exps)
    # each level's softmax shift went into its box logits' zero point (checked exactly below)
    assert not [n for n in m_q.graph.node if n.op_type == "ReduceMax"]
    assert "softmax shift folded into 3 zero points" in q_meta["quantization"]

    # outputs of an unseen image agree with the float model's
    from detectors.yolo import YoloDetector

    det = YoloDetector(q)
    assert det.input_hw == (64, 96) and det.names == ("tomato", "label", "box")
    blob, _ = det.prepare_input(scene(np.random.default_rng(99)))
    blob = np.array(blob, dtype=np.float32, copy=True)
    out_fp, out_q = _run(fp, blob)[0], _run(q, blob)[0]
    assert out_q.shape == out_fp.shape
    scores_fp, scores_q = out_fp[4:], out_q[4:]
    assert scores_fp.std() > 0.1  # the check below compares varied numbers, not a constant
    assert np.abs(scores_q - scores_fp).mean() < 0.01
    assert np.corrcoef(scores_q.ravel(), scores_fp.ravel())[0, 1] > 0.995
    assert np.median(np.abs(out_q[:4] - out_fp[:4])) < 0.25  # pixels of the 64x96 input


def _dfl_graph(scale: float, zero_point: int, k: int = 4, reshape: bool = True):
    """uint8 box logits [1, 4k, 5, 7] -> DequantizeLinear -> Reshape [1, 4, k, 5, 7] -> the
    export's stabilised exp (ReduceMax over the bins, Sub, Exp), as the quantized file has it;
    without ``reshape`` the logits come as [1, 4, k, 5, 7] and the DequantizeLinear feeds both."""
    from onnx import TensorProto, helper, numpy_helper

    inits = [numpy_helper.from_array(np.array(scale, np.float32), "s"),
             numpy_helper.from_array(np.array(zero_point, np.uint8), "zp"),
             numpy_helper.from_array(np.array([1, 4, k, 5, 7], np.int64), "shape")]
    nodes = [helper.make_node("DequantizeLinear", ["q", "s", "zp"], ["x" if reshape else "r"], name="dq"),
             helper.make_node("Reshape", ["x", "shape"], ["r"], name="reshape"),
             helper.make_node("ReduceMax", ["r"], ["m"], axes=[2], keepdims=1, name="max"),
             helper.make_node("Sub", ["r", "m"], ["d"], name="sub"),
             helper.make_node("Exp", ["d"], ["e"], name="exp")]
    if not reshape:
        del nodes[1]
        del inits[2]
    q_shape = [1, 4 * k, 5, 7] if reshape else [1, 4, k, 5, 7]
    g = helper.make_graph(nodes, "dfl", [helper.make_tensor_value_info("q", TensorProto.UINT8, q_shape)],
                          [helper.make_tensor_value_info("e", TensorProto.FLOAT, [1, 4, k, 5, 7])], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def _softmax_of(model, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    e = s.run(None, {"q": q})[0]
    return e, e / e.sum(2, keepdims=True)


def test_softmax_shift_folds_into_the_zero_point() -> None:
    rng = np.random.default_rng(5)
    q = rng.integers(0, 256, (1, 16, 5, 7), dtype=np.uint8)
    q[0, :4, 0, 0] = [0, 0, 0, 0]  # one side at the lowest value the tensor can hold
    q[0, 4:8, 0, 0] = [255, 255, 0, 3]
    scale, zp = 0.132, 167  # as the shipped file's stride-8 box logits
    x = scale * (q.astype(np.float64) - zp)
    sides = x.reshape(1, 4, 4, 5, 7)
    truth = np.exp(sides - sides.max(2, keepdims=True))
    truth /= truth.sum(2, keepdims=True)

    model = _dfl_graph(scale, zp)
    e0, p0 = _softmax_of(model, q)
    assert fold_softmax_shift(model) == 1
    assert [n.op_type for n in model.graph.node] == ["DequantizeLinear", "Reshape", "Exp"]
    assert "zp" not in {i.name for i in model.graph.initializer}
    onnx.checker.check_model(model)
    e1, p1 = _softmax_of(model, q)
    assert np.abs(p0 - truth).max() < 1e-6 and np.abs(p1 - truth).max() < 1e-6
    assert e1.max() <= 1.0 and e1.min() > 0  # every exp shifted below 1, none underflowed
    assert not np.allclose(e0, e1)  # the exps themselves moved: the shift is another one

    # the DequantizeLinear read by the ReduceMax and the Sub themselves, with no Reshape between
    direct = _dfl_graph(scale, zp, reshape=False)
    q5 = q.reshape(1, 4, 4, 5, 7)
    assert fold_softmax_shift(direct) == 1
    assert [n.op_type for n in direct.graph.node] == ["DequantizeLinear", "Exp"]
    assert np.abs(_softmax_of(direct, q5)[1] - truth).max() < 1e-6

    # a range where the shifted logits could underflow, or a Sub that is not x - max(x): kept
    wide = _dfl_graph(1.01 * MAX_SHIFTED_RANGE / 255, 100)
    assert fold_softmax_shift(wide) == 0 and len(wide.graph.node) == 5
    other = _dfl_graph(scale, zp)
    other.graph.node[3].input[:] = ["m", "r"]
    assert fold_softmax_shift(other) == 0 and len(other.graph.node) == 5
    # the shifted values read by anything but an Exp, a ReduceMax without keepdims, or a tensor
    # of the pattern that the graph returns: kept (each would change what is computed or returned)
    from onnx import TensorProto, helper

    not_exp = _dfl_graph(scale, zp)
    not_exp.graph.node[4].op_type = "Identity"
    no_keep = _dfl_graph(scale, zp)
    no_keep.graph.node[2].attribute[1].i = 0  # keepdims
    assert no_keep.graph.node[2].attribute[1].name == "keepdims"
    kept = [not_exp, no_keep]
    for name in ("m", "x"):
        returned = _dfl_graph(scale, zp)
        returned.graph.output.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, None))
        kept.append(returned)
    for model in kept:
        assert fold_softmax_shift(model) == 0 and len(model.graph.node) == 5
        assert "zp" in {i.name for i in model.graph.initializer}


def test_cli_bad_calibration_folder_exits_2(tmp_path: Path, capsys) -> None:
    fp = export_onnx(_varied_model(1), tmp_path / "fp.onnx", (64, 64), names=["tomato", "label", "box"])
    (tmp_path / "none").mkdir()
    with pytest.raises(SystemExit) as exc:
        main(["--model", str(fp), "--out", str(tmp_path / "q.onnx"), "--calib", str(tmp_path / "none")])
    assert exc.value.code == 2
    assert "none holds no images" in capsys.readouterr().err
    assert not (tmp_path / "q.onnx").exists()



def test_a_model_from_another_exporter_is_quantized(tmp_path: Path) -> None:
    """A graph not made by our exporter (unnamed nodes, no /model/ prefix, as other exporters
    write them): its convolutions become int8, what follows the head convolution stays float,
    and the outputs agree with the float model's."""
    from tests.detectors.onnx_builders import build_random_conv_yolo

    fp = build_random_conv_yolo(tmp_path / "theirs.onnx", (64, 96))
    q = tmp_path / "int8.onnx"
    quantize_model(fp, q, calibration_images([image_folder(tmp_path / "calib", 12, 3)], 12))
    m_q = onnx.load(str(q))
    producers = {o: n for n in m_q.graph.node for o in n.output}
    convs = [n for n in m_q.graph.node if n.op_type == "Conv"]
    assert len(convs) == 4
    stem = [n for n in convs if n.input[0] == m_q.graph.input[0].name]
    assert len(stem) == 1 and stem[0].input[1] in {i.name for i in m_q.graph.initializer}  # float
    for n in (n for n in convs if n is not stem[0]):
        assert producers[n.input[1]].op_type == "DequantizeLinear", n.name  # int8 weights
    # after the head: Reshape, Sigmoid, Mul in float (no QuantizeLinear between them)
    tail = [n.op_type for n in m_q.graph.node][-3:]
    assert tail == ["Reshape", "Sigmoid", "Mul"]
    assert not [n for n in m_q.graph.node if n.op_type == "QuantizeLinear" and producers.get(n.input[0]) is not None
                and producers[n.input[0]].op_type in ("Reshape", "Sigmoid")]
    blob = np.random.default_rng(4).random((1, 3, 64, 96), dtype=np.float32)
    out_fp, out_q = _run(fp, blob)[0], _run(q, blob)[0]
    assert np.corrcoef(out_q[4:].ravel(), out_fp[4:].ravel())[0, 1] > 0.995


def test_an_ultralytics_form_export_is_quantized(tmp_path: Path) -> None:
    """Our network with the decoding in the form an Ultralytics export has (the DFL bins on
    their own axis, a Softmax over them) and Ultralytics-style node names (``/model.0/...``):
    the decoding after the head is found and kept float, and the int8 outputs agree with the
    float ones."""
    from detectors.training.quantize import head_decode_nodes

    fp = export_onnx(_varied_model(0), tmp_path / "fp.onnx", (64, 96), names=["tomato", "label", "box"],
                     reference_decode=True)
    m = onnx.load(str(fp))
    for n in m.graph.node:
        n.name = n.name.replace("/model/", "/model.0/")
    theirs = tmp_path / "theirs.onnx"
    onnx.save(m, str(theirs))
    decode_ops = {n.op_type for n in head_decode_nodes(m.graph)}
    assert {"Softmax", "Sigmoid", "Concat"} <= decode_ops and "Conv" not in decode_ops
    q = tmp_path / "int8.onnx"
    quantize_model(theirs, q, calibration_images([image_folder(tmp_path / "calib", 24, 2)], 24))
    m_q = onnx.load(str(q))
    producers = {o: n for n in m_q.graph.node for o in n.output}
    softmax = [n for n in m_q.graph.node if n.op_type == "Softmax"]
    assert softmax and all(producers[n.input[0]].op_type != "DequantizeLinear" for n in softmax)
    blob = np.random.default_rng(9).random((1, 3, 64, 96), dtype=np.float32)
    out_fp, out_q = _run(fp, blob)[0], _run(q, blob)[0]
    assert out_fp[4:].std() > 0.1
    assert np.corrcoef(out_q[4:].ravel(), out_fp[4:].ravel())[0, 1] > 0.995
    assert np.median(np.abs(out_q[:4] - out_fp[:4])) < 0.25


def test_the_head_rule_finds_our_exporters_decoding(tmp_path: Path) -> None:
    """On our own export, the rule for other exporters' files (what follows the last learned
    convolutions) finds the decoding our node-name prefix marks: every node that computes on the
    head's output (the rest of the prefix's nodes build constants: anchors, shapes)."""
    from detectors.training.quantize import NETWORK_PREFIX, head_decode_nodes

    fp = export_onnx(_varied_model(2), tmp_path / "fp.onnx", (64, 64), names=["tomato", "label", "box"])
    graph = onnx.load(str(fp)).graph
    by_prefix = {n.name: n.op_type for n in graph.node if not n.name.startswith(NETWORK_PREFIX)}
    by_head = {n.name: n.op_type for n in head_decode_nodes(graph)}
    assert by_head and set(by_head) <= set(by_prefix)
    compute = {k for k, op in by_prefix.items() if op in ("Exp", "MatMul", "Div", "Sigmoid", "ReduceMax", "Sub")}
    assert compute and compute <= set(by_head)
    assert not any(n.op_type == "Conv" for n in head_decode_nodes(graph))


def test_cli_refuses_a_model_without_a_network_naming_the_file(tmp_path: Path, capsys) -> None:
    """A file with no convolution (nothing to quantize, no head to find) is refused with exit 2,
    and the message names the user's file (not the pre-processed copy the tool works on)."""
    from tests.detectors.onnx_builders import build_constant_yolo

    fp = build_constant_yolo(tmp_path / "theirs.onnx", "v8", np.zeros((1, 7, 84), np.float32), (64, 64),
                             ["tomato", "label", "box"])
    calib = image_folder(tmp_path / "calib", 2, seed=0)
    with pytest.raises(SystemExit) as exc:
        main(["--model", str(fp), "--out", str(tmp_path / "q.onnx"), "--calib", str(calib), "--n", "2"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"{fp}: no box decoding found" in err
    assert not (tmp_path / "q.onnx").exists()


def test_both_calibrations_reproduce_the_float_model_and_fidelity_tells_models_apart(tmp_path: Path) -> None:
    from detectors.training.quant_fidelity import compare

    model = _varied_model(0)
    fp = export_onnx(model, tmp_path / "fp.onnx", (64, 96), names=["tomato", "label", "box"])
    other = export_onnx(_varied_model(5), tmp_path / "other.onnx", (64, 96), names=["tomato", "label", "box"])
    folder = image_folder(tmp_path / "calib", 24, 2)
    calib = calibration_images([folder], 24)
    metas = {}
    for how in ("percentile", "minmax"):
        metas[how] = quantize_model(fp, tmp_path / f"{how}.onnx", calib, how)["quantization"]
    assert "the 99.999th percentile of |x| (within min/max) over 24 calibration images" in metas["percentile"]
    assert "min/max over 24 calibration images" in metas["minmax"]
    # the percentile ranges lie within the min/max ones (every activation's step is as fine or
    # finer), and some are clipped
    def act_scales(path):
        m = onnx.load(str(path))
        init = {i.name: onnx.numpy_helper.to_array(i) for i in m.graph.initializer}
        return {n.input[1]: float(init[n.input[1]]) for n in m.graph.node
                if n.op_type == "QuantizeLinear" and n.input[1] in init and init[n.input[1]].size == 1}
    pct, mm = act_scales(tmp_path / "percentile.onnx"), act_scales(tmp_path / "minmax.onnx")
    assert pct.keys() == mm.keys() and len(pct) > 10
    assert all(pct[k] <= mm[k] * (1 + 1e-6) for k in pct)
    assert any(pct[k] < mm[k] * 0.99 for k in pct)
    images = calibration_images([image_folder(tmp_path / "unseen", 12, 9)], 12, seed=7)
    same, = compare(fp, [fp], images)
    assert same.n_float > 20 and same.matched == same.n_float and same.f1 == 1.0
    assert same.mean_abs_confidence_change == 0.0
    # another network (random weights detect everywhere, so boxes overlap by chance) differs
    # far more in confidence than the float model's quantized files do
    apart, *quantized = compare(fp, [other, tmp_path / "percentile.onnx", tmp_path / "minmax.onnx"], images)
    for how, f in zip(("percentile", "minmax"), quantized):
        assert f.f1 > apart.f1 and f.mean_abs_confidence_change < apart.mean_abs_confidence_change / 4, how
    with pytest.raises(QuantizeError, match="calibrate: 'entropy' is not one of percentile, minmax"):
        quantize_model(fp, tmp_path / "x.onnx", calib, "entropy")
