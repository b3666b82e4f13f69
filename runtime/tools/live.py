"""Tools that join a running graph as a Zenoh client: ``list``, ``echo``, ``hz``."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import threading
import time
from typing import Any

import numpy as np
import zenoh

from runtime import codec, keys, schema, zenohcfg
from runtime.errors import TrailflowError
from runtime.messages import Stats
from runtime.stats import RateMeter


class NotConnected(TrailflowError):
    """No router answered at the given endpoints."""


def resolve_key(key: str, namespace: str) -> str:
    """A full key expression, or ``operator/port`` in ``namespace``."""
    return key if key.startswith(keys.ROOT + "/") else f"{keys.ROOT}/{namespace}/{key}"


def join(connect: list[str]) -> zenoh.Session:
    """A client session of a router, or :class:`NotConnected` with a hint when none answers."""
    try:
        return zenoh.open(zenohcfg.client(connect))
    except zenoh.ZError:
        raise NotConnected(
            f"no router answered at {', '.join(connect)}; is a launcher running there "
            f"(`trailflow run ... --listen ENDPOINT` or `trailflow up`)?"
        ) from None


def summarise(value: Any, depth: int = 0) -> str:
    """Short text for a decoded value: arrays by shape/dtype, long lists by length."""
    if isinstance(value, np.ndarray):
        if value.size <= 6:
            return np.array2string(value, precision=3, separator=",").replace("\n", "")
        return f"ndarray{tuple(value.shape)} {value.dtype}"
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = [f for f in dataclasses.fields(value) if f.name != "header"]
        inner = ", ".join(f"{f.name}={summarise(getattr(value, f.name), depth + 1)}" for f in fields)
        return f"{type(value).__name__}({inner})"
    if isinstance(value, (list, tuple)):
        if len(value) > 4 or depth > 2:
            return f"[{len(value)} items]"
        return "[" + ", ".join(summarise(v, depth + 1) for v in value) + "]"
    if isinstance(value, dict):
        if len(value) > 8 or depth > 2:
            return f"{{{len(value)} keys}}"
        return "{" + ", ".join(f"{k}: {summarise(v, depth + 1)}" for k, v in value.items()) + "}"
    if isinstance(value, bytes):
        return f"<{len(value)} bytes>"
    if isinstance(value, float):
        return f"{value:.4g}"
    return repr(value)


def jsonable(value: Any, max_array: int | None = None) -> Any:
    """A decoded value as JSON data: structs as objects, arrays as nested lists (or, past
    ``max_array`` elements, their dtype and shape), bytes by length, NaN as null."""
    if isinstance(value, np.ndarray):
        if max_array is not None and value.size > max_array:
            return {"dtype": value.dtype.str, "shape": list(value.shape)}
        return jsonable(value.tolist())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: jsonable(getattr(value, f.name), max_array) for f in dataclasses.fields(value) if f.name != "header"
        }
    if isinstance(value, (list, tuple)):
        return [jsonable(v, max_array) for v in value]
    if isinstance(value, dict):
        return {str(k): jsonable(v, max_array) for k, v in value.items()}
    if isinstance(value, bytes):
        return {"bytes": len(value)}
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def echo(
    key: str,
    connect: list[str],
    namespace: str,
    count: int | None,
    out=sys.stdout,
    as_json: bool = False,
    max_array: int | None = 64,
) -> int:
    """Print each message on ``key`` as one line (text or JSON); undecodable payloads are reported, not fatal."""
    schema.load_message_modules()
    key = resolve_key(key, namespace)
    done = threading.Event()
    seen = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        for part in codec.messages_or_sample(sample.payload.to_bytes()):  # a batch carries several
            show(sample, part)

    def show(sample: zenoh.Sample, data: codec.Buffer) -> None:
        if count is not None and seen[0] >= count:
            return
        try:
            msg = codec.decode(data)
            h = msg.header
            if as_json:
                head = {"key": str(sample.key_expr), "schema": h.schema, "version": h.version, "seq": h.seq}
                line = json.dumps({**head, "stamp_ns": h.stamp_ns, "body": jsonable(msg, max_array)})
            else:
                line = f"{sample.key_expr} seq={h.seq} stamp={h.stamp_ns} {summarise(msg)}"
        except codec.MessageError as exc:
            if as_json:
                line = json.dumps({"key": str(sample.key_expr), "bytes": len(data), "error": str(exc)})
            else:
                line = f"{sample.key_expr} <{len(data)} bytes, not decodable: {exc}>"
        out.write(line + "\n")
        out.flush()
        seen[0] += 1
        if count is not None and seen[0] >= count:
            done.set()

    with join(connect) as session:
        session.declare_subscriber(key, on_sample)
        try:
            while not done.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
    return 0


def hz(key: str, connect: list[str], namespace: str, window_s: float, duration_s: float | None, out=sys.stdout) -> int:
    """Print the rate (and size) of messages on ``key`` once a second."""
    key = resolve_key(key, namespace)
    meter = RateMeter(window_s)
    sizes: list[int] = []
    kinds: set[str] = set()
    stop = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        try:
            parts = codec.messages(data)  # a batch carries several (runtime.batching)
            for part in parts:
                h = codec.peek_header(part)
                kinds.add(f"{h.schema} v{h.version}")
        except codec.MessageError:
            parts = [data]
            kinds.add("not trailflow messages")
        meter.tick(len(parts))
        sizes.extend(len(p) for p in parts)

    start = time.monotonic()
    with join(connect) as session:
        session.declare_subscriber(key, on_sample)
        try:
            while not stop.wait(1.0):
                size = f", mean {np.mean(sizes[-100:]) / 1024:.1f} KiB" if sizes else ""
                what = f" ({', '.join(sorted(kinds))})" if kinds else ""
                out.write(f"{key}: {meter.rate():.1f} Hz over {window_s:.0f} s, {meter.count} total{size}{what}\n")
                out.flush()
                if duration_s is not None and time.monotonic() - start >= duration_s:
                    break
        except KeyboardInterrupt:
            pass
    return 0


def list_operators(connect: list[str], namespace: str, out=sys.stdout) -> int:
    """Live operators from liveliness tokens, with machine, pid and uptime from their stats."""
    with join(connect) as session:
        alive: list[tuple[str, str, str]] = []
        for reply in session.liveliness().get(keys.alive(namespace, "*", "*"), timeout=3.0):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                alive.append((parts[1], parts[-2], parts[-1]))
        stats: dict[tuple[str, str], Stats] = {}
        wanted = {(ns, op) for ns, _, op in alive}
        got_all = threading.Event()

        def on_stats(sample: zenoh.Sample) -> None:
            try:
                s = codec.decode(sample.payload.to_bytes(), Stats)
            except codec.MessageError:
                return
            stats[(str(sample.key_expr).split("/")[1], s.operator)] = s
            if wanted <= set(stats):
                got_all.set()

        if alive:
            sub = session.declare_subscriber(keys.stats(namespace, "*"), on_stats)
            got_all.wait(2.5)  # stats come every second
            sub.undeclare()
    if not alive:
        out.write("no live operators\n")
        return 1
    out.write(f"{'NAMESPACE':<16} {'MACHINE':<12} {'OPERATOR':<16} {'PID':>7} {'UPTIME':>9} {'RESTARTS':>8}\n")
    for ns, machine, op in sorted(alive):
        s = stats.get((ns, op))
        pid = str(s.pid) if s else "?"
        up = f"{s.uptime_s:.1f}s" if s else "?"
        restarts = str(s.restarts) if s else "?"
        out.write(f"{ns:<16} {machine:<12} {op:<16} {pid:>7} {up:>9} {restarts:>8}\n")
    return 0
