"""Opening ONNX models once, with session options for a small shared CPU."""

from __future__ import annotations

from pathlib import Path

import onnxruntime as ort

from runtime.errors import TrailflowError


class ModelError(TrailflowError, ValueError):
    """A model file that is missing, unreadable or of an unusable shape: refused at start-up."""


def open_session(path: str, threads: int, model: bytes | None = None) -> ort.InferenceSession:
    """An onnxruntime CPU session on ``path`` (or on ``model``, that file edited) using ``threads``
    intra-op threads.

    One inter-op thread and sequential execution: these detectors are a chain of convolutions,
    and on a 2-core robot computer the other operators need the remaining core.
    """
    p = Path(path).expanduser()
    if not path or not p.is_file():
        raise ModelError(f"model file not found: {path!r}")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    # idle pool threads sleep instead of spinning: on a shared 2-core computer a spinning thread
    # takes the core the other operators need (threads 2 ran at a third of threads 1's frames/s)
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(model or str(p), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for bad files
        raise ModelError(f"cannot load ONNX model {path}: {exc}") from exc


def static_image_input(session: ort.InferenceSession, path: str, fallback: int = 0) -> tuple[str, bool, int, int]:
    """Name, channels-last flag, height and width of the model's single image input.

    A dynamic height/width takes ``fallback`` (refused when 0).
    """
    inputs = session.get_inputs()
    if len(inputs) != 1:
        raise ModelError(f"{path}: expected one image input, found {len(inputs)}")
    shape = list(inputs[0].shape)
    if len(shape) != 4:
        raise ModelError(f"{path}: input {inputs[0].name!r} has shape {shape}, expected 4-D NCHW or NHWC")
    nhwc = shape[3] == 3 and shape[1] != 3
    if not nhwc and shape[1] != 3:
        raise ModelError(f"{path}: input {inputs[0].name!r} has shape {shape}: no 3-channel axis")
    h, w = (shape[1], shape[2]) if nhwc else (shape[2], shape[3])
    dims = []
    for d in (h, w):
        if isinstance(d, int) and d > 0:
            dims.append(d)
        elif fallback > 0:
            dims.append(fallback)
        else:
            raise ModelError(f"{path}: input size is dynamic ({shape}); set the input_size param")
    if "float" not in inputs[0].type:
        raise ModelError(f"{path}: input type {inputs[0].type}, expected a float tensor")
    return inputs[0].name, nhwc, dims[0], dims[1]
