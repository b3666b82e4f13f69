"""Masks (GrabCut, per-crop segmentation model) and head/foot points."""

from __future__ import annotations

import numpy as np
import pytest

from operators.messages import PackedMask
from operators.perception.detect.masks import CropSegmenter, ellipse_mask, grabcut_mask, head_foot


def person_scene(seed=0):
    """A textured background with a dark person-shaped blob (head disc + body) in box 100..140 x 40..160."""
    rng = np.random.default_rng(seed)
    img = rng.integers(150, 230, (200, 240, 3), dtype=np.uint8)
    truth = np.zeros((200, 240), bool)
    yy, xx = np.mgrid[0:200, 0:240]
    truth |= (xx - 120) ** 2 + (yy - 52) ** 2 <= 12**2
    truth |= (abs(xx - 120) <= 18) & (yy >= 62) & (yy < 160)
    img[truth] = rng.integers(20, 60, (truth.sum(), 3), dtype=np.uint8)
    return img, truth, np.array([100, 40, 140, 160], np.float32)


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_grabcut_finds_the_person_in_its_box():
    img, truth, box = person_scene()
    mask = grabcut_mask(img, box)
    assert (mask.x0, mask.y0, mask.w, mask.h) == (100, 40, 40, 120)
    assert iou(mask.full(200, 240), truth) > 0.75
    again = grabcut_mask(img, box)
    assert np.array_equal(again.bits, mask.bits)  # fixed RNG seed: reproducible


def test_grabcut_without_background_falls_back_to_an_ellipse():
    img = np.full((50, 20, 3), 90, np.uint8)
    mask = grabcut_mask(img, np.array([0, 0, 20, 50], np.float32))  # the box is the whole image
    assert np.array_equal(mask.crop(), ellipse_mask(20, 50))


def test_head_and_foot_from_mask_and_from_box():
    _, truth, box = person_scene()
    head, foot = head_foot(box, PackedMask.from_full(truth, box))
    assert head == pytest.approx((120.5, 40.0), abs=1.0)
    assert foot == pytest.approx((120.5, 160.0), abs=1.0)
    assert head_foot(box, None) == ((120.0, 40.0), (120.0, 160.0))


def mean_segmenter(tmp_path) -> CropSegmenter:
    """A "segmentation model" whose probability is the mean of the RGB input: bright = person.

    The generic constant helper cannot compute, so this one graph is built by hand.
    """
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("ReduceMean", ["input_1", "axes"], ["segment"], keepdims=1)],
        "seg",
        [helper.make_tensor_value_info("input_1", TensorProto.FLOAT, [1, 36, 64, 3])],
        [helper.make_tensor_value_info("segment", TensorProto.FLOAT, [1, 36, 64, 1])],
        initializer=[onnx.numpy_helper.from_array(np.array([3], np.int64), "axes")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    path = tmp_path / "seg.onnx"
    onnx.save(model, str(path))
    return CropSegmenter(str(path))


def test_crop_segmenter_maps_model_output_back_to_the_box(tmp_path):
    img = np.zeros((240, 320, 3), np.uint8)
    img[60:200, 140:180] = 255  # the person, inside box 120..200 x 40..220
    [mask] = mean_segmenter(tmp_path).masks(img, [np.array([120, 40, 200, 220], np.float32)])
    assert (mask.x0, mask.y0, mask.w, mask.h) == (120, 40, 80, 180)
    truth = np.zeros((240, 320), bool)
    truth[60:200, 140:180] = True
    assert iou(mask.full(240, 320), truth) > 0.85


def test_people_framed_by_a_taller_ones_crop_share_its_model_run(tmp_path):
    img = np.zeros((240, 480, 3), np.uint8)
    people = {  # box -> the bright body inside it
        (150, 40, 190, 200): (slice(50, 195), slice(160, 180)),  # the tallest: its crop spans x 13..326
        (200, 60, 236, 200): (slice(70, 195), slice(208, 228)),  # beside it, 0.88 of its height: shares
        (100, 140, 116, 180): (slice(145, 178), slice(104, 112)),  # inside the crop, 0.25 of it: its own run
        (400, 50, 440, 200): (slice(60, 195), slice(410, 430)),  # outside the crop: its own run
    }
    for rows, cols in people.values():
        img[rows, cols] = 255
    seg = mean_segmenter(tmp_path)
    runs = []
    run = seg.session.run
    seg.session.run = lambda *a, **k: runs.append(1) or run(*a, **k)
    boxes = [np.array(b, np.float32) for b in people]
    masks = seg.masks(img, boxes)
    assert len(runs) == 3
    for box, mask, (rows, cols) in zip(boxes, masks, people.values()):
        assert (mask.x0, mask.y0, mask.x0 + mask.w, mask.y0 + mask.h) == tuple(box)
        truth = np.zeros(img.shape[:2], bool)
        truth[rows, cols] = True
        assert iou(mask.full(*img.shape[:2]), truth) > 0.75, box


def test_crop_segmenter_refuses_a_model_without_one_probability_channel(make_model):
    from operators.perception.detect.session import ModelError

    path = make_model({"out": np.zeros((1, 36, 64, 2), np.float32)}, input_shape=(1, 36, 64, 3), input_name="x")
    with pytest.raises(ModelError, match="one probability channel"):
        CropSegmenter(str(path))
