"""msgpack encoding of messages, with numpy arrays carried out of band.

Wire layout::

    b"TF" | u8 format | u8 reserved | u32 envelope length | envelope | array buffers

The envelope is msgpack ``[schema, version, seq, stamp_ns, body]`` where ``body`` maps field
names to values; nested dataclasses are maps, rebuilt from the field's type hint on decode. An
array in the envelope is ext type 1 ``(dtype, shape, offset, nbytes)`` pointing at its raw
C-ordered bytes after the envelope (8-byte aligned). Encoding copies each array once into the
payload; decoding makes each array a view of the received bytes (no copy; read-only).

A batch carries several messages in one sample (a fast producer's small messages, see
:mod:`runtime.batching`)::

    b"TF" | u8 2 | u8 reserved | u32 count k | k x u32 length | padding to 8 | k messages, each padded to 8

:func:`messages` splits a sample into the messages it carries, a batch or not.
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
BATCH = 2  # the format byte of a batch
NDARRAY_EXT = 1
_PREFIX = struct.Struct("<2sBBI")
_ALIGN = 8

M = TypeVar("M", bound=Message)
Buffer = bytes | memoryview  # a received sample, or one message of a batch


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
        return _array_meta(*self._queue(obj))

    def array_ext(self, obj: np.ndarray) -> bytes:
        """Like :meth:`array_meta`, but the whole msgpack ext value (cached: a stream repeats its layouts)."""
        a, offset = self._queue(obj)
        key = (a.dtype.str, a.shape, offset)
        ext = _ARRAY_EXTS.get(key)
        if ext is None:
            ext = _ext(NDARRAY_EXT, _array_meta(a, offset))
            if len(_ARRAY_EXTS) < _MAX_ARRAY_EXTS:
                _ARRAY_EXTS[key] = ext
        return ext

    def _queue(self, obj: np.ndarray) -> tuple[np.ndarray, int]:
        """Queue an array's bytes (padded) after the envelope: the array as sent, and its offset there."""
        if obj.dtype.hasobject:
            raise TypeError("object arrays cannot be sent; use lists")
        a = obj if obj.flags.c_contiguous else np.ascontiguousarray(obj)
        offset = self.offset
        self.buffers.append(a.data.cast("B") if a.size else memoryview(b""))
        pad = -a.nbytes % _ALIGN
        if pad:
            self.buffers.append(_PADDING[pad])
        self.offset += a.nbytes + pad
        return a, offset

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


def _array_meta(a: np.ndarray, offset: int) -> bytes:
    return _PACKERS.plain.pack([a.dtype.str, list(a.shape), offset, a.nbytes])


_ARRAY_EXTS: dict[tuple[str, tuple[int, ...], int], bytes] = {}  # by (dtype, shape, offset)
_MAX_ARRAY_EXTS = 256
_PADDING = [memoryview(bytes(n)) for n in range(_ALIGN)]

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
        self.packed_fields = tuple((n, plain.pack(n)) for n in self.names)  # (name, its msgpack bytes)
        self.cls = cls
        self.fields = frozenset(self.names)
        # no __post_init__ of its own: when every field is given, decoding may fill the instance directly
        self.direct = cls.__post_init__ is Message.__post_init__ and not hasattr(cls, "__slots__")

    def build(self, body: dict[str, Any], header: Header) -> Message:
        """The message of a decoded body (a map the decoder made: it becomes the instance's own)."""
        if not body.keys() <= self.fields:
            raise DecodeError(f"{self.cls.SCHEMA}: unknown fields {sorted(set(body) - self.fields)}")
        for k, hint in self.builders.items():
            if k in body:
                body[k] = _build(hint, body[k])
        if self.direct and len(body) == len(self.names):  # what __init__ would do, without its defaults
            msg = self.cls.__new__(self.cls)
            msg.__dict__ = body
        else:
            try:
                msg = self.cls(**body)
            except TypeError as exc:
                raise DecodeError(f"{self.cls.SCHEMA}: {exc}") from None
        msg.header = header
        return msg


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
    packers = _PACKERS
    enc = packers.encoder
    enc.start()
    pack = packers.envelope.pack
    parts = [plan.head, pack(h.seq), pack(h.stamp_ns), plan.map_head]
    for name, packed in plan.packed_fields:
        value = getattr(msg, name)
        parts.append(packed)
        parts.append(enc.array_ext(value) if type(value) is np.ndarray else pack(value))
    envelope = b"".join(parts)
    n = len(envelope)
    return b"".join([_PREFIX.pack(MAGIC, FORMAT, 0, n), envelope, _PADDING[-(_PREFIX.size + n) % _ALIGN], *enc.buffers])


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


def peek_header(data: Buffer) -> Header:
    """The header of an encoded message without building its body (raises DecodeError)."""
    schema, version, seq, stamp, _ = _unpack(data)
    return Header(schema, version, seq, stamp)


_COUNT = struct.Struct("<I")


def encode_batch(parts: list[bytes]) -> bytes:
    """One sample carrying the encoded messages ``parts``, in order (see :func:`messages`)."""
    head = _PREFIX.pack(MAGIC, BATCH, 0, len(parts)) + struct.pack(f"<{len(parts)}I", *map(len, parts))
    out: list[bytes | memoryview] = [head, _PADDING[-len(head) % _ALIGN]]
    for part in parts:
        out.append(part)
        out.append(_PADDING[-len(part) % _ALIGN])
    return b"".join(out)


def is_batch(data: Buffer) -> bool:
    return len(data) >= _PREFIX.size and data[2] == BATCH and data[:2] == MAGIC


def messages(data: Buffer) -> list[Buffer]:
    """The encoded messages a sample carries: its parts if it is a batch, else itself (raises DecodeError)."""
    if not is_batch(data):
        return [data]
    (count,) = _COUNT.unpack_from(data, 4)
    start = _PREFIX.size + 4 * count
    if start > len(data):
        raise DecodeError("truncated batch")
    lengths = struct.unpack_from(f"<{count}I", data, _PREFIX.size)
    view = memoryview(data)
    parts: list[Buffer] = []
    at = start + (-start % _ALIGN)
    for n in lengths:
        if at + n > len(data):
            raise DecodeError("truncated batch")
        parts.append(view[at : at + n])
        at += n + (-n % _ALIGN)
    return parts


def messages_or_sample(data: Buffer) -> list[Buffer]:
    """:func:`messages`, or the sample itself when it is a malformed batch: for tools that count or
    keep what does not decode, a message at a time, rather than drop it."""
    try:
        return messages(data)
    except DecodeError:
        return [data]


ArraySpec = tuple[np.dtype, tuple[int, ...], int, int]  # dtype, shape, offset after the envelope, nbytes
_ARRAY_SPECS: dict[bytes, ArraySpec] = {}  # by an array's ext payload: it repeats message after message
_MAX_ARRAY_SPECS = 256  # a sender cannot grow the cache without bound


def _array_spec(meta: bytes) -> ArraySpec:
    """What an array's ext payload ``(dtype, shape, offset, nbytes)`` says, checked (raises on nonsense)."""
    spec = _ARRAY_SPECS.get(meta)
    if spec is None:
        name, dims, offset, nbytes = msgpack.unpackb(meta)
        dtype = np.dtype(name)
        shape = tuple(dims)
        if (
            dtype.hasobject
            or not all(type(d) is int and d >= 0 for d in shape)
            or type(offset) is not int
            or offset < 0
            or math.prod(shape) * dtype.itemsize != nbytes
        ):
            raise ValueError("array metadata does not add up")
        spec = (dtype, shape, offset, nbytes)
        if len(_ARRAY_SPECS) < _MAX_ARRAY_SPECS:
            _ARRAY_SPECS[meta] = spec
    return spec


def _unpack(data: Buffer) -> list:
    """The envelope ``[schema, version, seq, stamp, body]``, arrays wrapped in place (raises DecodeError)."""
    size = len(data)
    if size < _PREFIX.size:
        raise DecodeError(f"too short for a trailflow message ({size} bytes)")
    magic, fmt, _, n = _PREFIX.unpack_from(data)
    if magic != MAGIC or fmt != FORMAT:
        raise DecodeError("not a trailflow message (bad magic or format)")
    start = _PREFIX.size
    base = start + n + (-(start + n) % _ALIGN)
    if base > size:
        raise DecodeError("truncated message")

    def ext_hook(code: int, meta: bytes) -> Any:
        if code != NDARRAY_EXT:
            return msgpack.ExtType(code, meta)
        dtype, shape, offset, nbytes = _array_spec(meta)
        if base + offset + nbytes > size:
            raise ValueError("array bounds do not match the payload")
        return np.ndarray(shape, dtype, data, base + offset)  # a view of the received bytes

    try:
        obj = msgpack.unpackb(memoryview(data)[start : start + n], ext_hook=ext_hook, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise DecodeError(f"bad envelope: {type(exc).__name__}: {exc}") from None
    if type(obj) is not list or len(obj) != 5:
        raise DecodeError("not a trailflow message (expected [schema, version, seq, stamp, body])")
    schema, version, seq, stamp, body = obj
    if type(schema) is not str or type(version) is not int or type(seq) is not int or type(stamp) is not int:
        raise DecodeError("not a trailflow message (bad header)")
    if type(body) is not dict:
        raise DecodeError("not a trailflow message (the body is not a map)")
    return obj


@overload
def decode(data: Buffer) -> Message: ...
@overload
def decode(data: Buffer, expected: type[M]) -> M: ...
def decode(data: Buffer, expected: type[Message] | None = None) -> Message:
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
    return _plan(cls).build(body, Header(schema, version, seq, stamp))
