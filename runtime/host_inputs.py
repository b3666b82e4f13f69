"""The input side of an operator host: one subscriber and one bounded queue per input port.

Samples are decoded in the Zenoh callback (a malformed message is counted and dropped without
reaching the operator), numbered in arrival order over all ports, then either handled at once
(see :meth:`runtime.host_dispatch.Dispatcher.deliver_now`) or queued for the dispatcher. A
recovered input (``recover`` in the YAML) uses an advanced subscriber, reads the producer's log
for what a cut or a restart lost, and journals what it handled (:mod:`runtime.recovery`); a
``block`` input reports its credit to the producer (:mod:`runtime.flow`).
"""

from __future__ import annotations

import collections
import itertools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh
import zenoh.ext as zext

from runtime import codec, end_acks, flow, recovery, speakers
from runtime.flatten import InputRecord, OperatorRecord
from runtime.messages import EndOfStream, Message, PortStats, message_type
from runtime.stats import LatencyWindow, RateMeter

log = logging.getLogger("trailflow.host")

ERROR_LOG_PERIOD_S = 5.0


@dataclass(slots=True)
class Item:
    """One arrival on one input port, numbered in arrival order over all ports."""

    order: int
    port: str
    msg: Message | None  # None: end of stream on this port
    received_ns: int
    origin: recovery.Origin | None = None  # (publisher, sample number) on a recovered input
    replay: bool = False  # handled by a previous instance already: outputs are muted
    size: int = 0  # bytes on the wire (a lossless input's credit counts them)


class InputQueue:
    """The queue of one input port: ``drop_oldest`` keeps ``queue_size`` messages and drops data,
    never an end-of-stream; ``block`` drops nothing and pauses the producer (see runtime.flow)."""

    def __init__(
        self,
        rec: InputRecord,
        expected: type[Message],
        cond: threading.Condition,
        journal: recovery.Journal | None,
        valve: flow.InputValve | None,
    ):
        self.rec = rec
        self.expected = expected
        self.items: collections.deque[Item] = collections.deque()
        self.cond = cond
        self.journal = journal  # on a recovered input
        self.valve = valve  # on a lossless input
        self.drops = 0
        self.decode_errors = 0
        self.foreign = 0  # samples from a session that does not speak for the producer (runtime.speakers)
        self.received = RateMeter()
        self.latency = LatencyWindow()
        self.ended = False
        self.handler_ewma_s = 0.0  # moving average of the operator's handling time for this port
        self.replayed = 0
        self._last_error_log = float("-inf")  # time.monotonic() of the latest malformed-message log line
        self._errors_since_log = 0  # malformed messages counted but not logged yet
        self._latest_error: Exception | None = None
        self._error_lock = threading.Lock()  # Zenoh's callbacks count, the stats thread reports

    def decode(self, payload: codec.Buffer) -> Message | None:
        """The message, or None after counting why it is not one for this port."""
        try:
            msg = codec.decode(payload)
            if not isinstance(msg, (self.expected, EndOfStream)):
                raise codec.SchemaMismatch(
                    f"got {msg.SCHEMA} v{msg.VERSION}, port expects {self.expected.SCHEMA} v{self.expected.VERSION}"
                )
            return msg
        except codec.MessageError as exc:
            self.note_decode_error(exc)
        except Exception as exc:  # decoding must never kill the host, whatever the bytes
            self.note_decode_error(codec.DecodeError(f"{type(exc).__name__}: {exc}"))
        return None

    def note_foreign(self) -> None:
        self.foreign += 1

    def push(self, item: Item) -> None:
        """Called in the Zenoh callback: never waits (a held callback stalls the whole link)."""
        with self.cond:
            if item.msg is not None and self.rec.queue_policy != "block" and len(self.items) >= self.rec.queue_size:
                for i, old in enumerate(self.items):
                    if old.msg is not None:
                        del self.items[i]
                        self.drops += 1
                        break
            self.items.append(item)
            self.cond.notify_all()

    def note_decode_error(self, exc: Exception) -> None:
        """Count it; log the first of a burst at once, the rest as a count (see :meth:`report_errors`)."""
        self.decode_errors += 1
        with self._error_lock:
            now = time.monotonic()
            if not self._errors_since_log and now - self._last_error_log >= ERROR_LOG_PERIOD_S:
                log.warning("input %s: dropped a malformed message: %s", self.rec.port, exc)
                self._last_error_log = now
            else:
                self._errors_since_log += 1
                self._latest_error = exc

    def report_errors(self, final: bool = False) -> None:
        """Log how many malformed messages followed the last one logged, at most every few seconds
        (at once if ``final``), so that a burst is one line at its start and a count after it."""
        with self._error_lock:
            now = time.monotonic()
            if not self._errors_since_log or (not final and now - self._last_error_log < ERROR_LOG_PERIOD_S):
                return
            log.warning(
                "input %s: ... and %d more malformed message(s) in the last %.0f s, latest: %s",
                self.rec.port,
                self._errors_since_log,
                now - self._last_error_log,
                self._latest_error,
            )
            self._last_error_log = now
            self._errors_since_log = 0

    def taking(self, item: Item, msg: Message) -> None:
        """The operator is about to handle ``msg`` (of ``item``): note the end of a replay, and the
        latency from the source stamp."""
        if self.replayed and not item.replay:
            log.info("input %s: replayed %d message(s) the previous instance had handled", item.port, self.replayed)
            self.replayed = 0
        stamp = msg.header.stamp_ns
        if stamp:
            self.latency.add((time.time_ns() - stamp) / 1e6)

    def handled(self, item: Item, msg: Message) -> None:
        """The operator has handled ``msg`` (of ``item``): journal it; credit the producer of a lossless input."""
        self.replayed += item.replay
        if self.journal is not None:
            self.journal.handled(item.origin)
        if self.valve is not None:
            self.valve.handled(msg.header.seq, item.size)

    def stats(self) -> PortStats:
        p50, p95 = self.latency.percentiles((50, 95))
        return PortStats(
            self.received.count,
            self.received.rate(),
            len(self.items),
            self.drops,
            self.decode_errors,
            foreign=self.foreign,
            latency_p50_ms=p50,
            latency_p95_ms=p95,
        )


DeliverNow = Callable[[InputQueue, list[Item]], int]  # handles items in the callback: how many (the rest are queued)


class Inputs:
    """Every input port of one host: subscribers, queues, and the arrival order over them.

    ``replay`` is the operator's ``REPLAY_ON_RESTART``: whether a recovered input re-delivers
    what a previous instance handled, or skips it.
    """

    def __init__(
        self,
        session: zenoh.Session,
        record: OperatorRecord,
        cond: threading.Condition,
        state_dir: str | None,
        replay: bool,
    ):
        self._session = session
        self._record = record
        self._replay = replay
        self._order = itertools.count(1)  # next() is atomic: Zenoh's callback threads number without a lock
        self._subscribers: list[zenoh.Subscriber | zext.AdvancedSubscriber] = []
        self._listeners: list[object] = []  # kept alive as long as their subscriber
        self.queues: dict[str, InputQueue] = {}
        self._speakers = speakers.Speakers(session, record.namespace, {r.source for r in record.inputs})
        for r in record.inputs:
            # a generic input (declared as Message, schema "") takes any message
            expected = message_type(r.schema) or Message
            journal = None
            if r.recover:
                journal = recovery.Journal(Path(state_dir) / f"recover-{r.port}.log" if state_dir else None)
            valve = None
            if r.queue_policy == "block":
                valve = flow.InputValve(session, record.namespace, r.source, r.source_port, record.id, r.queue_size)
            self.queues[r.port] = InputQueue(r, expected, cond, journal, valve)

    # ---- arrivals (Zenoh callbacks) ----
    def subscribe(self, deliver_now: DeliverNow) -> None:
        """Declare one subscriber per input; each arrival goes to ``deliver_now`` or its queue."""
        for queue in self.queues.values():
            self._subscribers.append(self._subscribe(queue, deliver_now))

    def _subscribe(self, queue: InputQueue, deliver_now: DeliverNow) -> zenoh.Subscriber | zext.AdvancedSubscriber:
        """A plain subscriber, or for a recovered input an advanced one guarded against gaps."""
        rec = queue.rec
        callback = self._on_sample(queue, deliver_now)
        if queue.journal is None:
            return self._session.declare_subscriber(rec.key, callback)
        journal = queue.journal

        def on_miss(n: int) -> None:
            log.info("input %s: %d message(s) past the producer's cache; reading its log", rec.port, n)

        def on_lost(n: int) -> None:
            queue.drops += n
            log.warning("input %s: lost %d message(s): neither the producer's cache nor its log had them", rec.port, n)

        # Subscribe first, then read the producer's log: what it published before the subscription
        # reached it is in the log, the rest comes live, and the journal drops what comes both ways.
        guard = recovery.GapGuard(callback, lambda: self._catch_up(queue), journal.expected, on_lost)
        sub, listener = recovery.subscriber(self._session, rec.key, rec.recover, guard, on_miss)
        self._listeners.append(listener)
        guard.refill_then_release()
        return sub

    def _on_sample(self, queue: InputQueue, deliver_now: DeliverNow) -> Callable[[zenoh.Sample], None]:
        source = queue.rec.source
        admitted = self._speakers

        def on_sample(sample: zenoh.Sample) -> None:
            who = speakers.source_of(sample, source)
            if admitted.admits(who):
                take(sample)
            else:
                admitted.hold(who, lambda: take(sample), queue.note_foreign)

        def take(sample: zenoh.Sample) -> None:
            now = time.time_ns()
            payload = sample.payload.to_bytes()
            if queue.journal is None and codec.is_batch(payload):  # a recovered output never batches
                take_batch(payload, now)
                return
            msg = queue.decode(payload)
            if msg is None:
                if queue.journal is not None:  # its number was used: the next one is no gap to refill
                    queue.journal.admit(recovery.origin(sample))
                return
            where = recovery.origin(sample) if queue.journal is not None else None
            item = self._item(queue, msg, now, where, len(payload))
            if item is not None:
                queue.received.tick(item.msg is not None)
                self._arrive(queue, [item], deliver_now)

        def take_batch(payload: bytes, now: int) -> None:
            try:
                parts = codec.messages(payload)
            except codec.DecodeError as exc:
                queue.note_decode_error(exc)
                return
            items = [self._number(queue, m, now, len(p)) for p in parts if (m := queue.decode(p)) is not None]
            queue.received.tick(sum(item.msg is not None for item in items))
            self._arrive(queue, items, deliver_now)

        return on_sample

    def _arrive(self, queue: InputQueue, items: list[Item], deliver_now: DeliverNow) -> None:
        """What one sample brought: handled at once while the operator is idle, else queued."""
        done = deliver_now(queue, items) if items else 0
        for item in items[done:]:
            if item.msg is None and queue.journal is None:  # the producer may close (a recovered input: once handled)
                self._acknowledge_end(queue.rec)
            queue.push(item)

    def _item(self, queue: InputQueue, msg: Message, now: int, where: recovery.Origin | None, size: int) -> Item | None:
        """Number an arrival; on a recovered input, drop a repeat or mark a replay (None: drop it)."""
        replay = False
        if queue.journal is not None:
            if not queue.journal.admit(where):
                return None
            replay = queue.journal.handled_before(where)
            if replay and not self._replay:
                return None
        return self._number(queue, msg, now, size, where, replay)

    def _number(
        self,
        queue: InputQueue,
        msg: Message,
        now: int,
        size: int,
        where: recovery.Origin | None = None,
        replay: bool = False,
    ) -> Item:
        """An arrival numbered in arrival order over all ports (an end of stream has no message)."""
        end = isinstance(msg, EndOfStream)
        return Item(next(self._order), queue.rec.port, None if end else msg, now, where, replay, size)

    def _catch_up(self, queue: InputQueue) -> None:
        """Queue what the producer logged and this instance has not taken yet (a restart, a late start, a gap)."""
        rec = queue.rec
        now = time.time_ns()
        logged = recovery.fetch_history(
            self._session, self._record.namespace, rec.source, rec.source_port, self._record.ready_timeout_s
        )
        if logged is None:
            log.warning(
                "input %s: %s did not answer for its history; going on with what arrives live", rec.port, rec.source
            )
            return
        taken = 0
        for where, payload in logged:
            msg = queue.decode(payload)
            item = self._item(queue, msg, now, where, len(payload)) if msg is not None else None
            if item is not None:
                if item.msg is not None:
                    queue.received.tick()
                queue.push(item)
                taken += 1
        if logged:
            log.info(
                "input %s: caught up on %d of %d message(s) logged by %s (the rest were here already)",
                rec.port,
                taken,
                len(logged),
                rec.source,
            )

    # ---- taking (the dispatcher) ----
    def pending(self) -> bool:
        """Anything queued on any port (caller holds the condition, or the dispatcher's lock: nothing pops then)."""
        return any(q.items for q in self.queues.values())

    def pop(self) -> Item | None:
        """Oldest queued item over all ports (caller holds the condition)."""
        heads = [q.items[0] for q in self.queues.values() if q.items]
        if not heads:
            return None
        item = min(heads, key=lambda it: it.order)
        self.queues[item.port].items.popleft()
        return item

    def end(self, queue: InputQueue) -> None:
        """The stream on ``queue``'s port has ended; a recovered input tells its producer so now."""
        queue.ended = True
        if queue.rec.recover:
            self._acknowledge_end(queue.rec)

    def _acknowledge_end(self, rec: InputRecord) -> None:
        end_acks.acknowledge(self._session, self._record.namespace, rec.source, rec.source_port, self._record.id)

    def all_ended(self) -> bool:
        """Every input has ended, feedback ones aside: the loop they close ends only after this operator."""
        return all(q.ended or q.rec.feedback for q in self.queues.values())

    # ---- reports and shutdown ----
    def report_credit(self) -> None:
        """Each lossless input's credit report to its producer (also sent as messages are handled)."""
        for q in self.queues.values():
            if q.valve is not None:
                q.valve.report()

    def report_errors(self) -> None:
        """Each input's count of malformed messages not logged yet, once its log period has passed."""
        for q in self.queues.values():
            q.report_errors()

    def stats(self) -> dict[str, PortStats]:
        return {p: q.stats() for p, q in self.queues.items()}

    def close(self) -> None:
        for s in self._subscribers:
            s.undeclare()
        self._speakers.close()
        for q in self.queues.values():
            q.report_errors(final=True)
            if q.journal is not None:
                q.journal.close()
            if q.valve is not None:
                q.valve.close()
