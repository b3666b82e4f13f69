"""Batching a fast producer's small messages: when they go out together, alone, and in what order."""

from __future__ import annotations

import threading
import time

from runtime import batching, codec
from runtime.messages import Count

HOLD_S = 0.2  # longer than the batcher's own: a loaded machine must not split a test's burst


class Puts:
    """What a Batcher put: (the messages' values, first seq), in order."""

    def __init__(self) -> None:
        self.got: list[tuple[list[int], int]] = []
        self._cond = threading.Condition()

    def __call__(self, payload: bytes, seq: int) -> None:
        with self._cond:
            self.got.append(([codec.decode(p).value for p in codec.messages(payload)], seq))
            self._cond.notify_all()

    def values(self) -> list[int]:
        return [v for vs, _ in self.got for v in vs]

    def wait_for(self, n: int, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.values()) >= n, timeout)


def small(i: int) -> bytes:
    return codec.encode(Count(value=i))


def test_a_burst_goes_out_in_full_batches_in_order_and_its_tail_after_the_hold_time():
    puts = Puts()
    b = batching.Batcher(puts, hold_s=HOLD_S)
    n = batching.MAX_MESSAGES * 2 + 5
    for i in range(n):
        b.send(small(i), i)
    sent = time.monotonic()
    assert [len(vs) for vs, _ in puts.got] == [1, batching.MAX_MESSAGES, batching.MAX_MESSAGES]  # the first alone
    assert puts.wait_for(n, 5)
    assert time.monotonic() - sent < HOLD_S + 1.0
    assert puts.values() == list(range(n))
    assert [seq for _, seq in puts.got] == [vs[0] for vs, _ in puts.got]  # each put numbered by its first message
    b.close()


def test_after_a_quiet_spell_a_message_goes_alone_at_once():
    puts = Puts()
    b = batching.Batcher(puts, hold_s=0.01)
    for i in range(3):
        b.send(small(i), i)
        assert puts.got[-1] == ([i], i)  # put before send returned: no wait for company
        time.sleep(0.02)  # the quiet spell
    b.close()


def test_a_large_message_goes_alone_after_the_small_ones_before_it():
    puts = Puts()
    b = batching.Batcher(puts, hold_s=HOLD_S)
    b.send(small(0), 0)
    b.send(small(1), 1)
    b.send(codec.encode(Count(value=2, payload=bytes(batching.LARGE))), 2)
    assert puts.got == [([0], 0), ([1], 1), ([2], 2)]
    b.close()


def test_flush_and_close_put_what_waits():
    puts = Puts()
    b = batching.Batcher(puts, hold_s=HOLD_S)
    for i in range(3):
        b.send(small(i), i)
    b.flush()
    assert puts.values() == [0, 1, 2]
    b.send(small(3), 3)
    b.close()
    assert puts.values() == [0, 1, 2, 3]


def test_a_put_that_fails_off_the_producers_thread_is_logged_not_raised(caplog):
    def put(payload: bytes, seq: int) -> None:
        if seq:
            raise RuntimeError("session closed")

    b = batching.Batcher(put, "output out", hold_s=HOLD_S)
    b.send(small(0), 0)  # alone: puts
    b.send(small(1), 1)  # waits for company
    b.send(small(2), 2)
    b.close()
    assert "output out: 2 message(s) could not be put: session closed" in caplog.text
