"""Small messages of a fast producer go out several to a Zenoh put (:func:`runtime.codec.encode_batch`).

Each put costs both hosts more Python work than a small message itself: the put, the consumer's
sample callback and its bookkeeping. So on a lossless output, a message that follows the port's
previous put within :data:`HOLD_S` waits for company: the batch goes out when it holds
:data:`MAX_MESSAGES` or :data:`MAX_BYTES`, when the producer would wait for credit, at the end of
the stream, or at the latest :data:`HOLD_S` after its first message (a flusher thread). A message
sent after a quiet spell (every message of a stream slower than one per ``HOLD_S``), and every
large one, goes out alone at once, so latency at ordinary rates is what it was.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

from runtime import codec

log = logging.getLogger("trailflow.host")

HOLD_S = 0.0005  # puts closer together than this on one port are coalesced...
MAX_MESSAGES = 64  # ...up to this many messages
MAX_BYTES = 64 * 1024  # ...or this many bytes
LARGE = 8 * 1024  # a message this large goes alone: its put costs little beside it

Put = Callable[[bytes, int], None]  # (payload, number of the put's first message)


class Batcher:
    """The batch of one output port; ``put`` publishes one sample, in order with the port's others."""

    def __init__(self, put: Put, name: str = "batch", hold_s: float = HOLD_S):
        self._put = put
        self._hold_s = hold_s
        self._name = name
        self._lock = threading.Lock()  # held over each put, so that the port's puts keep their order
        self._wake = threading.Condition(self._lock)
        self._parts: list[bytes] = []  # the batch waiting to go out
        self._size = 0
        self._first = 0  # seq of its first message
        self._due = 0.0  # time.monotonic() by which it goes out
        self._last_put = -math.inf
        self._closed = False
        self._flusher: threading.Thread | None = None  # started with the first batch

    def send(self, payload: bytes, seq: int) -> None:
        with self._lock:
            parts = self._parts
            if parts:
                if len(payload) >= LARGE:  # alone, after the small ones before it
                    self._flush()
                    self._put_now(payload, seq, time.monotonic())
                    return
                parts.append(payload)
                self._size += len(payload)
                if len(parts) >= MAX_MESSAGES or self._size >= MAX_BYTES:
                    self._flush()
                return
            now = time.monotonic()
            if len(payload) >= LARGE or now - self._last_put >= self._hold_s:
                self._put_now(payload, seq, now)
                return
            parts.append(payload)
            self._size = len(payload)
            self._first = seq
            self._due = now + self._hold_s
            if self._flusher is None:
                self._flusher = threading.Thread(target=self._flush_when_due, daemon=True, name=self._name)
                self._flusher.start()
            self._wake.notify()

    def flush(self) -> None:
        """Put what waits, now."""
        with self._lock:
            self._flush()

    def close(self) -> None:
        """Put what waits (if the session still takes it), and stop the flusher."""
        with self._lock:
            self._flush_or_drop()
            self._closed = True
            self._wake.notify()
        if self._flusher is not None:
            self._flusher.join(1.0)

    def _put_now(self, payload: bytes, seq: int, now: float) -> None:
        self._last_put = now
        self._put(payload, seq)

    def _flush(self) -> None:
        """Put the batch, if any (caller holds the lock)."""
        parts = self._parts
        if parts:
            self._parts = []
            self._put_now(parts[0] if len(parts) == 1 else codec.encode_batch(parts), self._first, time.monotonic())

    def _flush_when_due(self) -> None:
        with self._lock:
            while not self._closed:
                if not self._parts:
                    self._wake.wait()
                    continue
                wait = self._due - time.monotonic()
                if wait > 0:
                    self._wake.wait(wait)
                    continue
                self._flush_or_drop()

    def _flush_or_drop(self) -> None:
        """:meth:`_flush` off the producer's thread, where a failed put has no operator to fail:
        what could not go out is logged (caller holds the lock)."""
        n = len(self._parts)
        try:
            self._flush()
        except Exception as exc:  # most likely the session is closing
            self._parts = []
            log.warning("%s: %d message(s) could not be put: %s", self._name, n, exc)
