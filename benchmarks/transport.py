"""Operator-to-operator transport: the runtime against raw zenoh-python, same run.

For each payload (64 B, a 640x480x3 frame, 1 MiB) one source sends at 100 Hz to one sink: one-way
latency (stamp at send, clock read at receipt, same host; each system's first 20 messages
dropped), then as fast as it can with lossless (blocking) delivery at 64 B and 1 MiB: messages per
second, no drops allowed. Start-up is launch to first message delivered. The raw pair runs with
the glibc malloc settings trailflow gives its hosts (runtime/supervisor.py) and the same topology
(peer sessions linked to a local router). Rounds are interleaved so both see the same machine
load; the table shows medians of rounds and the ratios to raw Zenoh. Writes JSON.

Rows: ``raw zenoh``; ``raw credit``, the same pair paced by the hosts' credit protocol
(runtime/flow.py's gate and valve, queue_size 64), i.e. the floor of any credit-paced lossless
link; ``trailflow``; and
``dora-rs`` Python nodes when dora-rs-cli is installed. ``--base CHECKOUT`` adds ``trailflow@base``,
another checkout run by the same harness, for a before/after in one sitting.

    .venv/bin/python benchmarks/transport.py [--out benchmarks/results/transport.json] [--seconds 3] [--rounds 3]
        [--systems "raw zenoh,trailflow"] [--payloads "64 B"] [--base ../other-checkout]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import struct
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from runtime import Operator, Param, Source  # noqa: E402
from runtime.messages import Blob  # noqa: E402
from runtime.supervisor import MALLOC_TUNING  # noqa: E402

PAYLOADS = {"64 B": 64, "640x480x3 frame": 640 * 480 * 3, "1 MiB": 2**20}
FLAT_OUT = {"64 B": 20000, "1 MiB": 600}  # messages sent flat out (throughput) per payload
RATE_HZ = 100.0
SKIP = 20  # first messages of each run left out of the latency figures
SYSTEMS = ("raw zenoh", "raw credit", "trailflow")  # and dora-rs when its CLI is installed


class BenchSource(Source):
    """Sends ``count`` Blobs of ``size`` bytes at ``rate_hz`` (0: flat out), stamped at send."""

    OUTPUTS = {"out": Blob}
    PARAMS = {"size": Param(int, 64), "count": Param(int, 1000), "rate_hz": Param(float, 0.0)}

    def run(self) -> None:
        data = np.frombuffer(os.urandom(self.params.size), np.uint8)
        start = time.monotonic()
        for i in range(self.params.count):
            if self.params.rate_hz and not self.sleep_until(start + i / self.params.rate_hz):
                return
            if self.stopping():
                return
            self.send("out", Blob(data=data), stamp_ns=time.time_ns())


class BenchSink(Operator):
    """Records one-way latency and sequence gaps; writes them to ``path`` at the end."""

    INPUTS = {"in": Blob}
    PARAMS = {"path": Param(str)}

    def setup(self) -> None:
        self.latencies: list[float] = []
        self.seqs: list[int] = []
        self.first = self.last = None

    def on_input(self, port: str, msg: Blob) -> None:
        now = time.time_ns()
        self.latencies.append((now - msg.header.stamp_ns) / 1e3)
        self.seqs.append(msg.header.seq)
        self.first = self.first or now
        self.last = now

    def finish(self) -> None:
        Path(self.params.path).write_text(
            json.dumps(
                {
                    "latency_us": self.latencies,
                    "seqs": self.seqs,
                    "span_s": ((self.last or 0) - (self.first or 0)) / 1e9,
                    "first_ns": self.first,
                }
            )
        )


def run_runtime(size: int, count: int, rate_hz: float, block: bool, repo: Path = REPO) -> dict:
    """The graph source -> sink through ``trailflow run`` of the checkout at ``repo``."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "sink.json"
        flow = Path(tmp) / "flow.yaml"
        policy = "block" if block else "drop_oldest"
        flow.write_text(
            textwrap.dedent(f"""
            name: bench
            operators:
              - id: src
                uses: benchmarks.transport:BenchSource
                params: {{size: {size}, count: {count}, rate_hz: {rate_hz}}}
              - id: sink
                uses: benchmarks.transport:BenchSink
                inputs: {{in: {{source: src/out, queue_size: 64, queue_policy: {policy}}}}}
                params: {{path: "{out}"}}
            """)
        )
        env = dict(os.environ, PYTHONPATH=str(repo))
        launched = time.time_ns()
        subprocess.run(
            [sys.executable, "-m", "runtime.cli", "run", str(flow), "--quiet"],
            check=True,
            env=env,
            cwd=repo,
            stdout=subprocess.DEVNULL,
        )
        result = json.loads(out.read_text())
        result["startup_s"] = (result["first_ns"] - launched) / 1e9 if result.get("first_ns") else None
        return result


# ---- raw zenoh-python pair, run as subprocesses of this script ----


def _raw_session(endpoint: str):
    import zenoh

    from runtime import zenohcfg

    return zenoh.open(zenohcfg.operator_session(endpoint))


def raw_router(ready_path: str) -> None:
    import zenoh

    from runtime import zenohcfg

    s = zenoh.open(zenohcfg.router(["tcp/127.0.0.1:0"], []))
    Path(ready_path).write_text(zenohcfg.bound_locators(s)[0])
    sys.stdin.read()  # until the parent closes our stdin
    s.close()
    os._exit(0)


def _callback(fn, direct: bool):
    """``fn`` as a Zenoh handler: called on Zenoh's own thread (direct) or, zenoh-python's default,
    on a Python thread of its own that a channel feeds."""
    import zenoh

    return zenoh.handlers.Callback(fn, indirect=not direct)


def raw_sub(endpoint: str, count: int, out_path: str, ready_path: str, direct: bool, window: int) -> None:
    """Records latency; with ``window``, reports credit as a host's lossless input of that queue_size
    does (runtime.flow.InputValve)."""
    from runtime import flow

    s = _raw_session(endpoint)
    latencies: list[float] = []
    seqs: list[int] = []
    done = threading.Event()
    times: list[int] = []
    valve = flow.InputValve(s, "bench", "pub", "out", "sub", window) if window else None

    def on_sample(sample) -> None:
        data = sample.payload.to_bytes()
        now = time.time_ns()
        seq, stamp = struct.unpack_from("<qq", data)
        latencies.append((now - stamp) / 1e3)
        seqs.append(seq)
        times.append(now)
        if valve is not None:
            valve.handled(seq, len(data))
        if seq == count - 1:
            done.set()

    s.declare_subscriber("bench/raw", _callback(on_sample, direct))
    Path(ready_path).write_text("ready")
    done.wait(120)
    Path(out_path).write_text(
        json.dumps({"latency_us": latencies, "seqs": seqs, "span_s": (times[-1] - times[0]) / 1e9 if times else 0})
    )
    if valve is not None:
        valve.close()
    s.close()
    os._exit(0)


def paced(count: int, rate_hz: float) -> Iterator[int]:
    """0 .. count - 1, each once its time on a ``rate_hz`` clock has come (0: flat out): the raw and
    dora sources' pacing (the runtime's source paces with ``sleep_until``)."""
    start = time.monotonic()
    for i in range(count):
        if rate_hz:
            delay = start + i / rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        yield i


def raw_pub(endpoint: str, size: int, count: int, rate_hz: float, block: bool, window: int) -> None:
    """Sends ``count`` stamped messages; with ``window`` and ``block``, on the credit of a consumer of
    that queue_size, as a host's output does (runtime.flow.OutputGate)."""
    import zenoh

    from runtime import flow

    s = _raw_session(endpoint)
    cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
    pub = s.declare_publisher("bench/raw", congestion_control=cc)
    gate = flow.OutputGate(s, "bench", "pub", "out", {"sub": window}) if window and block else None
    never = threading.Event()
    while not pub.matching_status.matching:
        time.sleep(0.01)
    time.sleep(1.0)  # let the direct peer link settle, as the runtime's readiness wait does
    body = bytearray(os.urandom(max(size, 16)))
    for i in paced(count, rate_hz):
        struct.pack_into("<qq", body, 0, i, time.time_ns())
        payload = bytes(body)
        if gate is not None:
            gate.admit(i, len(payload), never)
        pub.put(payload)
    time.sleep(0.5)
    if gate is not None:
        gate.close()
    s.close()
    os._exit(0)


# ---- dora-rs Python nodes (when dora-rs is installed), run by `dora run` ----


def dora_src(size: int, count: int, rate_hz: float) -> None:
    """A dora node sending ``count`` stamped messages, paced by its own clock like the others.

    Pacing with dora's timer input instead loses ticks under load: its inputs keep the newest
    ``queue_size`` events (10 unless set), so late ticks are dropped, not sent late. The timer's
    first tick is the start signal: what a node sends before every node is ready (a sink still
    importing pyarrow on a loaded machine) is lost.
    """
    import pyarrow as pa
    from dora import Node

    node = Node()
    body = np.frombuffer(bytearray(os.urandom(max(size, 16))), np.uint8).copy()
    head = body[:16].view(np.int64)
    node.next()  # the first tick: the dataflow has started
    time.sleep(1.0)  # let the sink's subscription settle, as the other systems do
    for i in paced(count, rate_hz):
        head[0], head[1] = i, time.time_ns()
        node.send_output("out", pa.array(body))


def dora_sink(out_path: str) -> None:
    """A dora node recording latency and sequence numbers until its event stream ends (dora may
    deliver STOP ahead of inputs still queued, so STOP does not end the loop)."""
    import pyarrow as pa
    from dora import Node

    pa.array(np.zeros(16, np.uint8)).to_numpy()  # imported and warm before the first input, not on it
    node = Node()
    latencies: list[float] = []
    seqs: list[int] = []
    times: list[int] = []
    for event in node:
        if event["type"] == "INPUT":
            now = time.time_ns()
            seq, stamp = struct.unpack_from("<qq", event["value"].to_numpy()[:16].tobytes())
            latencies.append((now - stamp) / 1e3)
            seqs.append(seq)
            times.append(now)
    span = (times[-1] - times[0]) / 1e9 if times else 0
    first = times[0] if times else None
    Path(out_path).write_text(json.dumps({"latency_us": latencies, "seqs": seqs, "span_s": span, "first_ns": first}))


def dora_cli() -> str | None:
    """The `dora` command next to this interpreter, if dora-rs-cli is installed."""
    cli = Path(sys.executable).with_name("dora")
    return str(cli) if cli.exists() else None


def run_dora(size: int, count: int, rate_hz: float, block: bool) -> dict:
    """`dora run` of src -> sink; the sink's queue holds every message (dora has no back-pressure)."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        out = tmp / "sink.json"
        me = f"{sys.executable}"
        (tmp / "dataflow.yml").write_text(
            textwrap.dedent(f"""
            nodes:
              - id: src
                path: {me}
                args: {__file__} dora-src {size} {count} {rate_hz}
                inputs: {{start: dora/timer/millis/100}}
                outputs: [out]
              - id: sink
                path: {me}
                args: {__file__} dora-sink {out}
                inputs:
                  in: {{source: src/out, queue_size: {count + 1}}}
            """)
        )
        env = {**os.environ, "HOME": str(tmp)}  # dora writes its state under $HOME
        launched = time.time_ns()
        try:
            subprocess.run(
                [str(dora_cli()), "run", str(tmp / "dataflow.yml")],
                check=True,
                env=env,
                cwd=tmp,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                timeout=300,
            )
            result = json.loads(out.read_text())
        except (subprocess.SubprocessError, OSError, ValueError) as exc:  # a failed run: all messages lost
            print(f"dora-rs run failed: {exc}", file=sys.stderr)
            return {"latency_us": [], "seqs": [], "span_s": 0}
        result["startup_s"] = (result["first_ns"] - launched) / 1e9 if result.get("first_ns") else None
        return result


def _wait_file(path: Path, timeout: float = 30) -> str:
    deadline = time.monotonic() + timeout
    while not path.exists() or not path.read_text():
        if time.monotonic() > deadline:
            raise TimeoutError(path)
        time.sleep(0.02)
    return path.read_text()


def run_raw(
    size: int, count: int, rate_hz: float, block: bool, env: dict | None = None, direct: bool = False, window: int = 0
) -> dict:
    me = [sys.executable, __file__]
    env = {**os.environ, **(env or {})}
    opts = [str(int(direct)), str(window)]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        router = subprocess.Popen(me + ["raw-router", str(tmp / "router")], stdin=subprocess.PIPE, env=env)
        try:
            endpoint = _wait_file(tmp / "router")
            sub = subprocess.Popen(
                me + ["raw-sub", endpoint, str(count), str(tmp / "out"), str(tmp / "subready"), *opts],
                env=env,
            )
            _wait_file(tmp / "subready")
            subprocess.run(
                me + ["raw-pub", endpoint, str(size), str(count), str(rate_hz), str(int(block)), str(window)],
                check=True,
                env=env,
            )
            sub.wait(120)
            return json.loads((tmp / "out").read_text())
        finally:
            router.stdin.close()
            router.wait(10)


RUNNERS = {
    "raw zenoh": functools.partial(run_raw, env=MALLOC_TUNING),
    "raw direct": functools.partial(run_raw, env=MALLOC_TUNING, direct=True),
    "raw credit": functools.partial(run_raw, env=MALLOC_TUNING, window=64),
    "raw dir+cr": functools.partial(run_raw, env=MALLOC_TUNING, direct=True, window=64),
    "trailflow": run_runtime,
    "dora-rs": run_dora,
}


def summarise(result: dict, count: int) -> dict:
    lat = np.array(result["latency_us"][SKIP:])
    received = len(result["latency_us"])
    return {
        "drops": count - received,
        "p50_us": float(np.percentile(lat, 50)) if len(lat) else None,
        "p95_us": float(np.percentile(lat, 95)) if len(lat) else None,
        "rate_hz": received / result["span_s"] if result["span_s"] else None,
        "startup_s": result.get("startup_s"),
    }


def _median(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def measure(rounds: int, seconds: float, systems: tuple[str, ...], payloads: list[str]) -> list[dict]:
    """One row per (payload, system): medians over interleaved rounds."""
    runs: dict[tuple[str, str], list[dict]] = {}
    for _ in range(rounds):
        for label in payloads:
            size = PAYLOADS[label]
            for system in systems:
                run = RUNNERS[system]
                n = int(seconds * RATE_HZ) + SKIP
                steady = summarise(run(size, n, RATE_HZ, False), n)
                rep = {
                    "latency_p50_us": steady["p50_us"],
                    "latency_p95_us": steady["p95_us"],
                    "steady_drops": steady["drops"],
                    "startup_s": steady["startup_s"],
                }
                if label in FLAT_OUT:
                    flat = summarise(run(size, FLAT_OUT[label], 0.0, True), FLAT_OUT[label])
                    rep.update(throughput_msg_s=flat["rate_hz"], flat_out_drops=flat["drops"])
                runs.setdefault((label, system), []).append(rep)
    rows = []
    for (label, system), reps in runs.items():
        row: dict = {"payload": label, "bytes": PAYLOADS[label], "transport": system, "rate_hz": RATE_HZ}
        for k in ("latency_p50_us", "latency_p95_us", "throughput_msg_s", "startup_s"):
            row[k] = _median([r.get(k) for r in reps])
        row["steady_drops"] = max(r["steady_drops"] for r in reps)
        row["flat_out_drops"] = max((r.get("flat_out_drops", 0) for r in reps), default=0)
        row["repeats"] = reps
        rows.append(row)
    by = {(r["payload"], r["transport"]): r for r in rows}
    for r in rows:
        raw = by[(r["payload"], "raw zenoh")]
        for k, name in (("latency_p50_us", "p50"), ("latency_p95_us", "p95"), ("throughput_msg_s", "throughput")):
            if r is not raw and r[k] is not None and raw[k]:
                r[f"{name}_ratio_vs_raw"] = r[k] / raw[k]
    return rows


def _commit(checkout: Path) -> str:
    """The commit a checkout is at (and ``+changes`` if its tree differs)."""
    git = ["git", "-C", str(checkout)]
    head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
    return head + ("+changes" if dirty.stdout.strip() else "")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "dora-src":
        dora_src(int(argv[1]), int(argv[2]), float(argv[3]))
        return 0
    if argv and argv[0] == "dora-sink":
        dora_sink(argv[1])
        return 0
    if argv and argv[0] == "raw-router":
        raw_router(argv[1])
    if argv and argv[0] == "raw-sub":
        raw_sub(argv[1], int(argv[2]), argv[3], argv[4], bool(int(argv[5])), int(argv[6]))
    if argv and argv[0] == "raw-pub":
        raw_pub(argv[1], int(argv[2]), int(argv[3]), float(argv[4]), bool(int(argv[5])), int(argv[6]))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "benchmarks/results/transport.json"))
    ap.add_argument("--seconds", type=float, default=3.0, help="length of each 100 Hz latency run")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds; the table shows medians")
    systems = SYSTEMS + (("dora-rs",) if dora_cli() else ())
    ap.add_argument("--systems", help="comma-separated, of " + ", ".join(RUNNERS) + " (default: all, with --base's)")
    ap.add_argument("--payloads", default=",".join(PAYLOADS), help="comma-separated, of " + ", ".join(PAYLOADS))
    ap.add_argument("--base", type=Path, help="another checkout of trailflow, run as `trailflow@base` (before/after)")
    args = ap.parse_args(argv)
    if args.base:
        RUNNERS["trailflow@base"] = functools.partial(run_runtime, repo=args.base.resolve())
        systems += ("trailflow@base",)
    chosen = tuple(args.systems.split(",")) if args.systems else systems
    rows = measure(args.rounds, args.seconds, chosen, args.payloads.split(","))

    head = (
        f"{'payload':<16} {'transport':<10} {'p50 µs':>8} {'p95 µs':>8} {'drops':>6} {'msg/s':>9} "
        f"{'start s':>8} {'p50 ×raw':>8} {'p95 ×raw':>8} {'thr ×raw':>8}"
    )
    print(head)
    print("-" * len(head))

    def f(v: float | None, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    for r in rows:
        print(
            f"{r['payload']:<16} {r['transport']:<10} "
            f"{f(r['latency_p50_us'], '8.0f')} {f(r['latency_p95_us'], '8.0f')} "
            f"{r['steady_drops']:>6d} {f(r['throughput_msg_s'], '9.0f')} {f(r['startup_s'], '8.2f')} "
            f"{f(r.get('p50_ratio_vs_raw'), '8.2f')} {f(r.get('p95_ratio_vs_raw'), '8.2f')} "
            f"{f(r.get('throughput_ratio_vs_raw'), '8.2f')}"
        )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    result = {
        "rows": rows,
        "rounds": args.rounds,
        "seconds": args.seconds,
        "command": ["benchmarks/transport.py", *argv],
        "base": _commit(args.base) if args.base else None,  # what trailflow@base ran
        "load_avg": os.getloadavg(),
        "commit": _commit(REPO),
    }
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out} (load average {os.getloadavg()[0]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
