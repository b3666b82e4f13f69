"""msgpack encoding of messages, with numpy arrays as an extension type.

Wire layout: a msgpack array ``[schema, version, seq, stamp_ns, body]`` where ``body`` maps field
names to values. Nested dataclasses are maps, rebuilt from the field's type hint on decode.
Arrays are ext type 1: ``dtype-str-len (u8) | dtype str | ndim (u8) | shape (u64 each) | bytes``;
decoding wraps the received buffer with ``np.frombuffer`` (no copy; the array is read-only).
"""

from __future__ import annotations

import dataclasses
import struct
import types
import typing
from typing import Any

import msgpack
import numpy as np

from runtime.messages import Header, Message, field_types, message_type

NDARRAY_EXT = 1


class MessageError(Exception):
    """Base of decoding errors: the host counts them and drops the message."""


class DecodeError(MessageError):
    """The bytes are not a trailflow message."""


class SchemaMismatch(MessageError):
    """A well-formed message of another schema or version than the port expects."""


def _pack_array(a: np.ndarray) -> msgpack.ExtType:
    if a.dtype.hasobject:
        raise TypeError("object arrays cannot be sent; use lists")
    a = np.ascontiguousarray(a)
    dt = a.dtype.str.encode()
    head = struct.pack(f"<B{len(dt)}sB{a.ndim}Q", len(dt), dt, a.ndim, *a.shape)
    return msgpack.ExtType(NDARRAY_EXT, head + a.tobytes())


def _unpack_ext(code: int, data: bytes) -> Any:
    if code != NDARRAY_EXT:
        return msgpack.ExtType(code, data)
    n = data[0]
    dtype = np.dtype(data[1 : 1 + n].decode())
    ndim = data[1 + n]
    off = 2 + n
    shape = struct.unpack_from(f"<{ndim}Q", data, off)
    off += 8 * ndim
    count = int(np.prod(shape)) if ndim else 1
    if len(data) - off != count * dtype.itemsize:
        raise ValueError("array payload size does not match its shape")
    return np.frombuffer(data, dtype=dtype, count=count, offset=off).reshape(shape)


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return _pack_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.name != "header"}
    if isinstance(obj, (set, frozenset)):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def encode(msg: Message) -> bytes:
    """Bytes of ``msg``, header first."""
    h = msg.header
    body = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg) if f.name != "header"}
    return msgpack.packb(
        [msg.SCHEMA, msg.VERSION, h.seq, h.stamp_ns, body], default=_default, use_bin_type=True
    )


def _build(hint: Any, value: Any) -> Any:
    """Rebuild nested dataclasses from maps, following the type hint."""
    if value is None:
        return None
    if isinstance(hint, type) and dataclasses.is_dataclass(hint) and isinstance(value, dict):
        kinds = field_types(hint)
        return hint(**{k: _build(kinds.get(k, Any), v) for k, v in value.items() if k in kinds})
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            if arg is not type(None) and dataclasses.is_dataclass(arg) and isinstance(value, dict):
                return _build(arg, value)
        return value
    if origin in (list, tuple) and isinstance(value, list):
        args = typing.get_args(hint)
        if args and dataclasses.is_dataclass(args[0]):
            return [_build(args[0], v) for v in value]
        return value if origin is list else tuple(value)
    if origin is dict and isinstance(value, dict):
        args = typing.get_args(hint)
        if len(args) == 2 and dataclasses.is_dataclass(args[1]):
            return {k: _build(args[1], v) for k, v in value.items()}
    return value


def peek_header(data: bytes) -> Header:
    """The header of an encoded message without building its body (raises DecodeError)."""
    schema, version, seq, stamp, _ = _unpack(data)
    return Header(schema, version, seq, stamp)


def _unpack(data: bytes) -> list:
    try:
        obj = msgpack.unpackb(data, ext_hook=_unpack_ext, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise DecodeError(f"not msgpack: {exc}") from None
    if (
        not isinstance(obj, list)
        or len(obj) != 5
        or not isinstance(obj[0], str)
        or not all(isinstance(x, int) for x in obj[1:4])
        or not isinstance(obj[4], dict)
    ):
        raise DecodeError("not a trailflow message (expected [schema, version, seq, stamp, body])")
    return obj


def decode(data: bytes, expected: type[Message] | None = None) -> Message:
    """Message from bytes; with ``expected``, refuse any other schema or version."""
    schema, version, seq, stamp, body = _unpack(data)
    cls = message_type(schema)
    if expected is not None and (schema != expected.SCHEMA or version != expected.VERSION):
        raise SchemaMismatch(
            f"got {schema} v{version}, port expects {expected.SCHEMA} v{expected.VERSION}"
        )
    if cls is None:
        raise SchemaMismatch(f"unknown schema {schema!r} (is the module defining it imported?)")
    if version != cls.VERSION:
        raise SchemaMismatch(f"got {schema} v{version}, this build knows v{cls.VERSION}")
    kinds = field_types(cls)
    unknown = set(body) - set(kinds)
    if unknown:
        raise DecodeError(f"{schema}: unknown fields {sorted(unknown)}")
    try:
        msg = cls(**{k: _build(kinds[k], v) for k, v in body.items()})
    except TypeError as exc:
        raise DecodeError(f"{schema}: {exc}") from None
    msg.header = Header(schema, version, seq, stamp)
    return msg
