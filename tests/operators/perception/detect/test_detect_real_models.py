"""The real model files of ../shared/data on frames of the real TUD-Stadtmitte clip."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from operators.messages import Frame, Intrinsics
from operators.perception.detect import HumanDetector
from operators.perception.detect.onnx_backend import OnnxDetector
from operators.perception.track.boxes import iou_matrix
from operators.perception.track.metrics import detection_recall_precision
from operators.perception.track.mot import read_mot

pytestmark = pytest.mark.shared_data


@pytest.fixture(scope="module")
def clip(shared_data):
    cap = cv2.VideoCapture(str(shared_data / "real" / "tud-stadtmitte" / "video.mp4"))
    frames = []
    while len(frames) < 40:
        ok, image = cap.read()
        if not ok:
            break
        frames.append(image)
    gt = read_mot(shared_data / "real" / "tud-stadtmitte" / "gt.txt")
    return frames, {f: gt[f] for f in range(1, len(frames) + 1)}


def run(params, frames, step=1):
    op = HumanDetector(params)
    op.setup()
    intr = Intrinsics.from_fov(640, 480, 60)
    out = {}
    for i in range(0, len(frames), step):
        op.on_input("frames", Frame(index=i, image=frames[i], intrinsics=intr))
    for msg in op.context.outputs("humans"):
        out[msg.frame_index + 1] = msg
    return out


def boxes_at(out, threshold):
    return {f: np.array([h.box for h in m.humans if h.score >= threshold]).reshape(-1, 4) for f, m in out.items()}


def test_yolox_nano_finds_the_pedestrians(clip, shared_data):
    frames, gt = clip
    out = run({"backend": "onnx", "model": str(shared_data / "models" / "yolox_nano.onnx"), "masks": False}, frames)
    recall, precision = detection_recall_precision(gt, boxes_at(out, 0.3))
    assert recall > 0.75 and precision > 0.85


def test_yolox_nano_on_the_fitted_input_finds_the_same_boxes(clip, shared_data):
    # 640x480 letterboxed fills 416x312 of the 416x416 input: the 416x320 run drops padding only
    path = str(shared_data / "models" / "yolox_nano.onnx")
    fitted, own = OnnxDetector(path), OnnxDetector(path, fit=False)
    assert fitted.session_for(480, 640)[1:] == (320, 416) and own.session_for(480, 640)[1:] == (416, 416)
    offsets = []
    for image in clip[0][::8]:
        a, sa, _ = own.detect(image, 0.3, 0.45)
        b, sb, _ = fitted.detect(image, 0.3, 0.45)
        assert len(a) and abs(len(a) - len(b)) <= 1
        match = iou_matrix(a, b).argmax(axis=1)
        offsets.extend(np.abs(a - b[match]).max(axis=1))
        np.testing.assert_allclose(sa, sb[match], atol=0.05)
    assert np.percentile(offsets, 90) < 0.5 and max(offsets) < 6.0  # pixels; a few boxes at 2-4


def test_fastestdet_loads_and_detects(clip, shared_data):
    frames, gt = clip
    out = run(
        {"backend": "onnx", "model": str(shared_data / "models" / "FastestDet.onnx"), "masks": False}, frames, step=4
    )
    sub = {f: gt[f] for f in out}
    recall, precision = detection_recall_precision(sub, boxes_at(out, 0.6))
    assert recall > 0.6 and precision > 0.7


def test_selfie_segmentation_masks_cover_the_person(clip, shared_data):
    frames, _ = clip
    models = shared_data / "models"
    out = run(
        {
            "backend": "onnx",
            "model": str(models / "yolox_nano.onnx"),
            "mask_model": str(models / "selfie_segmentation_landscape.onnx"),
        },
        frames[:10],
        step=3,
    )
    fills = [h.mask.area() / (h.mask.w * h.mask.h) for m in out.values() for h in m.humans if h.score > 0.7]
    assert len(fills) >= 10
    assert 0.3 < np.median(fills) < 0.85  # a person fills roughly half of their box


def test_hog_default_backend_on_the_clip(clip):
    frames, gt = clip
    out = run({"backend": "hog", "masks": False}, frames, step=10)
    recall, precision = detection_recall_precision({f: gt[f] for f in out}, boxes_at(out, 0.5), threshold=0.3)
    assert recall > 0.3 and precision > 0.3  # the embedded default is weak; reported in docs/tracking.md
