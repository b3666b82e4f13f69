"""Re-declaring a model's input size on its protobuf bytes, checked by onnx and run by onnxruntime."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from operators.perception.detect.preprocess import fitted_input
from operators.perception.detect.resize_input import with_input_size


def conv_model() -> bytes:
    """A 3x3 convolution then ``Reshape`` to (1, 2, -1): no size inside, as in YOLOX."""
    weights = np.random.default_rng(0).normal(size=(2, 3, 3, 3)).astype(np.float32)
    graph = helper.make_graph(
        [
            helper.make_node("Conv", ["images", "w"], ["conv"], pads=[1, 1, 1, 1]),
            helper.make_node("Reshape", ["conv", "shape"], ["output"]),
        ],
        "conv",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 64, 64])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 2, 4096])],
        initializer=[numpy_helper.from_array(weights, "w"), numpy_helper.from_array(np.array([1, 2, -1]), "shape")],
        value_info=[helper.make_tensor_value_info("conv", TensorProto.FLOAT, [1, 2, 64, 64])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model.SerializeToString()


def test_the_input_takes_the_new_size_and_the_rest_is_unchanged():
    original = conv_model()
    edited = with_input_size(original, "images", 32, 48)
    model = onnx.load_from_string(edited)
    onnx.checker.check_model(model, full_check=True)
    assert [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim] == [1, 3, 32, 48]
    assert not model.graph.value_info and not any(d.dim_value for d in model.graph.output[0].type.tensor_type.shape.dim)
    assert model.graph.node == onnx.load_from_string(original).graph.node
    x = np.random.default_rng(1).random((1, 3, 64, 64), np.float32)
    big = ort.InferenceSession(original).run(None, {"images": x})[0].reshape(2, 64, 64)
    small = ort.InferenceSession(edited).run(None, {"images": x[:, :, :32, :48].copy()})[0]
    assert small.shape == (1, 2, 32 * 48)
    # away from the cut edges, the same convolution of the same pixels
    np.testing.assert_allclose(small.reshape(2, 32, 48)[:, :31, :47], big[:, :31, :47], rtol=1e-5, atol=1e-5)


def test_refuses_a_model_without_that_input():
    with pytest.raises(ValueError, match="no 4-D input 'frames'"):
        with_input_size(conv_model(), "frames", 32, 32)
    with pytest.raises(ValueError, match="not an ONNX model"):
        with_input_size(b"\x0a\xff", "images", 32, 32)


def test_the_fitted_input_holds_the_letterboxed_image_at_the_same_scale():
    assert fitted_input(480, 640, 416, 416, 32) == (320, 416)  # 416x312 of image, rounded up to 32
    assert fitted_input(640, 480, 416, 416, 32) == (416, 320)
    assert fitted_input(720, 1280, 640, 640, 32) == (384, 640)  # 360 rows
    assert fitted_input(500, 500, 416, 416, 32) == (416, 416)
