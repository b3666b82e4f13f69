"""The message codec: round trips, zero-copy arrays, and specific errors for bad bytes."""

from __future__ import annotations

import numpy as np
import pytest

from runtime import codec
from runtime.messages import Blob, Count, EndOfStream, Message, PortStats, Stats, message


@message("test.Nested", version=2)
class Nested(Message):
    items: list[PortStats]
    table: dict[str, PortStats]
    maybe: PortStats | None = None
    pair: tuple[float, float] = (0.0, 0.0)


def test_round_trip_keeps_header_and_values():
    m = Count(value=7, payload=b"abc")
    m.header.seq, m.header.stamp_ns = 3, 123
    back = codec.decode(codec.encode(m), Count)
    assert back == m
    assert (back.header.schema, back.header.version, back.header.seq, back.header.stamp_ns) == (
        "trailflow.Count",
        1,
        3,
        123,
    )


@pytest.mark.parametrize("dtype", ["uint8", "int16", "float32", "float64", "bool", ">i4"])
def test_arrays_of_any_dtype_and_shape(dtype):
    a = (np.arange(24).reshape(2, 3, 4) % 2).astype(dtype)
    back = codec.decode(codec.encode(Blob(data=a)))
    assert back.data.dtype == a.dtype and back.data.shape == a.shape
    np.testing.assert_array_equal(back.data, a)


def test_decoded_arrays_are_views_of_the_received_bytes():
    frame = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    back = codec.decode(codec.encode(Blob(data=frame)))
    assert not back.data.flags.owndata and not back.data.flags.writeable  # no copy was made
    np.testing.assert_array_equal(back.data, frame)


def test_non_contiguous_arrays_are_sent_contiguous():
    a = np.arange(20.0).reshape(4, 5)[:, ::2]
    np.testing.assert_array_equal(codec.decode(codec.encode(Blob(data=a))).data, a)


def test_nested_dataclasses_are_rebuilt_from_type_hints():
    m = Nested(
        items=[PortStats(messages=1)], table={"a": PortStats(drops=2)}, maybe=PortStats(rate_hz=3.0), pair=(1.0, 2.0)
    )
    back = codec.decode(codec.encode(m), Nested)
    assert back == m and isinstance(back.items[0], PortStats) and isinstance(back.table["a"], PortStats)
    assert back.pair == (1.0, 2.0)


def test_stats_round_trip():
    s = Stats(operator="x", inputs={"in": PortStats(messages=4, latency_p50_ms=1.5)})
    assert codec.decode(codec.encode(s), Stats) == s


def test_wrong_schema_and_wrong_version_are_schema_mismatches():
    data = codec.encode(Count(value=1))
    with pytest.raises(codec.SchemaMismatch):
        codec.decode(data, EndOfStream)
    forged = data.replace(b"trailflow.Count\x01", b"trailflow.Count\x07", 1)
    assert forged != data
    with pytest.raises(codec.SchemaMismatch):
        codec.decode(forged, Count)


def test_random_bytes_always_raise_a_message_error():
    rng = np.random.default_rng(1)
    good = codec.encode(Blob(data=np.arange(10)))
    refused = 0
    for i in range(10_000):
        if i % 2:
            data = rng.bytes(int(rng.integers(0, 300)))
        else:  # corrupt a valid message: harder than pure noise
            b = bytearray(good)
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
            data = bytes(b[: int(rng.integers(1, len(b) + 1))])
        try:
            codec.decode(data)  # any exception other than MessageError fails the test
        except codec.MessageError:
            refused += 1
    assert refused >= 5_000  # all the noise, and most corruptions


def test_unknown_fields_are_refused():
    with pytest.raises(codec.DecodeError):
        codec.decode(codec.encode(Count(value=1)).replace(b"\xa5value", b"\xa5valuf"))


def test_a_batch_splits_into_its_messages_in_order_with_arrays_as_views():
    sent = [Blob(data=np.arange(n, dtype=np.float32)) for n in (0, 1, 5, 33)] + [Count(value=9)]
    for i, m in enumerate(sent):
        m.header.seq = i
    batch = codec.encode_batch([codec.encode(m) for m in sent])
    parts = codec.messages(batch)
    back = [codec.decode(p) for p in parts]
    assert [type(b) for b in back] == [type(m) for m in sent]
    assert [b.header.seq for b in back] == list(range(len(sent)))
    for b, m in zip(back[:4], sent[:4]):
        np.testing.assert_array_equal(b.data, m.data)
        assert b.data.base is not None and not b.data.flags.writeable  # a view of the batch's bytes
    assert back[4] == sent[4]
    single = codec.encode(sent[0])
    assert codec.messages(single) == [single]  # not a batch: the sample is its one message
    with pytest.raises(codec.DecodeError):
        codec.decode(batch)  # a batch is not a message: a recovered input counts it as malformed


def test_a_truncated_batch_is_a_decode_error():
    batch = codec.encode_batch([codec.encode(Count(value=i)) for i in range(3)])
    for cut in (9, 20, len(batch) - 9):
        with pytest.raises(codec.DecodeError):
            codec.messages(batch[:cut])
