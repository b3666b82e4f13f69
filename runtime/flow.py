"""Back-pressure for lossless (``block``) links, without ever blocking a Zenoh callback.

A Zenoh callback runs on one of Zenoh's own threads: holding it while a slow operator drains
its queue stalls everything else on that link, and after Zenoh's congestion timeout (a few
seconds) the link is closed and what was in flight is lost. So a lossless input queues in the
callback without dropping, and the producer is held back by credit, as in TCP's window: the
consumer reports how far it has handled the stream (the header ``seq`` of its latest message,
plus one), and the producer's ``send()`` waits, on the operator's own thread, while it is too far
ahead of any lossless consumer. A waiting producer stops handling its own inputs, so they fill in
turn and the pause travels up the graph to the source.

Too far ahead is ``queue_size`` messages, or, for small messages, :data:`CREDIT_BYTES` of them in
flight (at most :data:`MAX_AHEAD`): a window of a few messages would cap a stream of small ones at
a few per credit round trip, while a few large ones are all the memory a slow consumer should
hold. So a slow consumer's queue holds ``queue_size`` messages, or if that is less, about
:data:`CREDIT_BYTES` in at most :data:`MAX_AHEAD` messages.

Reports repeat with the host's stats (every second). A consumer not heard from for
:data:`EXPIRY_S` no longer holds its producer (it died or was cut off; a recovered link re-fetches
what it missed). A consumer that has handled nothing yet reports ``ready``: it counts from the
producer's next message, so a restarted consumer never waits for messages sent before it, and
it holds the producer for at most :data:`EXPIRY_S` until it reports progress.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from runtime import keys

EXPIRY_S = 3.0  # three missed reports
CREDIT_BYTES = 256 * 1024  # beyond queue_size, a consumer may have this much in flight...
MAX_AHEAD = 1024  # ...in at most this many messages (a slow consumer's lag, in messages)
PRIORITY = zenoh.Priority.INTERACTIVE_HIGH  # ahead of the data it regulates


class InputValve:
    """Consumer side of one lossless input: reports how much of the stream it has handled."""

    def __init__(self, session: zenoh.Session, namespace: str, producer: str, port: str, consumer: str, window: int):
        self.window = window
        self._step = max(1, window // 4)  # report every few messages, not every one
        self._handled: int | None = None  # seq + 1 of the latest handled message
        self._reported = 0
        self._unreported_bytes = 0  # handled since the latest report
        self._lock = threading.Lock()  # the counters
        self._send = threading.Lock()  # the publisher: one put at a time, none once closed
        self._closed = False
        self._publisher = session.declare_publisher(
            keys.flow(namespace, producer, port, consumer),
            priority=PRIORITY,
            express=True,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self.report()

    def handled(self, seq: int, size: int) -> None:
        """Message ``seq`` (``size`` bytes) is handled: report once a quarter of what the producer may
        have in flight is (its count window or MAX_AHEAD, whichever is larger, or CREDIT_BYTES):
        it waits only beyond both, so it never waits for a report that is not coming, and small
        messages are reported a few hundred at a time."""
        with self._lock:
            self._handled = seq + 1
            self._unreported_bytes += size
            n = self._handled - self._reported
            if n < max(self.window, MAX_AHEAD) // 4 and (n < self._step or self._unreported_bytes < CREDIT_BYTES // 4):
                return
        self.report()

    def report(self) -> None:
        """Send the credit report (the host's stats thread and the operator's thread both do)."""
        with self._send:
            if self._closed:
                return
            with self._lock:
                handled = self._handled
                if handled is not None:
                    self._reported = handled
                    self._unreported_bytes = 0
            self._publisher.put(b"ready %d" % self.window if handled is None else b"%d %d" % (handled, self.window))

    def close(self) -> None:
        """Undeclare the publisher once no report is being sent: zenoh's publisher refuses to be
        undeclared while another thread puts on it (``RuntimeError: Already borrowed``, a slam
        host crashed at shutdown so), and a report after this is dropped."""
        with self._send:
            self._closed = True
            self._publisher.undeclare()


class OutputGate:
    """Producer side of one output: ``admit(seq, size)`` returns once every lossless consumer has room."""

    def __init__(self, session: zenoh.Session, namespace: str, producer: str, port: str, expected: dict[str, int]):
        self._lock = threading.Lock()  # taken directly on the hot path (a Condition's own `with` is Python code)
        self._cond = threading.Condition(self._lock)
        self._next_seq = 0
        self._sent = 0  # bytes admitted so far
        self._last_size = 0
        self._before: list[tuple[int, int]] = [(-1, 0)] * MAX_AHEAD  # [seq % MAX_AHEAD]: (seq, bytes sent before it)
        # the dataflow's lossless consumers hold the producer from its first message on, before any
        # report: they started first, and their "ready" may have gone out before this subscriber
        self._consumers = {c: _Credit(0, window, None, ready=True) for c, window in expected.items()}
        self.waited_s = 0.0
        self._subscriber = session.declare_subscriber(keys.flow(namespace, producer, port), self._on_report)

    def _on_report(self, sample: zenoh.Sample) -> None:
        consumer = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            handled, room = sample.payload.to_bytes().split()
            mark, window = (None if handled == b"ready" else int(handled)), int(room)
        except ValueError:
            return  # not a report of ours: ignore it
        with self._cond:
            known = self._consumers.get(consumer)
            if mark is not None:
                credit = _Credit(mark, window, time.monotonic(), ready=False)
            elif known is not None and known.ready:  # still nothing handled: no fresher than before
                credit = known
            else:  # new, or restarted: it counts from the next message on
                credit = _Credit(self._next_seq, window, None, ready=True)
            self._consumers[consumer] = credit
            self._cond.notify_all()

    def _has_room(self, c: _Credit, seq: int, size: int) -> bool:
        """``seq`` is within ``c``'s window, or small enough to go with what ``c`` has in flight."""
        ahead = seq - c.handled
        if ahead < c.window:
            return True
        if ahead >= MAX_AHEAD:
            return False
        first, before = self._before[c.handled % MAX_AHEAD]
        return first == c.handled and self._sent - before + size <= CREDIT_BYTES

    def _blocked_for(self, seq: int, size: int) -> float | None:
        """None when every live consumer has room for ``seq``, else when the first report expires."""
        full = [c for c in self._consumers.values() if not self._has_room(c, seq, size)]
        if not full:  # the hot path: no clock read
            return None
        now = time.monotonic()
        heard = []
        for c in full:
            if c.heard is None:  # never heard from: it gets EXPIRY_S from now, like a silent one
                c.heard = now
            if now - c.heard < EXPIRY_S:
                heard.append(c.heard)
        return min(heard) + EXPIRY_S - now if heard else None

    def full(self, seq: int) -> bool:
        """Whether ``seq`` would wait (taken to be as large as the message before it)."""
        with self._lock:
            return self._blocked_for(seq, self._last_size) is not None

    def admit(
        self,
        seq: int,
        size: int,
        stopping: threading.Event,
        wait: bool = True,
        before_wait: Callable[[], None] | None = None,
    ) -> None:
        """Return when message ``seq`` (``size`` bytes) may go; at once with ``wait=False`` (in a Zenoh
        callback). ``before_wait`` runs, without the lock, before waiting (puts what a batch holds)."""
        with self._lock:
            if wait and self._blocked_for(seq, size) is not None:
                if before_wait is not None:
                    self._lock.release()
                    try:
                        before_wait()
                    finally:
                        self._lock.acquire()
                started = time.monotonic()
                while not stopping.is_set():
                    timeout = self._blocked_for(seq, size)
                    if timeout is None:
                        break
                    self._cond.wait(timeout)
                self.waited_s += time.monotonic() - started
            self._before[seq % MAX_AHEAD] = (seq, self._sent)
            self._sent += size
            self._last_size = size
            self._next_seq = seq + 1

    def close(self) -> None:
        self._subscriber.undeclare()


@dataclass
class _Credit:
    handled: int  # seq + 1 of the consumer's latest handled message
    window: int  # its queue_size
    heard: float | None  # monotonic time of its latest report (None: none yet)
    ready: bool  # it reported "ready" (nothing handled yet)
