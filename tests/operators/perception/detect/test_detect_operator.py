"""HumanDetector as a plain operator: backends, every_n, oracle pairing, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from operators.geometry import project, se3
from operators.messages import Frame, FrameTruth, HumanTruth, Intrinsics, PackedMask
from operators.perception.detect import HumanDetector, models
from operators.perception.detect.session import ModelError
from runtime.operator import ParamError

K = Intrinsics.from_fov(320, 240, 70)


def frame(i, image=None):
    return Frame(index=i, image=np.zeros((240, 320, 3), np.uint8) if image is None else image, intrinsics=K)


def camera_pose():
    """Camera 0.85 m above the floor looking along +y (OpenCV axes: x right, y down, z forward)."""
    R = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)  # columns: cam x, y, z in world
    return se3(R, [0, 0, 0.85])


def truth(i):
    T = camera_pose()
    people = []
    for pid, (x, vis) in enumerate([(-0.5, 0.9), (0.6, 0.05)]):
        foot = np.array([x, 4.0, 0.0])
        uv, _ = project(K.K, T, np.stack([foot, foot + [0, 0, 1.7]]))
        box = np.array([uv[0, 0] - 10, uv[1, 1], uv[0, 0] + 10, uv[0, 1] - 20], np.float32)  # legs hidden
        mask = PackedMask.from_crop(np.ones((int(box[3] - box[1]), 20), bool), box[0], box[1])
        people.append(HumanTruth(pid, box, box, vis, foot, 1.7, mask))
    return FrameTruth(frame_index=i, T_world_cam=T, humans=people)


def test_oracle_pairs_frames_and_truth_in_any_order():
    op = HumanDetector({"backend": "oracle", "min_visibility": 0.2})
    op.setup()
    op.on_input("frames", frame(0))
    op.on_input("truth", truth(1))
    assert op.context.outputs("humans") == []
    op.on_input("truth", truth(0))
    op.on_input("frames", frame(1))
    out = op.context.outputs("humans")
    assert [m.frame_index for m in out] == [0, 1]
    (h,) = out[0].humans  # the 5 % visible person is left out
    assert h.truth_id == 0 and h.score == 1.0 and h.mask is not None
    foot_uv, _ = project(K.K, camera_pose(), np.array([[-0.5, 4.0, 0.0]]))
    assert h.foot == pytest.approx(tuple(foot_uv[0]), abs=1e-6)  # true foot, though the box ends higher
    assert h.foot[1] > h.box[3] + 10


def test_every_n_and_bad_frames_are_dropped_not_fatal():
    op = HumanDetector({"backend": "hog", "every_n": 2, "masks": False})
    op.setup()
    op.on_input("frames", frame(0, np.zeros((240, 320), np.uint8)))  # grey: dropped
    op.on_input("frames", frame(1, np.zeros((240, 320, 3), np.float32)))  # float: dropped
    for i in range(2, 6):
        op.on_input("frames", frame(i))
    assert op.dropped == 2
    assert [m.frame_index for m in op.context.outputs("humans")] == [2, 4]
    assert all(m.humans == [] for m in op.context.outputs("humans"))


def test_param_validation():
    with pytest.raises(ParamError, match="must be one of onnx, hog, oracle"):
        HumanDetector({"backend": "yolo"})
    with pytest.raises(ParamError, match="every_n"):
        HumanDetector({"every_n": 0}).setup()
    with pytest.raises(ParamError, match="classes"):
        HumanDetector({"classes": ["person"]}).setup()


def test_humans_carry_intrinsics_through_the_codec():
    from runtime.codec import decode, encode

    op = HumanDetector({"backend": "oracle"})
    op.setup()
    op.on_input("truth", truth(3))
    op.on_input("frames", frame(3))
    (msg,) = op.context.outputs("humans")
    back = decode(encode(msg))
    assert back.intrinsics == K and back.humans[0].truth_id == 0
    np.testing.assert_array_equal(back.humans[0].mask.crop(), msg.humans[0].mask.crop())


def test_without_the_default_model_hog_stands_in_and_says_how_to_get_it(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("TRAILFLOW_MODELS_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(models, "ROOT", tmp_path / "checkout")  # no ../shared/data/models
    op = HumanDetector({})
    with caplog.at_level("INFO"):
        op.setup()
    assert op.backend == "hog" and op.onnx is None and op.segmenter is None
    assert (
        "yolox-nano not found (get it with `trailflow models pull yolox-nano`): detecting with the hog" in caplog.text
    )
    assert "no selfie-segmentation: boxes without masks (`trailflow models pull selfie-segmentation`)" in caplog.text
    op.on_input("frames", frame(0))
    assert [m.frame_index for m in op.context.outputs("humans")] == [0]
    with pytest.raises(ModelError, match="not downloaded .* `trailflow models pull yolox-nano`"):
        HumanDetector({"fallback": ""}).setup()
    with pytest.raises(ModelError, match="model file not found: '.*seg.onnx'"):
        HumanDetector({"backend": "hog", "masks": "model", "mask_model": str(tmp_path / "seg.onnx")}).setup()


def test_the_fallback_stays_unused_when_the_model_is_there(make_model):
    model = make_model({"output": np.zeros((1, 84, 6), np.float32)})
    op = HumanDetector({"backend": "onnx", "model": str(model), "fallback": "hog", "masks": False})
    op.setup()
    assert op.backend == "onnx" and op.onnx is not None and op.hog is None


def test_only_people_above_mask_min_score_are_segmented(make_model):
    out = np.zeros((1, 5, 84), np.float32)  # yolov8 layout for a 64x64 input, one class
    out[0, :, 0] = [20, 30, 16, 32, 0.9]  # cx cy w h score
    out[0, :, 1] = [48, 30, 12, 30, 0.2]
    model = make_model({"output": out})
    seg = make_model({"seg": np.ones((1, 36, 64, 1), np.float32)}, input_shape=(1, 36, 64, 3), input_name="input_1")
    params = {"backend": "onnx", "model": str(model), "family": "yolov8", "masks": "model", "mask_model": str(seg)}
    op = HumanDetector({**params, "mask_min_score": 0.5})
    op.setup()
    strong, weak = sorted(op.detect(np.zeros((64, 64, 3), np.uint8)), key=lambda h: -h.score)
    assert strong.score == pytest.approx(0.9) and strong.mask is not None and strong.mask.area() == 16 * 32
    assert weak.score == pytest.approx(0.2) and weak.mask is None  # boxes only, as the tracker's weak matches
    assert weak.foot == pytest.approx((48.0, 45.0))
    every = HumanDetector(params)  # by default every person is segmented
    every.setup()
    assert all(h.mask is not None for h in every.detect(np.zeros((64, 64, 3), np.uint8)))
