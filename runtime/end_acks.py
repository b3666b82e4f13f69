"""The end-of-stream handshake: a finished producer keeps its session until its consumers have the end.

``put`` returns once a sample is in the session's transmit queue, not on the wire, and closing a
session drains that queue only as long as the link takes it: behind a slow consumer (its socket
full) the end-of-stream marker died with the session, and the graph never finished. So every
consumer acknowledges the end of each of its inputs on ``@ack/<producer>/<port>/<consumer>``, and
the producer waits for all of them (at most its outputs' ``linger_s``) before it closes. A plain
input acknowledges the marker as it arrives; a recovered input once it has handled it, so that the
producer's cache and log stay up for a consumer that restarts before the end (:mod:`runtime.recovery`).
Feedback consumers are not waited for: their loop ends after the producer does. Nor is a consumer
on a plain link that is not running when the producer ends (it never came up, or died): it can
take no marker, and when it comes back it subscribes afresh; a recovering one is waited for, the
producer's cache and log being what it catches up from once restarted.
"""

from __future__ import annotations

import threading
import time

import zenoh

from runtime import keys


class EndAcks:
    """Producer side: which consumers have not acknowledged the end of which output yet.

    A consumer that failed for good (the launcher holds a ``@gone`` token for it,
    :mod:`runtime.failures`) will not: it is not waited for.
    """

    def __init__(
        self,
        session: zenoh.Session,
        namespace: str,
        operator: str,
        consumers: dict[str, list[str]],
        plain: set[tuple[str, str]],
    ):
        self.waiting = {(port, c) for port, cs in consumers.items() for c in cs}
        self._plain = plain  # (port, consumer) of plain links: waited for only while the consumer runs
        self._session, self._namespace = session, namespace
        self._running: set[str] = set()  # operators whose @alive token is up, as the subscription tells
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._check()
        self._subs = []
        if self.waiting:
            self._subs = [
                session.declare_subscriber(keys.ack(namespace, operator, "*"), self._on_ack),
                session.liveliness().declare_subscriber(keys.gone(namespace), self._on_gone, history=True),
                session.liveliness().declare_subscriber(keys.alive(namespace), self._on_alive, history=True),
            ]

    def _on_ack(self, sample: zenoh.Sample) -> None:
        port, consumer = str(sample.key_expr).rsplit("/", 2)[-2:]
        with self._lock:
            self.waiting.discard((port, consumer))
            self._check()

    def _on_gone(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._forget(keys.split_alive(str(sample.key_expr))[1], plain_only=False)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        operator = keys.split_alive(str(sample.key_expr))[1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._running.add(operator)
            else:
                self._running.discard(operator)
        if sample.kind == zenoh.SampleKind.DELETE:
            self._forget(operator, plain_only=True)

    def _forget(self, consumer: str, plain_only: bool) -> None:
        """Stop waiting for ``consumer`` (on its plain links only, or on all)."""
        with self._lock:
            self.waiting = {w for w in self.waiting if w[1] != consumer or (plain_only and w not in self._plain)}
            self._check()

    def _drop_stopped_plain_consumers(self) -> None:
        """Once, at the end: a plain consumer is taken as not running only when the subscription has
        no token for it and a query of the tokens as they are now (which a loaded machine may cut
        short) has none either; waiting for one that is running is what must not be missed."""
        with self._lock:
            absent = {c for _, c in self.waiting & self._plain} - self._running
        if not absent:
            return
        running = {
            keys.split_alive(str(r.ok.key_expr))[1]
            for r in self._session.liveliness().get(keys.alive(self._namespace), timeout=2.0)
            if r.ok is not None
        }
        for consumer in absent - running:
            self._forget(consumer, plain_only=True)

    def _check(self) -> None:
        if not self.waiting:
            self._done.set()

    def wait(self, until: float, abort: threading.Event) -> bool:
        """Wait for every acknowledgement until monotonic time ``until`` (or ``abort``); True if all came."""
        if self._plain and not self._done.is_set():
            self._drop_stopped_plain_consumers()
        while not self._done.is_set() and not abort.is_set():
            left = until - time.monotonic()
            if left <= 0:
                break
            self._done.wait(min(left, 0.2))
        return self._done.is_set()

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def acknowledge(session: zenoh.Session, namespace: str, producer: str, port: str, consumer: str) -> None:
    """Consumer side: tell ``producer`` that its stream on ``port`` has ended here."""
    session.put(keys.ack(namespace, producer, port, consumer), b"", congestion_control=zenoh.CongestionControl.BLOCK)
