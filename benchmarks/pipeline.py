"""End-to-end: does the default graph keep up with the 30 fps sim camera, and how old is the map?

Runs ``dataflow.yaml`` (real launcher, one process per operator, real Zenoh) on the I scene,
joins its router as a client, and records every operator's Stats (input rates, drops, queue
latencies) and the capture-to-map latency of each fused map (arrival time minus the capture
stamp its header carries). Prints a table and writes JSON.

    .venv/bin/python benchmarks/pipeline.py [--duration 60] [--out benchmarks/results/pipeline.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from operators.messages import GridMap  # noqa: E402
from runtime import codec, keys  # noqa: E402
from runtime.messages import Stats  # noqa: E402
from tests.runtime.running import RunningGraph, unique_namespace  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="length of the sim run, seconds")
    ap.add_argument("--scene", default="I")
    ap.add_argument("--set", action="append", default=[], help="extra overrides OP.params.KEY=VALUE")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "pipeline.json"))
    args = ap.parse_args(argv)

    ns = unique_namespace("bench")
    out_dir = REPO / "out" / "bench-pipeline"
    sets = [
        f"camera.params.duration_s={args.duration}",
        f"camera.params.scene={args.scene}",
        f"fusion.params.out_dir={out_dir / 'maps'}",
        f"evaluate.params.out_dir={out_dir / 'scores'}",
        *args.set,
    ]
    stats: dict[str, list[Stats]] = {}
    latencies: list[float] = []
    lock = threading.Lock()
    wall0 = time.time()
    with RunningGraph(["run", str(REPO / "dataflow.yaml"), *sum((["--set", s] for s in sets), [])], ns) as g:

        def on_stats(sample) -> None:
            s = codec.decode(sample.payload.to_bytes(), Stats)
            with lock:
                stats.setdefault(s.operator, []).append(s)

        def on_map(sample) -> None:
            now = time.time_ns()
            m = codec.decode(sample.payload.to_bytes())
            if not isinstance(m, GridMap):  # the end-of-stream marker
                return
            with lock:
                latencies.append((now - m.header.stamp_ns) / 1e6)

        subs = [
            g.session.declare_subscriber(keys.stats(ns, "*"), on_stats),
            g.session.declare_subscriber(f"trailflow/{ns}/fusion/map", on_map),
        ]
        code = g.wait(timeout=args.duration * 4 + 600)
        for s in subs:
            s.undeclare()
        output = g.output()
    wall = time.time() - wall0

    rows = []
    for op, series in sorted(stats.items()):
        last = series[-1]
        running = [s for s in series if s.uptime_s > 2]
        for port, ps in last.inputs.items():
            rates = [s.inputs[port].rate_hz for s in running if port in s.inputs and s.inputs[port].rate_hz > 0]
            p95 = [
                s.inputs[port].latency_p95_ms
                for s in running
                if port in s.inputs and s.inputs[port].latency_p95_ms is not None
            ]
            rows.append(
                {
                    "operator": op,
                    "input": port,
                    "messages": ps.messages,
                    "drops": ps.drops,
                    "rate_hz_median": float(np.median(rates)) if rates else 0.0,
                    "queue_latency_p95_ms_max": float(max(p95)) if p95 else None,
                    "cpu_percent_median": float(np.median([s.cpu_percent for s in running])) if running else 0.0,
                }
            )
    # CPU seconds per operator: each Stats' cpu_percent covers the time since the one before
    cpu_s = {
        op: sum(
            b.cpu_percent / 100 * (b.uptime_s - a.uptime_s)
            for a, b in zip(series, series[1:])
            if b.restarts == a.restarts
        )
        for op, series in stats.items()
    }
    frames = next((r for r in rows if (r["operator"], r["input"]) == ("detect", "frames")), None)
    handled = frames["messages"] - frames["drops"] if frames else 0
    detector = {
        "frames": frames["messages"] if frames else 0,
        "handled": handled,
        "handled_of_30": 30 * handled / frames["messages"] if frames and frames["messages"] else 0.0,
        "cpu_ms_per_frame": 1000 * cpu_s.get("detect", 0.0) / handled if handled else None,
    }
    lat = np.array(latencies)
    result = {
        "scene": args.scene,
        "duration_s": args.duration,
        "exit_code": code,
        "wall_s": round(wall, 1),
        "capture_to_map_ms": {
            "maps": int(len(lat)),
            "p50": float(np.percentile(lat, 50)) if len(lat) else None,
            "p95": float(np.percentile(lat, 95)) if len(lat) else None,
        },
        "inputs": rows,
        "cpu_s": cpu_s,
        "detector": detector,
        "scores": [line for line in output.splitlines() if "[evaluate]" in line][-6:],
        # the evaluator's own scores.json: what docs/results.md and README's table are made from
        "map_quality": read_scores(out_dir / "scores" / "scores.json"),
        "machine": machine(),
    }
    print(f"default graph on {args.scene}, {args.duration:.0f} s of 30 fps sim (exit {code}, wall {wall:.0f} s)")
    print(f"{'operator':10} {'input':11} {'msgs':>6} {'drops':>6} {'rate Hz':>8} {'q p95 ms':>9} {'cpu %':>6}")
    for r in rows:
        q = "-" if r["queue_latency_p95_ms_max"] is None else f"{r['queue_latency_p95_ms_max']:.0f}"
        print(
            f"{r['operator']:10} {r['input']:11} {r['messages']:6d} {r['drops']:6d} {r['rate_hz_median']:8.1f} "
            f"{q:>9} {r['cpu_percent_median']:6.0f}"
        )
    print("CPU s: " + ", ".join(f"{op} {v:.1f}" for op, v in sorted(cpu_s.items(), key=lambda kv: -kv[1])))
    if detector["handled"]:
        print(
            f"detector: {detector['handled']} of {detector['frames']} frames ({detector['handled_of_30']:.1f} of 30), "
            f"{detector['cpu_ms_per_frame']:.1f} CPU ms a frame"
        )
    c = result["capture_to_map_ms"]
    if c["maps"]:
        print(f"capture-to-map latency over {c['maps']} fused maps: p50 {c['p50']:.0f} ms, p95 {c['p95']:.0f} ms")
    print("\n".join(result["scores"]))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0 if code == 0 else 1


def read_scores(path: Path) -> dict | None:
    """The run's map-quality table as the evaluator wrote it (None if the run wrote none)."""
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else None


def machine() -> dict:
    """What the numbers were measured on: latency and rates depend on the CPU and its load."""
    info = Path("/proc/cpuinfo").read_text(encoding="utf-8") if Path("/proc/cpuinfo").exists() else ""
    model = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), "")
    return {
        "cpu": model or platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
    }


if __name__ == "__main__":
    raise SystemExit(main())
