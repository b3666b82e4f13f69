"""Fuzz the default graph: malformed and foreign messages on every input key, and the map unchanged.

Runs ``dataflow.yaml`` twice on the same sim scene, lossless (the detector's frames queue blocks,
so both runs see the same messages): once clean, once while this script publishes ``--count``
messages on every input key of the graph. Half of them come from a session that does not speak
for the key's operator (they must count as ``foreign``); the other half speak for it and are
malformed: random bytes, real messages of that key truncated, with flipped envelope bytes or a
broken prefix, and well-formed messages of another schema (they must count as decode errors).
Mutants that still decode as a message the port takes are not sent (they are data, not garbage).

It checks that the scene was still running when the fuzz ended (a consumer that had finished
counts nothing), that no operator crashed or restarted, that every consumer counted every message
sent to it, and that every map file is byte-for-byte the clean run's. Prints a table, writes JSON.

    .venv/bin/python benchmarks/fuzz.py [--count 10000] [--duration 30]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import yaml
import zenoh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from runtime import codec, dataflow, flatten, keys, speakers, validate  # noqa: E402
from runtime.messages import Count, Message, Stats, message_type  # noqa: E402
from tests.runtime.running import RunningGraph, unique_namespace  # noqa: E402

SINKS = ("ros2", "evaluate")  # operators whose lossy inputs cannot change a map


def lossless_flow(tmp: Path, namespace: str, duration_s: float) -> Path:
    """dataflow.yaml with every lossy input that leads to a map blocking (the detector's frames and
    SLAM's masks would otherwise be dropped by timing, which the fuzz's load changes), SLAM's back
    end inline (both runs map the same), a shorter scene and outputs under ``tmp``."""
    flow = yaml.safe_load((REPO / "dataflow.yaml").read_text())
    flow["namespace"] = namespace
    ops = {op["id"]: op for op in flow["operators"]}
    ops["camera"]["params"]["duration_s"] = duration_s
    ops["detect"]["inputs"]["frames"]["queue_size"] = 4
    for op in flow["operators"]:
        if op["id"] not in SINKS:
            for link in op.get("inputs", {}).values():
                if isinstance(link, dict) and not link.get("recover"):
                    link["queue_policy"] = "block"
    ops["slam"].setdefault("params", {})["synchronous"] = True
    ops["fusion"]["params"]["out_dir"] = str(tmp / "maps")
    ops["evaluate"]["params"]["out_dir"] = str(tmp / "scores")
    path = tmp / "flow.yaml"
    path.write_text(yaml.safe_dump(flow, sort_keys=False))
    return path


def input_keys(path: Path) -> dict[str, tuple[str, type[Message], list[str]]]:
    """Every key some operator reads: (producer, the message type it carries, its consumers)."""
    records = flatten.build(validate.resolve(dataflow.load(path)))
    found: dict[str, tuple[str, type[Message], list[str]]] = {}
    for rec in records.values():
        for i in rec.inputs:
            producer = records[i.source]
            out = next(o for o in producer.outputs if o.port == i.source_port)
            entry = found.setdefault(out.key, (i.source, message_type(out.schema) or Message, []))
            entry[2].append(f"{rec.id}.{i.port}")
    return found


def rejected(payload: bytes, expected: type[Message]) -> bool:
    """True if a consumer of ``expected`` would count ``payload`` as malformed."""
    try:
        return not isinstance(codec.decode(payload), expected)
    except Exception:
        return True


def mutants(rng: np.random.Generator, real: list[bytes], expected: type[Message]):
    """Endless malformed payloads for a port of ``expected`` (from its real messages when there are some)."""
    other = codec.encode(Count(value=7))
    while True:
        kind = int(rng.integers(0, 5 if real else 2))
        if kind == 0:
            p = rng.bytes(int(rng.integers(0, 512)))
        elif kind == 1:
            p = other if expected is not Count else rng.bytes(8)
        else:
            base = bytearray(real[int(rng.integers(0, len(real)))])
            if kind == 2:
                p = bytes(base[: int(rng.integers(0, len(base)))])
            elif kind == 3:
                head = min(len(base), 96)
                for at in rng.integers(0, head, size=int(rng.integers(1, 6))):
                    base[at] ^= int(rng.integers(1, 256))
                p = bytes(base)
            else:
                base[4:8] = rng.bytes(4)  # the envelope length
                p = bytes(base)
        if rejected(p, expected):
            yield p


def capture(session: zenoh.Session, keyset: list[str], store: dict[str, list[bytes]]) -> list:
    """Keep the first few real payloads of each key (the mutants' raw material)."""

    def on(sample: zenoh.Sample) -> None:
        got = store.setdefault(str(sample.key_expr), [])
        if len(got) < 8:
            got.append(sample.payload.to_bytes())

    return [session.declare_subscriber(k, on) for k in keyset]


def fuzz(
    session: zenoh.Session,
    ns: str,
    found: dict[str, tuple[str, type[Message], list[str]]],
    real: dict[str, list[bytes]],
    count: int,
    seed: int,
) -> dict[str, int]:
    """Publish ``count`` messages on each key: half foreign, half malformed from a speaker. Sent per key."""
    rng = np.random.default_rng(seed)
    sent: dict[str, int] = {}
    voices = [speakers.Voice(session, ns, producer) for producer in {p for p, _, _ in found.values()}]
    block = zenoh.CongestionControl.BLOCK
    for key, (_, expected, _) in found.items():
        gen = mutants(rng, real.get(key, []), expected)
        pub = session.declare_publisher(key, congestion_control=block, reliability=zenoh.Reliability.RELIABLE)
        for n in range(count):
            if n % 2:  # numbered from 0 like a real publisher: a recovered input sees no gap
                pub.put(next(gen), source_info=zenoh.SourceInfo(pub.id, n // 2))
            else:  # a stranger: no source info, the garbage never reaches a decoder
                session.put(key, next(gen), congestion_control=block)
        pub.undeclare()
        sent[key] = count
    for v in voices:
        v.close()
    return sent


def run(flow: Path, ns: str, found, count: int | None, seed: int) -> dict:
    final: dict[str, Stats] = {}
    lock = threading.Lock()
    with RunningGraph(["run", str(flow)], ns) as g:

        def on_stats(sample: zenoh.Sample) -> None:
            s = codec.decode(sample.payload.to_bytes(), Stats)
            with lock:
                final[s.operator] = s

        subs = [g.session.declare_subscriber(keys.stats(ns, "*"), on_stats)]
        sent: dict[str, int] = {}
        fuzz_s = 0.0
        live = True
        if count:
            real: dict[str, list[bytes]] = {}
            subs += capture(g.session, sorted(found), real)
            g.next_stats("track", timeout=120, where=lambda s: s.outputs["tracks"].messages > 0)
            t0 = time.monotonic()
            sent = fuzz(g.session, ns, found, real, count, seed)
            fuzz_s = time.monotonic() - t0
            with lock:
                live = (final["camera"].progress or 0.0) < 1.0 if "camera" in final else False
        code = g.wait(timeout=900)
        for s in subs:
            s.undeclare()
        output = g.output()
    return {"code": code, "stats": final, "sent": sent, "fuzz_s": fuzz_s, "live": live, "output": output}


def maps(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((folder / "maps").glob("*.pgm"))}


def cells_differing(clean: dict[str, bytes], fuzzed: dict[str, bytes]) -> dict[str, int | None]:
    """Per map file, how many cells differ (None: missing from one run, or another size)."""
    out: dict[str, int | None] = {}
    for name in sorted(set(clean) | set(fuzzed)):
        a, b = (
            cv2.imdecode(np.frombuffer(m[name], np.uint8), cv2.IMREAD_UNCHANGED) if name in m else None
            for m in (clean, fuzzed)
        )
        out[name] = int((a != b).sum()) if a is not None and b is not None and a.shape == b.shape else None
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=10_000, help="messages per input key")
    ap.add_argument("--duration", type=float, default=30.0, help="length of the sim scene, seconds")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "fuzz.json"))
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        results = {}
        for name, count in (("clean", None), ("fuzzed", args.count)):
            (tmp / name).mkdir()
            ns = unique_namespace("fuzz")
            flow = lossless_flow(tmp / name, ns, args.duration)
            found = input_keys(flow)
            results[name] = run(flow, ns, found, count, args.seed)
            results[name]["maps"] = maps(tmp / name)

    fuzzed = results["fuzzed"]
    rows, problems = [], []
    for key, (_, _, consumers) in sorted(found.items()):
        for c in consumers:
            op, port = c.split(".")
            s = fuzzed["stats"].get(op)
            got = s.inputs[port] if s else None
            counted = (got.decode_errors + got.foreign) if got else 0
            rows.append(
                {
                    "key": key.split("/", 2)[2],
                    "consumer": c,
                    "sent": fuzzed["sent"].get(key, 0),
                    "foreign": got.foreign if got else None,
                    "decode_errors": got.decode_errors if got else None,
                }
            )
            if counted != fuzzed["sent"].get(key, 0):
                problems.append(f"{c}: counted {counted} of {fuzzed['sent'].get(key, 0)} on {key}")
    if not fuzzed["live"]:  # consumers that had finished counted nothing: not a finding about them
        problems.append(f"the scene ended before the fuzz did ({fuzzed['fuzz_s']:.0f} s): raise --duration")
    for name, r in results.items():
        if r["code"] != 0:
            problems.append(f"{name} run exited with {r['code']}")
        restarted = sorted(op for op, s in r["stats"].items() if s.restarts)
        if restarted:
            problems.append(f"{name} run restarted {', '.join(restarted)}")
    same_maps = results["clean"]["maps"] == fuzzed["maps"] and bool(fuzzed["maps"])
    differ = cells_differing(results["clean"]["maps"], fuzzed["maps"])
    if not same_maps:
        problems.append(f"maps differ from the clean run's (cells differing: {differ})")

    print(f"{'key':<22} {'consumer':<22} {'sent':>7} {'foreign':>8} {'malformed':>10}")
    for r in rows:
        print(f"{r['key']:<22} {r['consumer']:<22} {r['sent']:>7} {r['foreign']!s:>8} {r['decode_errors']!s:>10}")
    total = sum(fuzzed["sent"].values())
    print(
        f"{total} messages on {len(fuzzed['sent'])} keys in {fuzzed['fuzz_s']:.1f} s; "
        f"maps {'identical to' if same_maps else 'DIFFERENT from'} the clean run's ({len(fuzzed['maps'])} files)"
    )
    for p in problems:
        print("PROBLEM:", p)
    Path(args.out).write_text(
        json.dumps(
            {
                "count_per_key": args.count,
                "duration_s": args.duration,
                "messages": total,
                "fuzz_s": round(fuzzed["fuzz_s"], 2),
                "rows": rows,
                "maps_identical": same_maps,
                "cells_differing": differ,
                "map_files": sorted(fuzzed["maps"]),
                "problems": problems,
            },
            indent=1,
        )
        + "\n"
    )
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
