"""Each decoder against a tiny ONNX graph emitting known outputs, through the real onnxruntime."""

from __future__ import annotations

import numpy as np
import pytest

from operators.messages import Frame, Intrinsics
from operators.perception.detect import HumanDetector
from operators.perception.detect.decoders import FAMILIES, REGISTRY, Family, LayoutError, grid_cells, identify
from operators.perception.detect.onnx_backend import OnnxDetector
from operators.perception.detect.session import ModelError

N64 = grid_cells(64, 64)  # 8x8 + 4x4 + 2x2 = 84 cells


def logit(p):
    return float(np.log(p / (1 - p)))


def yolox_output(num_classes=2):
    out = np.zeros((1, N64, 5 + num_classes), np.float32)
    out[0, :, 2:4] = -5.0  # tiny boxes everywhere else, score 0
    # stride-8 cell (x=3, y=2) is row 2*8+3; box centre (3.5, 2.5)*8, size exp(log 2)*8 = 16
    out[0, 19, :5] = [0.5, 0.5, np.log(2), np.log(2), 0.9]
    out[0, 19, 5:] = [0.8, 0.1]
    # a confident non-person (class 1) on the stride-16 level, cell (x=1, y=1): row 64 + 5
    out[0, 69, :5] = [0.0, 0.0, 0.0, 0.0, 0.95]
    out[0, 69, 5:] = [0.05, 0.99]
    return out


def test_yolox_raw_grid_decoding(make_model):
    det = OnnxDetector(str(make_model({"output": yolox_output()})))
    assert det.layout.family == "yolox" and det.layout.num_classes == 2
    boxes, scores, masks = det.detect(np.zeros((64, 64, 3), np.uint8), 0.3, 0.45)
    np.testing.assert_allclose(boxes, [[20, 12, 36, 28]], atol=1e-4)
    np.testing.assert_allclose(scores, [0.72], atol=1e-5)
    assert masks == [None]


def test_yolox_letterbox_is_top_left_and_undone(make_model):
    # a 128x64 (w x h) image is scaled by 0.5 into the top of the 64x64 input
    det = OnnxDetector(str(make_model({"output": yolox_output()})))
    boxes, _, _ = det.detect(np.zeros((64, 128, 3), np.uint8), 0.3, 0.45)
    np.testing.assert_allclose(boxes, [[40, 24, 72, 56]], atol=1e-3)  # input box / 0.5, no offset


def test_yolox_with_its_size_inside_keeps_its_own_input(make_model):
    # a constant output does not follow the input: at 64x32 it no longer fits that input's grid
    det = OnnxDetector(str(make_model({"output": yolox_output()})))
    assert det.session_for(64, 128)[1:] == (64, 64)


def test_yolov8_detection_head_with_centred_letterbox(make_model):
    out = np.zeros((1, 4 + 3, N64), np.float32)
    out[0, :4, 10] = [32, 32, 16, 8]  # cx cy w h in input pixels
    out[0, 4:, 10] = [0.7, 0.2, 0.1]
    out[0, :4, 11] = [10, 10, 4, 4]
    out[0, 4:, 11] = [0.2, 0.9, 0.1]  # below threshold for the person class
    det = OnnxDetector(str(make_model({"output0": out})))
    assert det.layout.family == "yolov8" and det.layout.num_classes == 3
    # 128x64 image: scale 0.5, centred vertically with dy = 16
    boxes, scores, _ = det.detect(np.zeros((64, 128, 3), np.uint8), 0.3, 0.45)
    np.testing.assert_allclose(boxes, [[48, 24, 80, 40]], atol=1e-3)
    np.testing.assert_allclose(scores, [0.7], atol=1e-6)


def test_yolov8_transposed_needs_explicit_family(make_model):
    out = np.zeros((1, N64, 4 + 90), np.float32)  # (1, N, 4+C) also fits YOLOX's (1, N, 5+C)
    out[0, 5, :4] = [32, 32, 20, 40]
    out[0, 5, 4] = 0.9
    path = str(make_model({"output0": out}))
    assert OnnxDetector(path).layout.family == "yolox"
    det = OnnxDetector(path, family="yolov8")
    assert det.layout.transposed and det.layout.num_classes == 90
    boxes, scores, _ = det.detect(np.zeros((64, 64, 3), np.uint8), 0.5, 0.45)
    np.testing.assert_allclose(boxes, [[22, 12, 42, 52]], atol=1e-3)


def test_yolov8_seg_head_masks_cropped_to_box(make_model):
    m = 2
    det_out = np.zeros((1, 4 + 1 + m, N64), np.float32)
    det_out[0, :, 7] = [32, 32, 32, 32, 0.9, 1.0, 0.0]  # box 16..48, mask = prototype 0
    protos = np.full((1, m, 16, 16), -5.0, np.float32)
    protos[0, 0, 4:8, 4:12] = 5.0  # input rows 16..32, cols 16..48: top half of the box
    det = OnnxDetector(str(make_model({"output0": det_out, "output1": protos})))
    assert det.layout.family == "yolov8-seg" and det.layout.num_coeffs == m
    boxes, scores, masks = det.detect(np.zeros((64, 64, 3), np.uint8), 0.5, 0.45)
    np.testing.assert_allclose(boxes, [[16, 16, 48, 48]], atol=1e-3)
    mask = masks[0]
    assert (mask.x0, mask.y0, mask.w, mask.h) == (16, 16, 32, 32)
    crop = mask.crop()
    assert crop[2:14, 2:30].all() and not crop[18:].any()  # bilinear edges around row 16


def test_fastestdet_cells_relative_boxes_and_stretch(make_model):
    out = np.zeros((1, 5 + 2, 4, 4), np.float32)
    out[0, 3:5] = -10.0
    out[0, :, 2, 1] = [0.81, 0.0, 0.0, logit(0.25), logit(0.5), 1.0, 0.0]
    det = OnnxDetector(str(make_model({"758": out})))
    assert det.layout.family == "fastestdet"
    # 128x64 image stretched to 64x64: x scale 0.5, y scale 1
    boxes, scores, _ = det.detect(np.zeros((64, 128, 3), np.uint8), 0.5, 0.45)
    # centre (1/4, 2/4) of the image, size (0.25 W, 0.5 H)
    np.testing.assert_allclose(boxes, [[16, 16, 48, 48]], atol=1e-3)
    np.testing.assert_allclose(scores, [0.81**0.6], atol=1e-5)


def test_nms_keeps_the_better_of_two_overlapping_people(make_model):
    out = np.zeros((1, 4 + 1, N64), np.float32)
    out[0, :, 0] = [32, 32, 20, 40, 0.9]
    out[0, :, 1] = [33, 32, 20, 40, 0.8]  # same person
    out[0, :, 2] = [10, 32, 12, 40, 0.6]  # someone else
    det = OnnxDetector(str(make_model({"output0": out})))
    _, scores, _ = det.detect(np.zeros((64, 64, 3), np.uint8), 0.3, 0.45)
    np.testing.assert_allclose(sorted(scores), [0.6, 0.9], atol=1e-6)


def test_identify_real_model_shapes():
    assert identify("auto", (416, 416), [(1, 3549, 85)]).family == "yolox"
    assert identify("auto", (352, 352), [(1, 85, 22, 22)]).family == "fastestdet"
    assert identify("auto", (640, 640), [(1, 84, 8400)]).family == "yolov8"
    seg = identify("auto", (640, 640), [(1, 116, 8400), (1, 32, 160, 160)])
    assert (seg.family, seg.num_classes, seg.num_coeffs, seg.proto_output) == ("yolov8-seg", 80, 32, 1)
    with pytest.raises(LayoutError, match="fastestdet: one output 1x\\(5\\+C\\)x22x22"):
        identify("fastestdet", (352, 352), [(1, 3549, 85)])


def test_registry_holds_every_family_and_an_unknown_layout_names_those_tried():
    def subclasses(cls):
        return {s for c in cls.__subclasses__() for s in {c} | subclasses(c)}

    assert FAMILIES == ("yolox", "yolov8", "yolov8-seg", "fastestdet")  # auto tries YOLOX first
    assert {type(f) for f in REGISTRY.values()} == subclasses(Family)  # no family left unregistered
    assert all(REGISTRY[name].name == name for name in FAMILIES)
    with pytest.raises(LayoutError, match="cannot decode outputs 1x10 for input 64x64 \\(family auto\\)") as err:
        identify("auto", (64, 64), [(1, 10)])
    for name in FAMILIES:  # each family tried, with the layout it wanted
        assert f"{name}: {REGISTRY[name].expected(64, 64)}" in str(err.value)
    with pytest.raises(
        LayoutError, match="unknown family 'yolov9'; known: auto, yolox, yolov8, yolov8-seg, fastestdet"
    ):
        identify("yolov9", (64, 64), [(1, 4 + 80, N64)])


def test_undecodable_output_refused_at_setup(make_model):
    path = str(make_model({"out": np.zeros((1, 10), np.float32)}))
    op = HumanDetector({"backend": "onnx", "model": path})
    with pytest.raises(ModelError, match="cannot decode outputs 1x10"):
        op.setup()


def test_bad_models_refused_with_clear_errors(make_model, tmp_path):
    with pytest.raises(ModelError, match="model file not found"):
        HumanDetector({"backend": "onnx", "model": str(tmp_path / "missing.onnx"), "fallback": ""}).setup()
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="cannot load ONNX model"):
        OnnxDetector(str(junk))
    nhwc = make_model({"output": yolox_output()}, input_shape=(1, 64, 64, 3))
    with pytest.raises(ModelError, match="must be NCHW"):
        OnnxDetector(str(nhwc))
    flat = make_model({"output": yolox_output()}, input_shape=(1, 3, 64))
    with pytest.raises(ModelError, match="expected 4-D"):
        OnnxDetector(str(flat))
    with pytest.raises(ModelError, match="classes \\[5\\] outside the model's 2 classes"):
        OnnxDetector(str(make_model({"output": yolox_output()})), classes=(5,))


def test_operator_end_to_end_with_tiny_model(make_model):
    op = HumanDetector({"backend": "onnx", "model": str(make_model({"output": yolox_output()})), "masks": "grabcut"})
    op.setup()
    image = np.zeros((64, 64, 3), np.uint8)
    image[12:28, 20:36] = 200  # something for GrabCut to find
    op.on_input("frames", Frame(index=7, image=image, intrinsics=Intrinsics.from_fov(64, 64, 60)))
    (msg,) = op.context.outputs("humans")
    assert (msg.frame_index, msg.width, msg.height) == (7, 64, 64)
    (h,) = msg.humans
    np.testing.assert_allclose(h.box, [20, 12, 36, 28], atol=1e-4)
    assert h.mask is not None and (h.mask.x0, h.mask.y0, h.mask.w, h.mask.h) == (20, 12, 16, 16)
    assert h.foot[1] == pytest.approx(28, abs=1) and h.head[1] == pytest.approx(12, abs=1)
