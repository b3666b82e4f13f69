"""The live state of one namespace as a Zenoh client sees it: graph, health, stats, timeline, views.

Shared by the web dashboard and ``trailflow top``. Liveliness tokens say who is up (a killed
operator's token disappears within milliseconds), stats come every second, launcher events make
the timeline; the graph comes from the launchers' ``@graph`` queryables and is re-read every few
seconds, which is also when the data keys that views draw are subscribed.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh
from zenoh import ext

from runtime import codec, keys
from runtime.messages import EndOfStream, LauncherEvent, Stats
from runtime.monitor.graph import Graph, import_message_modules
from runtime.monitor.graph import fetch as fetch_graphs
from runtime.monitor.views import View, by_schema

STALE_S = 3.0  # stats are sent every second; three missed reports make an operator "stale"
TIMELINE_LENGTH = 300
VIEW_ERROR_PERIOD_S = 10.0  # a failing view is reported at most this often


@dataclass
class OperatorState:
    id: str
    machine: str = ""
    uses: str = ""
    alive: bool = False
    stats: Stats | None = None
    stats_at: float = 0.0  # monotonic time of the latest stats
    troubled_at: float = -1e9  # monotonic time drops or decode errors last grew
    restarts_seen: int = 0
    last_event: str = ""

    def health(self, now: float) -> str:
        if not self.alive:
            return "done" if self.last_event == "exited" else "down"
        if self.stats is None or now - self.stats_at > STALE_S:
            return "stale"
        return "warn" if now - self.troubled_at < STALE_S else "ok"

    def row(self, now: float) -> dict[str, Any]:
        """The operator's line of the stats table (JSON-ready)."""
        s = self.stats
        row: dict[str, Any] = {
            "id": self.id,
            "machine": self.machine or (s.machine if s else ""),
            "uses": self.uses,
            "health": self.health(now),
            "alive": self.alive,
            "last_event": self.last_event,
            "restarts": max(self.restarts_seen, s.restarts if s else 0),
        }
        if s is None:
            return row
        ins = list(s.inputs.values())
        p50 = [p.latency_p50_ms for p in ins if p.latency_p50_ms is not None]
        p95 = [p.latency_p95_ms for p in ins if p.latency_p95_ms is not None]
        row.update(
            pid=s.pid,
            uptime_s=round(s.uptime_s, 1),
            state=s.state,
            progress=s.progress,
            in_hz=round(sum(p.rate_hz for p in ins), 2),
            out_hz=round(sum(p.rate_hz for p in s.outputs.values()), 2),
            latency_p50_ms=max(p50) if p50 else None,
            latency_p95_ms=max(p95) if p95 else None,
            queue=sum(p.queue_depth for p in ins),
            drops=sum(p.drops for p in ins),
            decode_errors=sum(p.decode_errors for p in ins),
            cpu=round(s.cpu_percent, 1),
            rss_mb=round(s.rss_mb, 1),
            stats_age_s=round(now - self.stats_at, 1),
        )
        return row


@dataclass
class _Feed:
    """One data key drawn by views: samples above ``max_hz`` are dropped before decoding."""

    key: str
    max_hz: float
    last: float = 0.0
    accepted: int = 0
    dropped: int = 0
    errors: int = 0
    subscriber: Any = None


class LiveState:
    """Everything the monitor shows, kept current from Zenoh callbacks; read with :meth:`snapshot`.

    ``namespace`` None: the first namespace a launcher or a liveliness token reveals.
    """

    def __init__(
        self,
        session: zenoh.Session,
        namespace: str | None = None,
        views: list[View] | None = None,
        graph_period_s: float = 3.0,
    ):
        self.session = session
        self.namespace = namespace
        self.views = list(views or [])
        self._schemas = by_schema(self.views)
        self.graph_period_s = graph_period_s
        self.graph: Graph | None = None
        self.operators: dict[str, OperatorState] = {}
        self.timeline: collections.deque[dict[str, Any]] = collections.deque(maxlen=TIMELINE_LENGTH)
        self.feeds: dict[str, _Feed] = {}
        self.generation = 0  # bumped on every change, so pushers know when to send
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._handles: list[Any] = []
        self._view_errors: dict[str, float] = {}  # view name -> when its last failure was reported
        self._queried: frozenset[str] | None = None  # operators alive when the views last queried
        self._thread: threading.Thread | None = None

    # ---- lifecycle ----
    def start(self) -> LiveState:
        ns = self.namespace or "*"
        lv = self.session.liveliness()
        self._handles = [
            lv.declare_subscriber(keys.alive(ns), self._on_token, history=True),
            self.session.declare_subscriber(keys.stats(ns), self._on_stats),
            # launchers keep their recent events: a monitor joining late still sees earlier restarts
            ext.declare_advanced_subscriber(
                self.session, keys.events(ns), self._on_event, history=ext.HistoryConfig(detect_late_publishers=True)
            ),
        ]
        self.refresh_graph()
        self._thread = threading.Thread(target=self._poll_graph, daemon=True, name="monitor-graph")
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for h in self._handles + [f.subscriber for f in self.feeds.values() if f.subscriber is not None]:
            try:
                h.undeclare()
            except Exception:  # the session may already be closing
                pass

    def _poll_graph(self) -> None:
        while not self._stop.wait(self.graph_period_s):
            self.refresh_graph()

    # ---- callbacks ----
    def _mine(self, key: zenoh.KeyExpr) -> bool:
        """Adopt the first namespace seen when none was given; keep only that one."""
        ns = str(key).split("/")[1]
        with self._lock:
            if self.namespace is None:
                self.namespace = ns
            return ns == self.namespace

    def _op(self, op_id: str) -> OperatorState:
        if op_id not in self.operators:
            self.operators[op_id] = OperatorState(op_id)
        return self.operators[op_id]

    def _changed(self) -> None:
        self.generation += 1

    def _on_token(self, sample: zenoh.Sample) -> None:
        if not self._mine(sample.key_expr):
            return
        machine, op_id = keys.split_alive(str(sample.key_expr))
        with self._lock:
            op = self._op(op_id)
            op.machine = machine
            op.alive = sample.kind == zenoh.SampleKind.PUT
            self._changed()

    def _on_stats(self, sample: zenoh.Sample) -> None:
        if not self._mine(sample.key_expr):
            return
        try:
            s = codec.decode(sample.payload.to_bytes(), Stats)
        except codec.MessageError:
            return
        with self._lock:
            op = self._op(s.operator)
            prev = op.stats
            if prev is not None and prev.pid == s.pid:

                def trouble(x: Stats) -> int:
                    return sum(p.drops + p.decode_errors for p in x.inputs.values())

                if trouble(s) > trouble(prev):
                    op.troubled_at = time.monotonic()
            op.stats, op.stats_at = s, time.monotonic()
            op.machine = op.machine or s.machine
            self._changed()

    def _on_event(self, sample: zenoh.Sample) -> None:
        if not self._mine(sample.key_expr):
            return
        try:
            e = codec.decode(sample.payload.to_bytes(), LauncherEvent)
        except codec.MessageError:
            return
        code = f", exit code {e.exit_code}" if e.exit_code is not None and e.kind != "started" else ""
        with self._lock:
            op = self._op(e.operator)
            op.last_event = e.kind
            if e.kind == "restarting":
                op.restarts_seen = max(op.restarts_seen, e.restarts)
            self._add_event(
                e.kind,
                f"{e.operator} {e.kind}{code}{': ' + e.detail if e.detail else ''}",
                operator=e.operator,
                machine=e.machine,
            )

    def _add_event(self, kind: str, text: str, **extra: Any) -> None:
        with self._lock:
            self.timeline.append({"t": time.time(), "kind": kind, "text": text, **extra})
            self._changed()

    # ---- graph and view feeds ----
    def refresh_graph(self) -> None:
        """Re-read the launchers' graphs; subscribe to newly seen keys that views draw."""
        try:
            graphs = fetch_graphs(self.session, self.namespace or "*")
        except Exception:  # the session is closing
            return
        with self._lock:
            if self.namespace is None and graphs:
                self.namespace = sorted(graphs)[0]
            graph = graphs.get(self.namespace) if self.namespace else None
            if graph is None:
                return
            known = self.graph.to_json() if self.graph else None
            self.graph = graph
            for op_id, op in graph.operators.items():
                st = self._op(op_id)
                st.machine, st.uses = op["machine"], op["uses"]
            if known != graph.to_json():
                self._changed()
        if self.views:
            import_message_modules(graph)
            for key, schema in graph.output_schemas().items():
                if key not in self.feeds and schema in self._schemas:
                    self._subscribe(key, schema)
            with self._lock:
                alive = frozenset(k for k, op in self.operators.items() if op.alive)
            if alive != self._queried:  # a newly started (or restarted) operator may serve state
                self._queried = alive
                self.query_views()

    def _subscribe(self, key: str, schema: str) -> None:
        views = self._schemas[schema]
        rates = [v.schemas[schema] for v in views]
        feed = _Feed(key, 0.0 if 0 in rates else max(rates))

        def on_sample(sample: zenoh.Sample) -> None:
            now = time.monotonic()
            if feed.max_hz and now - feed.last < 1.0 / feed.max_hz:
                feed.dropped += 1  # before decoding: a full-rate camera costs almost nothing here
                return
            feed.last = now
            feed.accepted += 1
            self._dispatch(feed, sample.key_expr, sample.payload.to_bytes())

        feed.subscriber = self.session.declare_subscriber(key, on_sample)
        self.feeds[key] = feed

    def _dispatch(self, feed: _Feed | None, key: Any, data: bytes) -> None:
        """Hand each message of a sample (several in a batch, see runtime.batching) to the views."""
        for part in codec.messages_or_sample(data):  # a malformed batch is counted by decode below
            self._dispatch_one(feed, key, part)

    def _dispatch_one(self, feed: _Feed | None, key: Any, data: codec.Buffer) -> None:
        try:
            msg = codec.decode(data)
        except codec.MessageError:
            if feed is not None:
                feed.errors += 1
            return
        if isinstance(msg, EndOfStream):
            return
        for view in self._schemas.get(msg.SCHEMA, []):
            try:
                with view.lock:
                    events = view.update(str(key), msg)
            except Exception as exc:  # a view bug must not silence the rest, nor flood the timeline
                now = time.monotonic()
                if now - self._view_errors.get(view.name, -1e9) >= VIEW_ERROR_PERIOD_S:
                    self._view_errors[view.name] = now
                    self._add_event("view-error", f"view {view.name}: {type(exc).__name__}: {exc}")
                continue
            for e in events or []:
                self._add_event(e.get("kind", "event"), e.get("text", ""), view=view.name)
        with self._lock:
            self._changed()

    def query_views(self) -> int:
        """Ask every operator's ``@ctl/<name>`` that a view wants (e.g. fusion's current map)."""
        got = 0
        for name in sorted({q for v in self.views for q in v.queries}):
            # every answer counts: hosts may all reply on the query's own key, which consolidation would merge
            for reply in self.session.get(
                keys.ctl(self.namespace or "*", "*", name),
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=2.0,
            ):
                if reply.ok is not None and self._mine(reply.ok.key_expr):
                    self._dispatch(None, reply.ok.key_expr, reply.ok.payload.to_bytes())
                    got += 1
        return got

    # ---- reading ----
    def snapshot(self) -> dict[str, Any]:
        """Graph, operator rows, timeline and panels, JSON-ready."""
        now = time.monotonic()
        with self._lock:
            rows = [self.operators[k].row(now) for k in sorted(self.operators)]
            graph = self.graph.to_json() if self.graph else None
            timeline = list(self.timeline)
            generation = self.generation
        panels = []
        for v in self.views:
            with v.lock:
                panels.append(
                    {"name": v.name, "title": v.title, "version": v.version, "layers": v.layers(), "mime": v.mime}
                )
        feeds = {
            k: {"accepted": f.accepted, "dropped": f.dropped, "errors": f.errors, "max_hz": f.max_hz}
            for k, f in self.feeds.items()
        }
        return {
            "namespace": self.namespace,
            "generation": generation,
            "graph": graph,
            "operators": rows,
            "timeline": timeline,
            "panels": panels,
            "feeds": feeds,
            "time": time.time(),
        }
