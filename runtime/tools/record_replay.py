"""``trailflow record`` and ``trailflow replay``: any set of keys to and from MCAP files.

MCAP is the ROS 2 bag container, so a recording opens in the usual tools (``mcap info``,
Foxglove's file browser). The layout, documented in docs/monitor.md:

- one channel per (key, schema): topic = the full Zenoh key, message encoding
  ``trailflow-msgpack`` (the runtime codec's bytes, verbatim); payloads that are not trailflow
  messages go to a channel of the same topic with encoding ``octet-stream`` and no schema;
- each schema record: name = the schema name (``trailflow.Frame``), encoding
  ``trailflow-fields+json``, data = JSON ``{"schema", "version", "fields", "types"}`` where
  ``fields`` lists ``{"name", "type"}`` and ``types`` the nested dataclasses the same way;
- log time = when the recorder received the message (ns since the epoch), publish time = the
  same, sequence = the message header's seq;
- besides, messages that an installed package maps to ROS 2 (entry point group ``trailflow.cdr``:
  maps, poses, frames) also go to ROS 2 channels, encoding ``cdr`` with ``ros2msg`` schemas, topic
  ``/<key><suffix>``, so that Foxglove and ``ros2 bag`` show them; replay skips those.

Replay publishes the recorded bytes unchanged with the original spacing in time (or ``--rate``),
after waiting until every live operator subscribed to a recorded key is up, so a subgraph
started with ``trailflow up --machine base`` receives exactly what the live one received.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import queue
import re
import signal
import sys
import threading
import time
import typing
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from runtime import codec, keys, recovery, speakers
from runtime.cli import DEFAULT_CONNECT
from runtime.messages import EndOfStream, field_types, message_type
from runtime.monitor.graph import Graph, import_message_modules
from runtime.monitor.graph import fetch as fetch_graphs
from runtime.tools.live import NotConnected, join, resolve_key

MESSAGE_ENCODING = "trailflow-msgpack"
RAW_ENCODING = "octet-stream"
CDR_ENCODING, ROS2_SCHEMA_ENCODING = "cdr", "ros2msg"
CDR_GROUP = "trailflow.cdr"
SCHEMA_ENCODING = "trailflow-fields+json"
PROFILE = "trailflow"
QUEUE_LIMIT = 512  # received messages waiting for the writer; beyond this the recorder drops (counted)


# ---- schemas ------------------------------------------------------------------------------


def cdr_mappings() -> dict[str, typing.Callable]:
    """Per trailflow schema, the installed functions that turn its messages into ROS 2 CDR
    ``(topic suffix, ROS type, definition, bytes)`` records (a broken plugin is skipped)."""
    found: dict[str, typing.Callable] = {}
    for ep in entry_points(group=CDR_GROUP):
        try:
            found |= ep.load()()
        except Exception as exc:
            print(f"trailflow record: no ROS 2 channels from {ep.value}: {exc}", file=sys.stderr)
    return found


def _type_name(hint: Any) -> str:
    """``list[operators.messages.Track]`` -> ``list[Track]``; ``numpy.ndarray`` -> ``ndarray``."""
    text = hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")
    return re.sub(r"\b(?:[A-Za-z_]\w*\.)+([A-Za-z_]\w*)", r"\1", text)


def _nested_dataclasses(hint: Any, found: dict[str, type]) -> None:
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if hint.__name__ not in found:
            found[hint.__name__] = hint
            for sub in field_types(hint).values():
                _nested_dataclasses(sub, found)
        return
    for arg in typing.get_args(hint):
        _nested_dataclasses(arg, found)


def schema_document(schema: str, version: int) -> dict[str, Any]:
    """The JSON stored in an MCAP schema record; ``fields`` is None if the type is not importable here."""
    cls = message_type(schema)
    doc: dict[str, Any] = {"schema": schema, "version": version, "fields": None, "types": {}}
    if cls is None or cls.VERSION != version:
        return doc
    hints = field_types(cls)
    doc["fields"] = [{"name": n, "type": _type_name(t)} for n, t in hints.items()]
    nested: dict[str, type] = {}
    for t in hints.values():
        _nested_dataclasses(t, nested)
    doc["types"] = {
        name: [{"name": n, "type": _type_name(t)} for n, t in field_types(c).items()]
        for name, c in sorted(nested.items())
    }
    return doc


# ---- recording ----------------------------------------------------------------------------


@dataclass
class ChannelCount:
    topic: str
    schema: str
    messages: int = 0
    bytes: int = 0


@dataclass
class RecordSummary:
    path: str
    channels: list[ChannelCount] = field(default_factory=list)
    dropped: int = 0
    duration_s: float = 0.0

    @property
    def messages(self) -> int:
        return sum(c.messages for c in self.channels)


class Recorder:
    """Writes every sample on ``key_exprs`` to an MCAP file; Zenoh callbacks only enqueue.

    ``until_end``: stop by itself once every data channel seen has carried an EndOfStream and
    nothing else arrived for ``quiet_s``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_exprs: list[str],
        path: str | Path,
        compression: str = "zstd",
        until_end: bool = False,
        quiet_s: float = 1.0,
        ros2: bool = True,
    ):
        self.session = session
        self.key_exprs = key_exprs
        self.path = str(path)
        self.compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
            compression
        ]
        self.until_end = until_end
        self.quiet_s = quiet_s
        self._queue: queue.Queue = queue.Queue(QUEUE_LIMIT)
        self._dropped = 0
        self._last_ns = 0
        self._open_keys: set[str] = set()  # data keys seen without their EndOfStream yet
        self._ended_keys: set[str] = set()
        self._schemas: dict[tuple[str, int], int] = {}
        self._channels: dict[tuple[str, str, int], tuple[int, ChannelCount]] = {}
        self._cdr = cdr_mappings() if ros2 else {}
        self.cdr_failures = 0

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        except queue.Full:
            self._dropped += 1

    def _write(self, writer: Writer, key: str, data: bytes, t_ns: int) -> None:
        """Append what one sample carries, a message at a time (a batch is split, see runtime.batching)."""
        for part in codec.messages_or_sample(data):  # a malformed batch is kept as raw bytes
            self._write_one(writer, key, bytes(part), t_ns)

    def _write_one(self, writer: Writer, key: str, data: bytes, t_ns: int) -> None:
        """Append one payload to its (key, schema) channel, registering what is new."""
        try:
            h = codec.peek_header(data)
            schema, version, seq, encoding = h.schema, h.version, h.seq, MESSAGE_ENCODING
        except codec.DecodeError:
            schema, version, seq, encoding = "", 0, 0, RAW_ENCODING
        ident = (key, schema, version)
        if ident not in self._channels:
            schema_id = 0
            if schema:
                if (schema, version) not in self._schemas:
                    doc = json.dumps(schema_document(schema, version)).encode()
                    self._schemas[(schema, version)] = writer.register_schema(schema, SCHEMA_ENCODING, doc)
                schema_id = self._schemas[(schema, version)]
            channel_id = writer.register_channel(
                key, encoding, schema_id, {"schema_version": str(version)} if schema else {}
            )
            label = f"{schema} v{version}" if schema else "(raw bytes)"
            self._channels[ident] = (channel_id, ChannelCount(key, label))
        channel_id, count = self._channels[ident]
        writer.add_message(channel_id, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)
        count.messages += 1
        count.bytes += len(data)
        if schema in self._cdr:
            self._write_cdr(writer, key, schema, data, t_ns)
        self._last_ns = time.monotonic_ns()
        if schema == EndOfStream.SCHEMA:
            self._open_keys.discard(key)
            self._ended_keys.add(key)
        elif schema and key not in self._ended_keys:
            self._open_keys.add(key)

    def _write_cdr(self, writer: Writer, key: str, schema: str, data: bytes, t_ns: int) -> None:
        """The message's ROS 2 twins, each on its ``(topic, ROS type)`` channel."""
        try:
            records = self._cdr[schema](codec.decode(data))
        except Exception as exc:  # a message the mapping cannot take stays in its msgpack channel
            self.cdr_failures += 1
            if self.cdr_failures == 1:
                print(f"trailflow record: not written as ROS 2 ({schema} on {key}): {exc}", file=sys.stderr)
            return
        for suffix, ros_type, definition, cdr in records:
            topic = f"/{key}{suffix}"
            ident = (topic, ros_type, -1)
            if ident not in self._channels:
                if (ros_type, -1) not in self._schemas:
                    self._schemas[(ros_type, -1)] = writer.register_schema(
                        ros_type, ROS2_SCHEMA_ENCODING, definition.encode()
                    )
                channel_id = writer.register_channel(topic, CDR_ENCODING, self._schemas[(ros_type, -1)])
                self._channels[ident] = (channel_id, ChannelCount(topic, ros_type))
            channel_id, count = self._channels[ident]
            writer.add_message(channel_id, log_time=t_ns, data=cdr, publish_time=t_ns, sequence=count.messages)
            count.messages += 1
            count.bytes += len(cdr)

    def run(
        self, stop: threading.Event, duration_s: float | None = None, ready: typing.Callable[[], None] = lambda: None
    ) -> RecordSummary:
        """Record until ``stop`` is set, ``duration_s`` passes or (``until_end``) the streams end.

        ``ready`` is called once the subscriptions are in place.
        """
        started = time.monotonic()
        with open(self.path, "wb") as f:
            writer = Writer(f, compression=self.compression)
            writer.start(profile=PROFILE, library="trailflow")
            subs = [self.session.declare_subscriber(k, self._on_sample) for k in self.key_exprs]
            ready()
            try:
                while True:
                    try:
                        self._write(writer, *self._queue.get(timeout=0.1))
                    except queue.Empty:
                        if self._should_stop(stop, started, duration_s):
                            break
            finally:
                for s in subs:
                    s.undeclare()
                while not self._queue.empty():  # what arrived before the undeclare is kept
                    self._write(writer, *self._queue.get_nowait())
                writer.finish()
        return RecordSummary(
            self.path, [c for _, c in self._channels.values()], self._dropped, time.monotonic() - started
        )

    def _should_stop(self, stop: threading.Event, started: float, duration_s: float | None) -> bool:
        if stop.is_set():
            return True
        if duration_s is not None and time.monotonic() - started >= duration_s:
            return True
        quiet = (time.monotonic_ns() - self._last_ns) / 1e9 >= self.quiet_s
        return self.until_end and bool(self._ended_keys) and not self._open_keys and quiet


# ---- reading ------------------------------------------------------------------------------


@dataclass
class ChannelInfo:
    topic: str
    schema: str
    version: int
    encoding: str
    messages: int
    fields: list[dict] | None = None


@dataclass
class FileInfo:
    path: str
    size_bytes: int
    messages: int
    start_ns: int
    end_ns: int
    channels: list[ChannelInfo]

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.messages else 0.0


def info(path: str | Path) -> FileInfo:
    """Channels, counts and time span of a recording, from its summary section."""
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except McapError as exc:
            raise ValueError(f"not a readable MCAP file ({type(exc).__name__} {exc})") from None
    if summary is None or summary.statistics is None:
        raise ValueError(f"{path}: no MCAP summary (was the recording interrupted before it finished?)")
    stats = summary.statistics
    channels = []
    for cid, ch in sorted(summary.channels.items()):
        sch = summary.schemas.get(ch.schema_id)
        doc = json.loads(sch.data) if sch is not None and sch.encoding == SCHEMA_ENCODING else {}
        channels.append(
            ChannelInfo(
                ch.topic,
                sch.name if sch else "",
                int(doc.get("version", 0)),
                ch.message_encoding,
                stats.channel_message_counts.get(cid, 0),
                doc.get("fields"),
            )
        )
    return FileInfo(
        str(path),
        Path(path).stat().st_size,
        stats.message_count,
        stats.message_start_time,
        stats.message_end_time,
        channels,
    )


def format_info(fi: FileInfo) -> str:
    lines = [
        f"{fi.path}: {fi.messages} messages on {len(fi.channels)} channels, {fi.duration_s:.2f} s, "
        f"{fi.size_bytes / 2**20:.1f} MiB"
    ]
    width = max((len(c.topic) for c in fi.channels), default=5)
    lines.append(f"  {'TOPIC':<{width}}  {'SCHEMA':<28} {'MESSAGES':>9}")
    for c in sorted(fi.channels, key=lambda c: (c.topic, c.schema)):
        schema = (
            f"{c.schema} v{c.version}" if c.version else f"{c.schema} ({c.encoding})" if c.schema else f"({c.encoding})"
        )
        lines.append(f"  {c.topic:<{width}}  {schema:<28} {c.messages:>9}")
    return "\n".join(lines)


def rename_namespace(key: str, namespace: str | None) -> str:
    """``trailflow/<old>/rest`` -> ``trailflow/<namespace>/rest`` (other keys unchanged)."""
    parts = key.split("/")
    if namespace and len(parts) > 2 and parts[0] == keys.ROOT:
        parts[1] = namespace
    return "/".join(parts)


# ---- replay -------------------------------------------------------------------------------


def live_graphs(session: zenoh.Session, topics: set[str]) -> dict[str, Graph]:
    """The graphs served by launchers in the namespaces of ``topics``."""
    graphs: dict[str, Graph] = {}
    for ns in sorted({t.split("/")[1] for t in topics if t.startswith(keys.ROOT + "/")}):
        graphs.update(fetch_graphs(session, ns))
    return graphs


def wait_for_consumers(
    session: zenoh.Session, graphs: dict[str, Graph], topics: set[str], timeout_s: float, out=sys.stdout
) -> list[str]:
    """Wait until every live operator subscribed to one of ``topics`` is alive; the ones waited for.

    Hosts subscribe before declaring their liveliness token, so once the token is seen, messages
    published now reach the operator.
    """
    want = {ns: {op for t in topics for op in g.consumers_of(t)} for ns, g in graphs.items()}
    waited = sorted(f"{ns}/{op}" for ns, ops in want.items() for op in ops)
    if waited:
        out.write(f"trailflow replay: waiting for {', '.join(waited)}\n")
        out.flush()
    deadline = time.monotonic() + timeout_s
    while waited:
        missing = []
        for ns, ops in want.items():
            alive = {
                keys.split_alive(str(r.ok.key_expr))[1]
                for r in session.liveliness().get(keys.alive(ns), timeout=1.0)
                if r.ok is not None
            }
            missing += [f"{ns}/{op}" for op in ops - alive]
        if not missing:
            break
        if time.monotonic() >= deadline:
            raise TimeoutError(f"not alive after {timeout_s:.0f} s: {', '.join(sorted(missing))}")
        time.sleep(0.1)
    return waited


@dataclass
class ReplaySummary:
    messages: int
    channels: int
    duration_s: float


def replay(
    session: zenoh.Session,
    path: str | Path,
    rate: float = 1.0,
    namespace: str | None = None,
    topics: set[str] | None = None,
    stop: threading.Event | None = None,
) -> ReplaySummary:
    """Publish a recording's messages in log-time order, ``rate`` times real time (0: at once).

    ``topics``: only these recorded topics (all when None); ``namespace`` renames the keys' namespace.
    """
    stop = stop or threading.Event()
    publishers: dict[str, zenoh.Publisher] = {}
    voices: dict[tuple[str, str], speakers.Voice] = {}  # consumers take data only from a speaker
    sent = 0
    started = time.monotonic()
    first_ns: int | None = None
    try:
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(
                topics=sorted(topics) if topics else None, log_time_order=True
            ):
                if stop.is_set():
                    break
                if channel.message_encoding == CDR_ENCODING:  # ROS 2 twins of recorded messages
                    continue
                if first_ns is None:
                    first_ns = message.log_time
                if rate > 0:
                    delay = started + (message.log_time - first_ns) / 1e9 / rate - time.monotonic()
                    if delay > 0 and stop.wait(delay):
                        break
                key = rename_namespace(channel.topic, namespace)
                pub = publishers.get(key)
                if pub is None:
                    _voice(session, voices, key)
                    pub = publishers[key] = session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
                    )
                pub.put(message.data, source_info=zenoh.SourceInfo(pub.id, sent))  # numbered: no duplicates
                sent += 1
    finally:
        for pub in publishers.values():
            pub.undeclare()
        for voice in voices.values():
            voice.close()
    return ReplaySummary(sent, len(publishers), time.monotonic() - started)


def _voice(session: zenoh.Session, voices: dict[tuple[str, str], speakers.Voice], key: str) -> None:
    """Speak for the operator whose data ``key`` is, so that its consumers take what is replayed."""
    data = keys.split_data(key)
    if data is not None and (data[0], data[1]) not in voices:
        voices[data[0], data[1]] = speakers.Voice(session, data[0], data[1])


# ---- commands -----------------------------------------------------------------------------


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    return stop


def record_main(argv: list[str]) -> int:
    """Record keys to an MCAP file."""
    p = argparse.ArgumentParser(prog="trailflow record", description="record keys to an MCAP file")
    p.add_argument("keys", nargs="*", help="key expressions or OPERATOR/PORT (default: every data key)")
    p.add_argument("-o", "--output", help="MCAP file to write")
    p.add_argument("--info", metavar="FILE", help="list the channels, counts and duration of a recording")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument(
        "--until-end",
        action="store_true",
        help="stop once every stream recorded has ended (EndOfStream) and 1 s passed quietly",
    )
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd", help="MCAP chunk compression")
    p.add_argument(
        "--no-ros2", action="store_true", help="no ROS 2 CDR channels beside the msgpack ones (maps, poses, frames)"
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"router to join (default {DEFAULT_CONNECT[0]}); repeatable",
    )
    p.add_argument("--namespace", default="*", help="namespace of OPERATOR/PORT keys and the default (all)")
    args = p.parse_args(argv)
    if args.info:
        return _print_info(args.info)
    if not args.output:
        p.error("-o/--output is required (or --info FILE)")
    key_exprs = [resolve_key(k, args.namespace) for k in args.keys] or [f"{keys.ROOT}/{args.namespace}/**"]
    stop = _stop_on_signals()
    try:
        session = join(args.connect or DEFAULT_CONNECT)
    except NotConnected as exc:
        print(f"trailflow record: {exc}", file=sys.stderr)
        return 1
    with session:
        for graph in fetch_graphs(session, args.namespace).values():
            import_message_modules(graph)  # so schema records carry field lists
        recorder = Recorder(session, key_exprs, args.output, args.compression, args.until_end, ros2=not args.no_ros2)
        summary = recorder.run(
            stop,
            args.duration,
            ready=lambda: print(
                f"trailflow record: {', '.join(key_exprs)} -> {args.output} (Ctrl-C to stop)", flush=True
            ),
        )
    print(
        f"trailflow record: {summary.messages} messages on {len(summary.channels)} channels in "
        f"{summary.duration_s:.1f} s; dropped {summary.dropped}",
        flush=True,
    )
    for c in sorted(summary.channels, key=lambda c: c.topic):
        print(f"  {c.topic}  {c.schema}  {c.messages} messages, {c.bytes / 2**20:.2f} MiB")
    return 0


def _print_info(path: str) -> int:
    try:
        print(format_info(info(path)))
    except (OSError, ValueError) as exc:
        print(f"trailflow: cannot read {path}: {exc}", file=sys.stderr)
        return 1
    return 0


def replay_main(argv: list[str]) -> int:
    """Publish an MCAP recording back on its keys, at its own pace or another."""
    p = argparse.ArgumentParser(prog="trailflow replay", description="publish a recording back on its keys")
    p.add_argument("file")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (2: twice as fast; 0: as fast as possible)")
    p.add_argument("--topics", nargs="+", metavar="KEYEXPR", help="replay only channels matching these")
    p.add_argument("--namespace", help="publish into this namespace instead of the recorded one")
    p.add_argument(
        "--all",
        action="store_true",
        help="also replay keys that an operator of the live graph produces (skipped by default)",
    )
    p.add_argument(
        "--wait",
        type=float,
        default=30.0,
        help="seconds to wait for the live operators subscribed to the replayed keys",
    )
    p.add_argument("--info", action="store_true", help="list the file's channels and exit")
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"router to join (default {DEFAULT_CONNECT[0]}); repeatable",
    )
    args = p.parse_args(argv)
    if args.info:
        return _print_info(args.file)
    if args.rate < 0:
        p.error("--rate must be >= 0")
    try:
        fi = info(args.file)
    except (OSError, ValueError) as exc:
        print(f"trailflow: cannot read {args.file}: {exc}", file=sys.stderr)
        return 1
    wanted = [zenoh.KeyExpr(t) for t in args.topics or []]
    chosen = {c.topic for c in fi.channels if not wanted or any(w.intersects(zenoh.KeyExpr(c.topic)) for w in wanted)}
    stop = _stop_on_signals()
    try:
        session = join(args.connect or DEFAULT_CONNECT)
    except NotConnected as exc:
        print(f"trailflow replay: {exc}", file=sys.stderr)
        return 1
    with session:
        graphs = live_graphs(session, {rename_namespace(t, args.namespace) for t in chosen})
        produced = {k for g in graphs.values() for k in g.output_schemas()}
        skipped = {t for t in chosen if rename_namespace(t, args.namespace) in produced} if not args.all else set()
        if skipped:
            print(
                f"trailflow replay: skipping {', '.join(sorted(skipped))} (produced by the live graph; --all "
                f"replays them too)",
                flush=True,
            )
        chosen -= skipped
        # the recorded producers are not running: stand in for them when consumers ask for their history
        data_keys = [keys.split_data(rename_namespace(t, args.namespace)) for t in chosen]
        stand_ins = [recovery.stand_in_history(session, *k) for k in data_keys if k is not None]
        try:
            wait_for_consumers(session, graphs, {rename_namespace(t, args.namespace) for t in chosen}, args.wait)
        except TimeoutError as exc:
            print(f"trailflow replay: {exc}", file=sys.stderr)
            return 1
        print(
            f"trailflow replay: {len(chosen)} channels of {args.file}, {fi.duration_s:.1f} s recorded, "
            f"rate {args.rate:g}",
            flush=True,
        )
        summary = replay(session, args.file, args.rate, args.namespace, chosen, stop)
        for q in stand_ins:
            q.undeclare()
    print(
        f"trailflow replay: sent {summary.messages} messages on {summary.channels} keys in {summary.duration_s:.1f} s",
        flush=True,
    )
    return 0
