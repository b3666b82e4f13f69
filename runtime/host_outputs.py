"""The output side of an operator host: one publisher per output port.

Each message sent is numbered per port and stamped with the source stamp of the input being
handled (or the latest one seen), so that latency can be measured anywhere downstream; it is
encoded and published as bytes (Zenoh moves large local payloads through shared memory). An
output with lossless consumers waits for their credit (:mod:`runtime.flow`), and when sending fast
puts its small messages several at a time (:mod:`runtime.batching`); a recovered output keeps a
cache and a log for consumers that lose messages (:mod:`runtime.recovery`).
"""

from __future__ import annotations

import functools
import logging
import threading
import time

import zenoh

from runtime import batching, codec, end_acks, flow, recovery, schema, speakers
from runtime.flatten import OperatorRecord, OutputRecord
from runtime.messages import EndOfStream, Message, PortStats
from runtime.stats import RateMeter

log = logging.getLogger("trailflow.host")
EOS_ENCODING = schema.encoding(EndOfStream.SCHEMA, EndOfStream.VERSION)


class Outputs:
    """Every output port of one host: publishers, numbering, stamps, flow control, end of stream."""

    def __init__(
        self, session: zenoh.Session, record: OperatorRecord, state_dir: str | None, stopping: threading.Event
    ):
        self._session = session
        self._record = record
        self._stopping = stopping
        self._publishers: dict[str, zenoh.Publisher | recovery.RecoveredOutput] = {}
        self._gates: dict[str, flow.OutputGate] = {}  # outputs with lossless consumers
        self._ids: dict[str, zenoh.EntityGlobalId] = {}  # a plain publisher's, for its puts' source info
        self._voice = speakers.Voice(session, record.namespace, record.id)  # declared before any put
        for o in record.outputs:
            encoding = schema.port_encoding(o.schema)
            if o.recover:
                self._publishers[o.port] = recovery.RecoveredOutput(
                    session, record.namespace, record.id, o.port, o.key, o.recover, o.block, state_dir, encoding
                )
            else:
                cc = zenoh.CongestionControl.BLOCK if o.block else zenoh.CongestionControl.DROP
                pub = self._publishers[o.port] = session.declare_publisher(
                    o.key, congestion_control=cc, encoding=encoding
                )
                self._ids[o.port] = pub.id
            if o.credit:
                self._gates[o.port] = flow.OutputGate(session, record.namespace, record.id, o.port, o.credit)
        # a recovered output's cache and log number samples, one message each: it never batches
        self._batches = {
            p: batching.Batcher(functools.partial(self._publish, p), f"output {p}")
            for p in self._gates
            if not isinstance(self._publishers[p], recovery.RecoveredOutput)
        }
        consumers = {o.port: o.consumers for o in record.outputs}
        plain = {(o.port, c) for o in record.outputs for c in o.plain_consumers}
        self._end_acks = end_acks.EndAcks(session, record.namespace, record.id, consumers, plain)  # before any put
        self._seq = {o.port: 0 for o in record.outputs}
        self._sent = {o.port: RateMeter() for o in record.outputs}
        self._stamp_ns: int | None = None  # stamp of the input being handled
        self._latest_stamp_ns: int | None = None  # latest stamp of any input handled
        self._muted = False  # the input being handled is a replay: its outputs were sent already
        self._callback = threading.local()  # marks a thread running a handler inside a Zenoh callback

    # ---- following the input being handled (the dispatcher) ----
    def follow(self, stamp_ns: int, replay: bool) -> None:
        """Stamp what is sent next like the input about to be handled; mute it if that is a replay."""
        if stamp_ns:
            self._latest_stamp_ns = max(self._latest_stamp_ns or 0, stamp_ns)
        self._stamp_ns = stamp_ns or None
        self._muted = replay

    def unfollow(self) -> None:
        """The input is handled: what is sent next (timers, a source) takes the latest stamp."""
        self._stamp_ns = None
        self._muted = False

    def in_callback(self, active: bool) -> None:
        """Mark this thread as running a handler inside a Zenoh callback, where a send never waits."""
        self._callback.active = active

    def may_wait(self) -> bool:
        """True if sending on some output would have to wait for a full lossless consumer."""
        return bool(self._gates) and any(g.full(self._seq[p]) for p, g in self._gates.items())

    # ---- sending (the operator, through the host's context) ----
    def send(self, port: str, msg: Message, stamp_ns: int | None) -> None:
        if port not in self._seq:  # declared by the class but left out by the dataflow's `outputs:`
            return
        h = msg.header
        h.seq = self._seq[port]
        self._seq[port] += 1
        if self._muted:
            return
        stamp = stamp_ns if stamp_ns is not None else (self._stamp_ns or self._latest_stamp_ns)
        h.stamp_ns = stamp if stamp is not None else time.time_ns()
        payload = codec.encode(msg)
        gate = self._gates.get(port)
        if gate is None:
            self._publish(port, payload, h.seq)
        else:  # a lossless consumer may be full: wait on this thread, never on Zenoh's
            wait = not getattr(self._callback, "active", False)
            batch = self._batches.get(port)
            gate.admit(h.seq, len(payload), self._stopping, wait, before_wait=batch.flush if batch else None)
            if batch is not None:
                batch.send(payload, h.seq)
            else:
                self._publish(port, payload, h.seq)
        self._sent[port].tick()

    def _publish(self, port: str, payload: bytes, sn: int, encoding: str | None = None) -> None:
        """Put on ``port`` (``encoding``: other than the port's, for the end-of-stream marker)."""
        pub = self._publishers[port]
        if isinstance(pub, recovery.RecoveredOutput):
            pub.put(payload, encoding)  # an advanced publisher puts its own source info
        else:  # numbered: Zenoh may drop a repeated (source, number) as a duplicate
            pub.put(payload, source_info=zenoh.SourceInfo(self._ids[port], sn), encoding=encoding)

    # ---- the end ----
    def end_of_stream(self) -> None:
        """Send the end-of-stream marker on every output, after what waits in batches."""
        for batch in self._batches.values():
            batch.flush()
        for o in self._record.outputs:
            self._put_end_of_stream(o)

    def _put_end_of_stream(self, o: OutputRecord) -> None:
        """The end-of-stream marker, never dropped: on a lossy output (frames) under congestion
        Zenoh would drop it like a frame, and every consumer would wait for it forever."""
        eos = codec.encode(EndOfStream(operator=self._record.id))
        sn = self._seq[o.port]
        self._seq[o.port] += 1
        if o.block or o.recover:
            self._publish(o.port, eos, sn, EOS_ENCODING)
        else:  # same key, priority and session as the frames: Zenoh keeps it after them
            info = zenoh.SourceInfo(self._ids[o.port], sn)
            self._session.put(
                o.key, eos, congestion_control=zenoh.CongestionControl.BLOCK, source_info=info, encoding=EOS_ENCODING
            )

    def linger(self) -> None:
        """Keep the session (and the caches of recovered outputs) until every consumer has the end of stream."""
        until = time.monotonic() + max((o.linger_s for o in self._record.outputs), default=0.0)
        if not self._end_acks.wait(until, self._stopping):
            log.warning(
                "no end-of-stream acknowledgement from %s; leaving anyway",
                ", ".join(f"{c} (of {p})" for p, c in sorted(self._end_acks.waiting)),
            )

    def stats(self) -> dict[str, PortStats]:
        return {
            p: PortStats(m.count, m.rate(), waited_s=self._gates[p].waited_s if p in self._gates else 0.0)
            for p, m in self._sent.items()
        }

    def close(self) -> None:
        for batch in self._batches.values():
            batch.close()
        self._end_acks.close()
        for gate in self._gates.values():
            gate.close()
        for pub in self._publishers.values():
            if isinstance(pub, recovery.RecoveredOutput):
                pub.undeclare()
        self._voice.close()
