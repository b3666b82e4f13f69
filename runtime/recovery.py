"""Lossless links across link cuts and restarts, on zenoh-ext's advanced publisher and subscriber.

An input declared with ``recover`` (see :mod:`runtime.dataflow`) changes both ends of its link.

Link cuts. The producer's host publishes that output with an advanced publisher that numbers its
samples, keeps the last ``history`` of them in a cache and sends a heartbeat with the last number
every :data:`HEARTBEAT_S`; it never blocks on a dead link (what congestion drops is re-fetched),
and it goes ahead of ordinary (lossy) streams on a congested link (:data:`PRIORITY`).
The consumer's host subscribes with an advanced subscriber that notices a gap (a jump in the
numbers, or a heartbeat ahead of what it has) and queries the producer's cache for what is
missing, delivering in order; when it (re)discovers a publisher it asks for the cached history.
What the cache cannot give (a gap longer than it, a publisher first seen mid-stream) the consumer
reads from the producer's log (below), see :class:`GapGuard`.

Restarts. A cache lives and dies with its process, so the producer's host also appends every
message of a recovered output to a log in the operator's state folder, which survives restarts
for the whole run, and serves it on ``@history/<producer>/<port>``. A consumer's host reads that
log when it starts, then subscribes; (publisher, number) pairs keep anything from arriving twice.
The consumer's host in turn keeps a journal of the last message it handled per publisher:

- a restarted consumer is handed everything again. What its previous instance had handled is
  *replayed with outputs muted* when the operator keeps its state in memory
  (``Operator.REPLAY_ON_RESTART``, the default): it rebuilds that state and downstream still
  sees each output once. Operators whose effects persist (files) skip it instead;
- a restarted producer numbers from 0 as a new publisher; its log still holds what the previous
  instance published, for consumers that start later. A restarted processing operator rebuilds
  from its own recovered inputs, as above; a restarted *source* starts its stream over.
  Messages the dead process had published but a cut-off live consumer had not received yet are
  not re-sent to that consumer (its new publisher does not know them).
- a finished producer keeps its session (so its cache) until every consumer has acknowledged
  the end of stream, at most ``linger_s`` (:mod:`runtime.end_acks`); a recovering consumer
  acknowledges once it has handled the end, not as it arrives.

Limit: a consumer process frozen longer than its links' lease (10 s between the sessions of one
machine; a SIGSTOP of 12 s in tests) can come back to a producer whose history queryable it no
longer reaches, though samples flow again: in 1 of 2 such runs the query got no answer for the
remaining 25 s of the producer's linger, and the gap was lost. It looks like zenoh's open
eclipse-zenoh/zenoh#2806 (after a one-sided lease expiry the reconnect joins the stale transport,
so one side's declarations are never re-sent while data still flows the other way). Link cuts
between machines (the routers' links) are not affected.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import zenoh
import zenoh.ext as zext

from runtime import keys

log = logging.getLogger("trailflow.recovery")

HEARTBEAT_S = 0.5  # how soon a consumer learns of samples it missed at the end of a burst
# Recovered streams are the ones that matter: on a link shared with frames (large, lossy, default
# priority) they go first, instead of queueing behind megabytes of images on a slow link.
PRIORITY = zenoh.Priority.DATA_HIGH
HISTORY_TIMEOUT_S = 60.0  # a long run's log takes a while to stream
_PRESENT = "-"  # first reply to a history query: the producer is there (its log may be empty)
_RECORD = struct.Struct("<HQI")  # publisher id length, sample number, payload length

Origin = tuple[str, int]  # (publisher id, its sample number)


def _publisher_id(gid) -> str:
    return f"{gid.zid}/{gid.eid}"


def origin(sample: zenoh.Sample) -> Origin | None:
    """Where a sample from an advanced publisher comes from, else None."""
    info = sample.source_info
    if info is None:
        return None
    return _publisher_id(info.source_id), int(info.source_sn)


class OutputLog:
    """Every message published on one output in this run, appended to a file (records of ``_RECORD``)."""

    def __init__(self, path: Path | None):
        self.path = path
        self._file = None
        if path is not None:
            self._file = open(path, "ab")
            self._file.truncate(self._whole_length())  # a record torn by a kill would hide what follows it
        self._lock = threading.Lock()

    def append(self, where: Origin, payload: bytes) -> None:
        if self._file is None:
            return
        src = where[0].encode()
        with self._lock:
            self._file.write(_RECORD.pack(len(src), where[1], len(payload)) + src + payload)
            self._file.flush()

    def records(self) -> Iterator[tuple[Origin, bytes]]:
        """What the file holds, oldest first; a record cut short by a kill ends it."""
        for _, where, payload in self._scan(read_payloads=True):
            yield where, payload

    def _whole_length(self) -> int:
        """Bytes up to the end of the last whole record."""
        end = 0
        for record_end, _, _ in self._scan(read_payloads=False):
            end = record_end
        return end

    def _scan(self, read_payloads: bool) -> Iterator[tuple[int, Origin, bytes]]:
        """(offset after the record, origin, payload or b"") for each whole record."""
        if self.path is None or not self.path.exists():
            return
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size  # what a writer appends meanwhile is for the next reader
            end = 0
            while end + _RECORD.size <= size:
                n_src, sn, n_payload = _RECORD.unpack(f.read(_RECORD.size))
                if end + _RECORD.size + n_src + n_payload > size:
                    return
                src = f.read(n_src).decode()
                if read_payloads:
                    payload = f.read(n_payload)
                else:
                    payload = b""
                    f.seek(n_payload, os.SEEK_CUR)
                end += _RECORD.size + n_src + n_payload
                yield end, (src, sn), payload

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


class RecoveredOutput:
    """A recovered output: numbered and cached for link cuts, logged and served for restarts."""

    def __init__(
        self,
        session: zenoh.Session,
        namespace: str,
        operator: str,
        port: str,
        key: str,
        history: int,
        block: bool,
        state_dir: str | None,
        encoding: str | None = None,
    ):
        self.publisher = zext.declare_advanced_publisher(
            session,
            key,
            cache=zext.CacheConfig(history, replies_config=zext.RepliesConfig(priority=PRIORITY)),
            # the stub gives both options no default; zenoh's signature has None for each
            sample_miss_detection=zext.MissDetectionConfig(heartbeat=HEARTBEAT_S),  # type: ignore[call-arg]
            publisher_detection=True,
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            priority=PRIORITY,
            encoding=encoding,
        )
        self.source = _publisher_id(self.publisher.id)
        self.sn = 0  # the advanced publisher numbers its puts from 0, one by one
        self.log = OutputLog(Path(state_dir) / f"history-{port}.log" if state_dir else None)
        self.queryable = session.declare_queryable(keys.history(namespace, operator, port), self._serve)

    def put(self, payload: bytes, encoding: str | None = None) -> None:
        self.publisher.put(payload, encoding=encoding)
        self.log.append((self.source, self.sn), payload)
        self.sn += 1

    def _serve(self, query: zenoh.Query) -> None:
        try:
            query.reply(query.key_expr, b"", attachment=_PRESENT)
            for (src, sn), payload in self.log.records():
                query.reply(query.key_expr, payload, attachment=f"{src} {sn}")
        except Exception as exc:  # a failing reply must not take the host down
            log.exception("serving history failed")
            query.reply_err(f"{type(exc).__name__}: {exc}")

    def undeclare(self) -> None:
        self.queryable.undeclare()
        self.publisher.undeclare()
        self.log.close()


def stand_in_history(session: zenoh.Session, namespace: str, producer: str, port: str) -> zenoh.Queryable:
    """Answer history queries for a producer that is not running with "present, nothing logged".

    A replay publishes what a recorded producer sent; its consumers, asking that producer for its
    history before they subscribe, would otherwise wait for it until their ready timeout.
    """
    return session.declare_queryable(
        keys.history(namespace, producer, port), lambda query: query.reply(query.key_expr, b"", attachment=_PRESENT)
    )


def fetch_history(
    session: zenoh.Session, namespace: str, producer: str, port: str, wait_s: float
) -> list[tuple[Origin, bytes]] | None:
    """What a producer logged on an output so far, asking again until it is up or ``wait_s`` passed.

    None if it never answered: it is not running (or out of reach) and the caller goes on
    without its earlier instances' messages. Replies take the query's QoS, so the query blocks
    rather than drops on a congested link: a log is megabytes, and a reply lost in the middle
    would be a hole the consumer cannot see. Should one still come back with a hole (numbers
    skipped), it is asked again; past ``wait_s`` only what precedes the first hole is returned,
    and the consumer counts what is missing as lost (:class:`GapGuard`).
    """
    deadline = time.monotonic() + wait_s
    while True:
        present, out = False, []
        # every reply has the same key: without consolidation NONE only the latest would come back
        for reply in session.get(
            keys.history(namespace, producer, port),
            timeout=HISTORY_TIMEOUT_S,
            consolidation=zenoh.ConsolidationMode.NONE,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=PRIORITY,
        ):
            if reply.ok is None or reply.ok.attachment is None:
                continue
            tag = reply.ok.attachment.to_string()
            if tag == _PRESENT:
                present = True
                continue
            src, _, sn = tag.partition(" ")
            out.append(((src, int(sn)), reply.ok.payload.to_bytes()))
        whole = _before_first_hole(out)
        if present and len(whole) == len(out):
            return out
        if time.monotonic() >= deadline:
            if not present:
                return None
            log.warning(
                "the log of %s/%s came back with a hole after %d of %d message(s)", producer, port, len(whole), len(out)
            )
            return whole
        time.sleep(0.2)


def _before_first_hole(records: list[tuple[Origin, bytes]]) -> list[tuple[Origin, bytes]]:
    """The records up to the first that skips a number of its publisher (each numbers from 0)."""
    following: dict[str, int] = {}
    for i, ((src, sn), _) in enumerate(records):
        if sn != following.get(src, 0):
            return records[:i]
        following[src] = sn + 1
    return records


def subscriber(
    session: zenoh.Session,
    key: str,
    history: int,
    on_sample: Callable[[zenoh.Sample], None],
    on_miss: Callable[[int], None],
) -> tuple[zext.AdvancedSubscriber, object]:
    """An advanced subscriber that re-fetches gaps and late-joined history from the publisher's cache;
    ``on_miss(n)`` for what the cache no longer had."""
    sub = zext.declare_advanced_subscriber(
        session,
        key,
        on_sample,
        history=zext.HistoryConfig(detect_late_publishers=True, max_samples=history),
        recovery=zext.RecoveryConfig(heartbeat=True),  # type: ignore[call-arg]  # as MissDetectionConfig above
    )
    listener = sub.sample_miss_listener(lambda miss: on_miss(miss.nb))
    return sub, listener


class GapGuard:
    """Passes a recovered input's samples on, holding them while the producer's log fills a gap.

    zenoh-ext hands on the first sample of a publisher it has not seen as it comes, then drops the
    publisher's cached history as older than that: a subscription that reaches the producer
    mid-stream (a slow link at start) loses the beginning without a trace. So samples are held
    while ``refill`` reads the log: at start, whenever one skips numbers (``expected``: the
    next number wanted from a publisher, 0 for one never seen), and when a new publisher follows
    one seen before (the producer restarted: what its predecessor put just before it died may be
    in the log only, the samples lost with the process). What the log could not fill either is
    reported to ``on_lost`` when the samples after it go on.
    """

    def __init__(
        self,
        callback: Callable[[zenoh.Sample], None],
        refill: Callable[[], None],
        expected: Callable[[str], int],
        on_lost: Callable[[int], None],
    ):
        self._callback = callback
        self._refill = refill
        self._expected = expected
        self._on_lost = on_lost
        self._held: list[zenoh.Sample] | None = []  # holding until the first refill
        self._publishers: set[str] = set()  # seen by this instance
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        where = origin(sample)
        with self._lock:
            if where is not None:
                restarted = where[0] not in self._publishers and bool(self._publishers)
                self._publishers.add(where[0])
                if self._held is None and (restarted or where[1] > self._expected(where[0])):
                    self._held = []
                    threading.Thread(target=self.refill_then_release, name="refill", daemon=True).start()
            if self._held is not None:
                self._held.append(sample)
                return
        self._callback(sample)

    def refill_then_release(self) -> None:
        """Read the log, then deliver what was held in order; later samples go straight through."""
        try:
            self._refill()
        except Exception:  # a closing session: what was held still goes on
            log.exception("reading the producer's log failed")
        while True:
            with self._lock:
                batch, self._held = self._held, ([] if self._held else None)
            if not batch:
                return
            for sample in batch:
                where = origin(sample)
                if where is not None and where[1] > (wanted := self._expected(where[0])):
                    self._on_lost(where[1] - wanted)  # neither the cache nor the log had them
                self._callback(sample)


class Journal:
    """The last message handled per publisher on one input, appended to a file that outlives the process.

    Appending a short line per message costs microseconds and survives SIGKILL (the page cache
    is the kernel's); the file is read once at start to know what a previous instance handled.
    """

    def __init__(self, path: Path | None):
        self.previous: dict[str, int] = {}
        if path is not None and path.exists():
            for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
                src, _, sn = line.partition(" ")
                if sn.isdigit():  # a line cut short by a kill is ignored
                    self.previous[src] = max(self.previous.get(src, -1), int(sn))
        self.delivered: dict[str, int] = {}  # by this instance, to drop what arrives twice
        self._lock = threading.Lock()
        self._file = open(path, "a", encoding="utf-8") if path is not None else None

    def expected(self, source: str) -> int:
        """The next number wanted from a publisher (0 if this instance has taken nothing from it)."""
        with self._lock:
            return self.delivered.get(source, -1) + 1

    def handled_before(self, where: Origin | None) -> bool:
        """True if a previous instance of this operator already handled that message."""
        return where is not None and where[1] <= self.previous.get(where[0], -1)

    def admit(self, where: Origin | None) -> bool:
        """False if this instance took that message already (from the log, then again live)."""
        if where is None:
            return True
        with self._lock:
            if where[1] <= self.delivered.get(where[0], -1):
                return False
            self.delivered[where[0]] = where[1]
            return True

    def handled(self, where: Origin | None) -> None:
        if self._file is not None and where is not None:
            self._file.write(f"{where[0]} {where[1]}\n")
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
