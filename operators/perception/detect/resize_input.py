"""An ONNX model with its static image input re-declared at another height and width.

A detector exported for a square input wastes work on a 4:3 camera: 640x480 letterboxed into
YOLOX's 416x416 fills only 416x312, and the network convolves the padding as well. When the
graph does not depend on the size (YOLOX: convolutions, ``Reshape`` to ``-1``, ``Resize`` by
scales), declaring the input 416x320 is all it takes. The edit is made on the protobuf bytes, as
the ``onnx`` package costs a second of CPU to import: the input's height and width are set, and
the sizes inferred from the old one (the outputs' dimensions, ``value_info``) dropped, for onnxruntime to
infer them again. Whether the graph really works at the new size is for the caller to check.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

# field numbers of onnx.proto
MODEL_GRAPH = 7
GRAPH_INPUT, GRAPH_OUTPUT, GRAPH_VALUE_INFO = 11, 12, 13
VALUE_INFO_NAME, VALUE_INFO_TYPE = 1, 2
TYPE_TENSOR = 1
TENSOR_SHAPE = 2
SHAPE_DIM = 1
DIM_VALUE = 1

VARINT, FIXED64, LENGTH_DELIMITED, FIXED32 = 0, 1, 2, 5

Edit = Callable[[int, bytes, int], bytes | None]  # (field number, payload, index among its kind) -> new payload or None


def with_input_size(model: bytes, input_name: str, height: int, width: int) -> bytes:
    """``model`` (a serialised ModelProto) with the NCHW input ``input_name`` at ``height`` x ``width``."""
    rank = []  # the input's number of dimensions, once found

    def dims(num: int, payload: bytes, k: int) -> bytes | None:  # TensorShapeProto: N, C, H, W
        if num != SHAPE_DIM:
            return payload
        rank[-1] += 1
        return _put_varint(DIM_VALUE << 3 | VARINT) + _put_varint((height, width)[k - 2]) if k in (2, 3) else payload

    def graph(num: int, payload: bytes, k: int) -> bytes | None:
        if num == GRAPH_INPUT and _string(payload, VALUE_INFO_NAME) == input_name:
            rank.append(0)
            return _rewrite(payload, _inside((VALUE_INFO_TYPE, TYPE_TENSOR, TENSOR_SHAPE), dims))
        if num == GRAPH_OUTPUT:
            unknown: Edit = lambda n, p, k: b"" if n == SHAPE_DIM else p  # noqa: E731
            return _rewrite(payload, _inside((VALUE_INFO_TYPE, TYPE_TENSOR, TENSOR_SHAPE), unknown))
        return None if num == GRAPH_VALUE_INFO else payload

    out = _rewrite(model, _inside((MODEL_GRAPH,), graph))
    if rank != [4]:
        raise ValueError(f"no 4-D input {input_name!r} in the model's graph")
    return out


def _inside(path: tuple[int, ...], edit: Edit) -> Edit:
    """An edit that applies ``edit`` to the fields of the message reached by ``path``."""

    def go(num: int, payload: bytes, k: int) -> bytes | None:
        if num != path[0]:
            return payload
        return _rewrite(payload, _inside(path[1:], edit) if len(path) > 1 else edit)

    return go


def _rewrite(buf: bytes, edit: Edit) -> bytes:
    """``buf`` with each length-delimited field's payload replaced by ``edit(number, payload, k)``
    (``k``: how many fields of that number came before it); None drops the field."""
    out, seen = [], {}
    for num, wire, whole, payload in _fields(buf):
        k = seen.get(num, 0)
        seen[num] = k + 1
        new = edit(num, payload, k) if wire == LENGTH_DELIMITED else payload
        if new is payload:
            out.append(whole)
        elif new is not None:
            out.append(_put_varint(num << 3 | LENGTH_DELIMITED) + _put_varint(len(new)) + new)
    return b"".join(out)


def _string(buf: bytes, num: int) -> str:
    """The first string field ``num`` of a message."""
    payload = next((p for n, wire, _, p in _fields(buf) if n == num and wire == LENGTH_DELIMITED), b"")
    return payload.decode("utf-8", "replace")


def _fields(buf: bytes) -> Iterator[tuple[int, int, bytes, bytes]]:
    """(field number, wire type, the field's whole encoding, its payload if length-delimited)."""
    i = 0
    while i < len(buf):
        start = i
        key, i = _varint(buf, i)
        wire, payload = key & 7, b""
        if wire == VARINT:
            _, i = _varint(buf, i)
        elif wire == LENGTH_DELIMITED:
            n, i = _varint(buf, i)
            payload, i = buf[i : i + n], i + n
        elif wire in (FIXED64, FIXED32):
            i += 8 if wire == FIXED64 else 4
        else:
            raise ValueError(f"not an ONNX model: protobuf wire type {wire}")
        if i > len(buf):
            raise ValueError("not an ONNX model: truncated protobuf message")
        yield key >> 3, wire, buf[start:i], payload


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(buf):
            raise ValueError("not an ONNX model: truncated varint")
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if b < 0x80:
            return value, i


def _put_varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)
