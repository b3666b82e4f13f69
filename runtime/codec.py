"""msgpack encoding of messages, with numpy arrays carried out of band.

Wire layout::

    b"TF" | u8 format | u8 reserved | u32 envelope length | envelope | array buffers

The envelope is msgpack ``[schema, version, seq, stamp_ns, body]`` where ``body`` maps field
names to values; nested dataclasses are maps, rebuilt from the field's type hint on decode. An
array in the envelope is ext type 1 ``(dtype, shape, offset, nbytes)`` pointing at its raw
C-ordered bytes after the envelope (8-byte aligned). Encoding copies each array once into the
payload; decoding wraps the received buffer with ``np.frombuffer`` (no copy; read-only).
"""

from __future__ import annotations

import dataclasses
import math
import struct
import threading
import types
import typing
from typing import Any, TypeVar, overload

import msgpack
import numpy as np

from runtime.errors import TrailflowError
from runtime.messages import Header, Message, field_types, message_type

MAGIC = b"TF"
FORMAT = 1
NDARRAY_EXT = 1
_PREFIX = struct.Struct("<2sBBI")
_ALIGN = 8

M = TypeVar("M", bound=Message)


class MessageError(TrailflowError):
    """Base of decoding errors: the host counts them and drops the message."""


class DecodeError(MessageError):
    """The bytes are not a trailflow message."""


class SchemaMismatch(MessageError):
    """A well-formed message of another schema or version than the port expects."""


class _Encoder:
    """One message's envelope packer; collects array buffers to append after the envelope."""

    def __init__(self) -> None:
        self.start()

    def start(self) -> None:
        """Begin a message: no buffers yet."""
        self.buffers: list[memoryview] = []
        self.offset = 0

    def array_meta(self, obj: np.ndarray) -> bytes:
        """Queue an array's bytes after the envelope; its ext payload ``(dtype, shape, offset, nbytes)``."""
        if obj.dtype.hasobject:
            raise TypeError("object arrays cannot be sent; use lists")
        a = obj if obj.flags.c_contiguous else np.ascontiguousarray(obj)
        buf = a.data.cast("B") if a.size else memoryview(b"")
        meta = _PACKERS.plain.pack([a.dtype.str, list(a.shape), self.offset, buf.nbytes])
        self.buffers.append(buf)
        pad = -buf.nbytes % _ALIGN
        if pad:
            self.buffers.append(memoryview(bytes(pad)))
        self.offset += buf.nbytes + pad
        return meta

    def default(self, obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            return msgpack.ExtType(NDARRAY_EXT, self.array_meta(obj))
        if isinstance(obj, np.generic):
            return obj.item()
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.name != "header"}
        if isinstance(obj, (set, frozenset)):
            return list(obj)
        raise TypeError(f"cannot encode {type(obj).__name__}")


_FIXEXT = {1: 0xD4, 2: 0xD5, 4: 0xD6, 8: 0xD7, 16: 0xD8}  # msgpack's one-byte ext headers, by data length


def _ext(code: int, data: bytes) -> bytes:
    """msgpack bytes of an ext value (what packing ``msgpack.ExtType(code, data)`` gives)."""
    n = len(data)
    fixed = _FIXEXT.get(n)
    if fixed is not None:
        return struct.pack("Bb", fixed, code) + data
    if n < 1 << 8:
        return struct.pack(">BBb", 0xC7, n, code) + data
    if n < 1 << 16:
        return struct.pack(">BHb", 0xC8, n, code) + data
    return struct.pack(">BIb", 0xC9, n, code) + data


class _Packers(threading.local):
    """Per-thread msgpack packers: building one per message cost more than the packing."""

    def __init__(self) -> None:
        self.encoder = _Encoder()  # restarted for each message encoded on this thread
        self.envelope = msgpack.Packer(default=self.encoder.default, use_bin_type=True)
        self.plain = msgpack.Packer(use_bin_type=True)


_PACKERS = _Packers()


class _Plan:
    """What decoding and encoding a message class needs, worked out once per class (the hot path)."""

    def __init__(self, cls: type[Message]):
        self.kinds = field_types(cls)
        self.names = tuple(self.kinds)
        self.builders = {k: hint for k, hint in self.kinds.items() if _needs_build(hint)}
        plain = msgpack.Packer(use_bin_type=True)
        # the envelope's fixed parts: the 5-list's header, schema and version; the body map's header; field names
        self.head = b"\x95" + plain.pack(cls.SCHEMA) + plain.pack(cls.VERSION)
        self.map_head = plain.pack_map_header(len(self.names))
        self.packed_names = tuple(plain.pack(n) for n in self.names)
        # every field given and no __post_init__ of its own: decoding may fill the instance directly
        self.direct = cls.__post_init__ is Message.__post_init__ and not hasattr(cls, "__slots__")


_PLANS: dict[type, _Plan] = {}


def _plan(cls: type[Message]) -> _Plan:
    plan = _PLANS.get(cls)
    if plan is None:
        plan = _PLANS[cls] = _Plan(cls)
    return plan


def _needs_build(hint: Any) -> bool:
    """True if a decoded value of this type hint is not yet what the field holds (see :func:`_build`)."""
    if isinstance(hint, type):
        return dataclasses.is_dataclass(hint)
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(dataclasses.is_dataclass(a) for a in typing.get_args(hint))
    if origin is tuple:
        return True
    if origin in (list, dict):
        args = typing.get_args(hint)
        return bool(args) and dataclasses.is_dataclass(args[-1])
    return False


def encode(msg: Message) -> bytes:
    """Bytes of ``msg``, header first.

    The envelope is assembled from parts worked out once per class; only field values are packed
    per message, and top-level arrays skip msgpack's ``default`` hook.
    """
    h = msg.header
    plan = _plan(type(msg))
    enc = _PACKERS.encoder
    enc.start()
    pack = _PACKERS.envelope.pack
    parts = [plan.head, pack(h.seq), pack(h.stamp_ns), plan.map_head]
    for name, packed in zip(plan.names, plan.packed_names):
        value = getattr(msg, name)
        parts.append(packed)
        parts.append(_ext(NDARRAY_EXT, enc.array_meta(value)) if type(value) is np.ndarray else pack(value))
    envelope = b"".join(parts)
    pad = -(_PREFIX.size + len(envelope)) % _ALIGN
    head = _PREFIX.pack(MAGIC, FORMAT, 0, len(envelope)) + envelope + bytes(pad)
    return b"".join([head, *enc.buffers]) if enc.buffers else head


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


_DTYPES: dict[str, np.dtype] = {}  # by the name an array's metadata gives
_MAX_DTYPES = 64  # a sender cannot grow the cache without bound


def _unpack(data: bytes) -> list:
    if len(data) < _PREFIX.size:
        raise DecodeError(f"too short for a trailflow message ({len(data)} bytes)")
    magic, fmt, _, n = _PREFIX.unpack_from(data)
    if magic != MAGIC or fmt != FORMAT:
        raise DecodeError("not a trailflow message (bad magic or format)")
    start = _PREFIX.size
    base = start + n + (-(start + n) % _ALIGN)
    if base > len(data):
        raise DecodeError("truncated message")

    def ext_hook(code: int, meta: bytes) -> Any:
        if code != NDARRAY_EXT:
            return msgpack.ExtType(code, meta)
        name, shape, offset, nbytes = msgpack.unpackb(meta)
        dtype = _DTYPES.get(name)
        if dtype is None:
            dtype = np.dtype(name)
            if len(_DTYPES) < _MAX_DTYPES:
                _DTYPES[name] = dtype
        count = math.prod(shape)
        if count * dtype.itemsize != nbytes or base + offset + nbytes > len(data):
            raise ValueError("array bounds do not match the payload")
        a = np.frombuffer(data, dtype=dtype, count=count, offset=base + offset)
        return a if len(shape) == 1 else a.reshape(shape)

    try:
        obj = msgpack.unpackb(memoryview(data)[start : start + n], ext_hook=ext_hook, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise DecodeError(f"bad envelope: {type(exc).__name__}: {exc}") from None
    if (
        type(obj) is not list
        or len(obj) != 5
        or type(obj[0]) is not str
        or not (isinstance(obj[1], int) and isinstance(obj[2], int) and isinstance(obj[3], int))
        or type(obj[4]) is not dict
    ):
        raise DecodeError("not a trailflow message (expected [schema, version, seq, stamp, body])")
    return obj


@overload
def decode(data: bytes) -> Message: ...
@overload
def decode(data: bytes, expected: type[M]) -> M: ...
def decode(data: bytes, expected: type[Message] | None = None) -> Message:
    """Message from bytes; with ``expected``, refuse any other schema or version."""
    schema, version, seq, stamp, body = _unpack(data)
    if expected is not None:
        if schema != expected.SCHEMA or version != expected.VERSION:
            raise SchemaMismatch(f"got {schema} v{version}, port expects {expected.SCHEMA} v{expected.VERSION}")
        cls = expected
    else:
        found = message_type(schema)
        if found is None:
            raise SchemaMismatch(f"unknown schema {schema!r} (is the module defining it imported?)")
        if version != found.VERSION:
            raise SchemaMismatch(f"got {schema} v{version}, this build knows v{found.VERSION}")
        cls = found
    plan = _plan(cls)
    if not body.keys() <= plan.kinds.keys():
        raise DecodeError(f"{schema}: unknown fields {sorted(set(body) - set(plan.kinds))}")
    for k, hint in plan.builders.items():
        if k in body:
            body[k] = _build(hint, body[k])
    header = Header(schema, version, seq, stamp)
    if plan.direct and len(body) == len(plan.names):  # what __init__ would do, without its defaults
        msg = cls.__new__(cls)
        msg.__dict__.update(body)
        msg.header = header
        return msg
    try:
        msg = cls(**body)
    except TypeError as exc:
        raise DecodeError(f"{schema}: {exc}") from None
    msg.header = header
    return msg
