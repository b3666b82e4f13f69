"""Write docs/results.md and README's headline table from the committed benchmarks/results/*.json.

    .venv/bin/python scripts/make_results.py           # rewrite both
    .venv/bin/python scripts/make_results.py --check   # exit 1 if either is out of date

Numbers in the docs come from here only, so that they cannot drift from what a benchmark measured:
rerun a benchmark (it rewrites its JSON), then this script, and commit the three together.
README.md is rewritten only between marker comments (``<!-- results:begin -->`` ...); everything
else in it is left as it is. ``tests/test_results_doc.py`` fails when the files and the JSON disagree.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from operators.evaluate.report import table_text  # noqa: E402
from operators.messages import MapScore, MapScores  # noqa: E402

RESULTS = Path("benchmarks/results")
RESULTS_DOC = Path("docs/results.md")
README = Path("README.md")
SCRATCH = ("hog_",)  # caches some benchmarks keep beside their results (benchmarks/slam.py), not results
PY = ".venv/bin/python"


# ---- reading -------------------------------------------------------------------------------------


def load_results(root: Path) -> dict[str, dict]:
    """Every committed benchmark result by name (the JSON's stem), scratch caches left out."""
    out = {}
    for path in sorted((root / RESULTS).glob("*.json")):
        if not path.name.startswith(SCRATCH):
            out[path.stem] = json.loads(path.read_text(encoding="utf-8"))
    return out


def fmt(v: float | int | None, digits: int = 1) -> str:
    """A number as a table shows it; missing or NaN as a dash."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}f}"


def table(head: list[str], rows: list[list[str]]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def machine_line(m: dict | None, load: float | None = None) -> str:
    """What the JSON says about the machine; the numbers below depend on it and on its load."""
    parts = []
    m = m or {}
    if m.get("cpu"):
        parts.append(f"CPU {m['cpu']}")
    cpus = m.get("cpus") or m.get("cpu_count")
    if cpus:
        parts.append(f"{cpus} cores")
    load = load if load is not None else m.get("load_avg_1min", m.get("load_avg_1m"))
    if load is not None:
        parts.append(f"load average {load:.1f} (1 min)")
    if m.get("python"):
        parts.append(f"Python {m['python']}")
    if not parts:
        return "Machine: not recorded in the JSON."
    return "Machine: " + ", ".join(parts) + "."


def map_scores(data: dict) -> MapScores:
    """The evaluator's scores.json back as its message, so it prints exactly as the evaluator does."""
    fields = {k: v for k, v in data.items() if k != "maps"}
    scores = [MapScore(**{k: (math.nan if v is None else v) for k, v in s.items()}) for s in data["maps"]]
    return MapScores(scores=scores, **fields)


# ---- one section per benchmark ---------------------------------------------------------------------


def pipeline_section(d: dict) -> str:
    """The default graph end to end: map quality, latency, what each operator kept up with."""
    cmd = f"{PY} benchmarks/pipeline.py --scene {d['scene']} --duration {d['duration_s']:g}"
    out = [
        "## The default graph end to end (`benchmarks/pipeline.py`)",
        "",
        f"`{cmd}`: `dataflow.yaml` (what `make demo` runs) through the real launcher, one process per "
        f"operator, on the {d['scene']} scene, {d['duration_s']:g} s of 30 fps sim camera; exit "
        f"{d['exit_code']}, {d['wall_s']:g} s wall. {machine_line(d.get('machine'))}",
        "",
    ]
    mq = d.get("map_quality")
    if mq:
        out += [
            "Map quality of the fused map and of each module's own map (docs/map_quality.md; lower is "
            "better; `collisions`: users whose path would hit something):",
            "",
            table(
                ["map", "index [m]", "failures", "collisions", "users", "length ratio", "error reached [m]"],
                [
                    [
                        s["source"],
                        fmt(s["index"], 3),
                        fmt(s["failures"]),
                        fmt(s["collisions"]),
                        fmt(s["users"]),
                        fmt(s["length_ratio"], 3),
                        fmt(s["error_reached"], 3),
                    ]
                    for s in mq["maps"]
                ],
            ),
            "",
            f"Every user failing scores {fmt(mq['baseline'], 3)}.",
            "",
        ]
    c = d["capture_to_map_ms"]
    out += [
        f"Capture-to-map latency (a fused map's arrival minus its source frame's capture stamp) over "
        f"{c['maps']} fused maps: p50 {fmt(c['p50'], 0)} ms, p95 {fmt(c['p95'], 0)} ms.",
        "",
        "Per operator input (messages, drops by the input's queue policy, median rate, worst p95 queue "
        "latency, median CPU of the operator's process):",
        "",
        table(
            ["operator", "input", "messages", "drops", "rate [Hz]", "queue p95 [ms]", "CPU [%]"],
            [
                [
                    r["operator"],
                    r["input"],
                    fmt(r["messages"]),
                    fmt(r["drops"]),
                    fmt(r["rate_hz_median"]),
                    fmt(r["queue_latency_p95_ms_max"], 0),
                    fmt(r["cpu_percent_median"], 0),
                ]
                for r in d["inputs"]
            ],
        ),
    ]
    return "\n".join(out)


def transport_section(d: dict) -> str:
    """Runtime against raw zenoh-python, same topology, same run."""
    rows = d["rows"]
    systems = ", ".join(dict.fromkeys(r["transport"] for r in rows))
    out = [
        "## Transport: the runtime against raw Zenoh (`benchmarks/transport.py`)",
        "",
        f"`{PY} {shlex.join(d['command'])}` ({systems}"
        + (f"; trailflow@base is commit {d['base']}, trailflow {d['commit']}" if d.get("base") else "")
        + "): one "
        "source to one sink, one-way latency at 100 Hz (first 20 messages left out), messages per second "
        "flat out with lossless delivery at 64 B and 1 MiB, and start-up (launch to first message "
        "delivered); raw zenoh-python runs with the glibc malloc settings trailflow gives its hosts, "
        f"through the same router topology; medians of {d['rounds']} interleaved rounds. "
        f"{machine_line(None, d.get('load_avg', [None])[0])}",
        "",
        table(
            [
                "payload",
                "system",
                "p50 [µs]",
                "p95 [µs]",
                "msg/s flat out",
                "dropped flat out",
                "start-up [s]",
                "p50 × raw",
                "p95 × raw",
                "msg/s × raw",
            ],
            [
                [
                    r["payload"],
                    r["transport"],
                    fmt(r["latency_p50_us"], 0),
                    fmt(r["latency_p95_us"], 0),
                    fmt(r["throughput_msg_s"], 0),
                    str(r["flat_out_drops"]) if r["throughput_msg_s"] is not None else "-",
                    fmt(r["startup_s"], 2),
                    fmt(r.get("p50_ratio_vs_raw"), 2),
                    fmt(r.get("p95_ratio_vs_raw"), 2),
                    fmt(r.get("throughput_ratio_vs_raw"), 2),
                ]
                for r in rows
            ],
        ),
    ]
    return "\n".join(out)


def reprojection_section(d: dict) -> str:
    """What a pose-graph update costs the fusion, against re-running perception."""
    full = next(r for r in d["rows"] if r["run_s"] == max(r["run_s"] for r in d["rows"][:4]))
    out = [
        "## Re-projection after a pose-graph update (`benchmarks/reprojection.py`)",
        "",
        f"`{PY} benchmarks/reprojection.py --scene {d['scene']} --duration {full['run_s']:g}`: a fusion fed "
        "growing shares of one recorded run of the mapping chain (and the run repeated), then sent a "
        "pose-graph update that moves every keyframe and point; the time to re-rasterise all evidence "
        f"and build every map. {machine_line({'cpus': d.get('cpus')}, d.get('load_avg_1min'))}",
        "",
        table(
            ["run [s]", "observations", "median [ms]", "max [ms]"],
            [[fmt(r["run_s"], 0), fmt(r["observations"]), fmt(r["median_ms"]), fmt(r["max_ms"])] for r in d["rows"]],
        ),
        "",
        f"Linear fit: {fmt(d['fit_ms_per_1000_obs'], 2)} ms per 1,000 observations + "
        f"{fmt(d['fit_intercept_ms'])} ms (R² {fmt(d['fit_r2'], 3)}). Re-running the cheapest perception "
        f"(OracleSlam, the oracle detector, the tracker, the three mappers, in-process) over the same "
        f"{full['run_s']:g} s took {fmt(d['pipeline_rerun_s'])} s.",
    ]
    return "\n".join(out)


def detect_track_section(d: dict) -> str:
    """Detection backends and the tracker on the real clip (and the sim, when it was run)."""
    cmd = f"{PY} benchmarks/detect_track.py" + ("" if "synthetic" in d else " --no-sim")
    m = d.get("machine", {})
    out = [
        "## Detection and tracking (`benchmarks/detect_track.py`)",
        "",
        f"`{cmd}`: each detection backend at 640×480 and the tracker on TUD-Stadtmitte (MOT15 ground "
        "truth, no camera pose); `rec`/`prec`: detector recall and precision at IoU 0.5 over all outputs, "
        "`.5`: scores >= 0.5 only; MOTA, IDF1, HOTA and ID switches score the tracker's results file. "
        "Milliseconds move with the load, CPU milliseconds (process time) less; `× YOLOX` (detection time "
        "over YOLOX-Nano's plain inference in the same run) less so. "
        + machine_line({"cpus": m.get("cpu_count"), "python": m.get("python")}, m.get("load_avg_1m")),
        "",
        _detect_table(d.get("tud_stadtmitte", []), ratio=True),
    ]
    if "synthetic" in d:
        out += ["", "Synthetic scenes (4 people, true camera poses fed to the tracker as SLAM would):", ""]
        out.append(_detect_table(d["synthetic"], scene=True))
    return "\n".join(out)


def track_speed_section(d: dict) -> str:
    """`trailflow track` end to end against a base commit measured in the same run."""
    lo, hi = d["load_avg_1m"]
    out = [
        "## `trailflow track` end to end (`benchmarks/track_speed.py`)",
        "",
        f"`{PY} benchmarks/track_speed.py --rounds {d['rounds']}`: the command on TUD-Stadtmitte (179 frames "
        f"640×480, YOLOX-Nano) for this commit ({d['head'][:10]}) and the base {d['base'][:10]}, one after the "
        "other in each round; medians over the rounds. Frames per CPU second (the detect-and-track loop's "
        "process time) move least with the load; wall frames/s only mean something on an idle machine. "
        f"Machine: load average {lo:.1f} → {hi:.1f} (1 min).",
        "",
        table(
            ["config", "code", "frames / CPU s", "CPU ms / frame", "× base", "wall frames/s", "MOTA", "IDF1"],
            [
                [
                    r["config"],
                    r["code"],
                    fmt(r["cpu_fps"]),
                    fmt(r["cpu_ms_per_frame"]),
                    fmt(r["cpu_fps_x_base"], 2),
                    fmt(r["wall_fps"]),
                    fmt(r["mota"], 3),
                    fmt(r["idf1"], 3),
                ]
                for r in d["rows"]
            ],
        ),
    ]
    return "\n".join(out)


def _detect_table(rows: list[dict], scene: bool = False, ratio: bool = False) -> str:
    cpu = any("detect_cpu_ms" in r for r in rows)
    head = ["backend", *(["scene"] if scene else []), "det [ms]", *(["det CPU [ms]"] if cpu else [])]
    head += [*(["× YOLOX"] if ratio else []), "trk [ms]"]
    head += ["rec", "prec", "rec .5", "prec .5", "MOTA", "IDF1", "HOTA", "IDSW"]
    body = [
        [
            str(r["backend"]),
            *([str(r["scene"])] if scene else []),
            fmt(r.get("detect_ms")),
            *([fmt(r.get("detect_cpu_ms"))] if cpu else []),
            *([fmt(r.get("ratio_to_yolox"), 2)] if ratio else []),
            fmt(r.get("track_ms")),
            fmt(r.get("det_recall"), 3),
            fmt(r.get("det_precision"), 3),
            fmt(r.get("det_recall_05"), 3),
            fmt(r.get("det_precision_05"), 3),
            fmt(r.get("mota"), 3),
            fmt(r.get("idf1"), 3),
            fmt(r.get("hota"), 3),
            fmt(r.get("id_switches")),
        ]
        for r in rows
    ]
    return table(head, body)


def tracking_section(d: dict) -> str:
    """trailflow against the `trackers` package's ByteTrack and OC-SORT on the same detections."""
    body = [
        [
            str(r["clip"]),
            str(r["tracker"]),
            fmt(r["mota"], 3),
            fmt(r["idf1"], 3),
            fmt(r["id_switches"]),
            fmt(r["fp"]),
            fmt(r["fn"]),
            fmt(r["track_ms"]),
            f"{r['mota_margin']:+.3f} / {r['idf1_margin']:+.3f}" if "mota_margin" in r else "",
        ]
        for r in d["rows"]
    ]
    return "\n".join(
        [
            "## Trackers on the same detections (`benchmarks/tracking.py`)",
            "",
            f"`{PY} benchmarks/tracking.py --sim-seconds {d['sim_seconds']:g}`: every tracker gets the same "
            "YOLOX-Nano detections (score >= 0.1, cached); trailflow as `trailflow track --model yolox-nano` "
            "runs (its defaults, no camera pose; `+ pose`: the sim's true poses, as the graph's SLAM gives them; "
            "`no gap fill`: `interpolate: false`), the peers with their package's defaults. py-motmetrics MOTA "
            "and IDF1 at IoU 0.5; on the sim, people less than a tenth inside the picture are ignored. "
            "`vs best peer`: trailflow's MOTA / IDF1 minus the better peer's. "
            + machine_line({}, d.get("load_avg_1m")),
            "",
            table(["clip", "tracker", "MOTA", "IDF1", "IDSW", "FP", "FN", "ms/frame", "vs best peer"], body),
        ]
    )


def monitor_section(d: dict) -> str:
    """What watching costs the laptop."""
    m, n = d["monitor"], d["naive_client"]
    out = [
        "## Monitor cost (`benchmarks/monitor.py`)",
        "",
        f"`{PY} benchmarks/monitor.py --seconds {d['seconds']:.0f}`: a SimCamera publishing 640×480 frames "
        "at 30 Hz; `trailflow monitor` with one page open in headless Chromium, beside a naive client "
        "that decodes and JPEG-encodes every frame, the same seconds. "
        + machine_line(None, d.get("load_average_1min")),
        "",
        table(
            ["client", "CPU [%]", "frames arrived/s", "frames decoded/s", "to the page [KiB/s]", "off Zenoh [KiB/s]"],
            [
                [
                    "trailflow monitor",
                    fmt(m["cpu_percent"]),
                    fmt(m["frames_arrived_per_s"]),
                    fmt(m["frames_decoded_per_s"]),
                    fmt(m["page_kib_per_s"], 0),
                    "-",
                ],
                [
                    "naive client",
                    fmt(n["cpu_percent"]),
                    "-",
                    fmt(n["frames_decoded_per_s"]),
                    "-",
                    fmt(n["zenoh_kib_per_s"], 0),
                ],
            ],
        ),
    ]
    return "\n".join(out)


def map_quality_section(d: dict) -> str:
    """How long the journey-based index takes as maps grow, against scipy's Dijkstra."""
    m = d["machine"]
    rows = d["sizes"]
    r = d["rasterise"]
    load = m.get("load_before", [None])[0]
    out = [
        "## Speed of the map-quality index (`benchmarks/map_quality.py`)",
        "",
        f"`{PY} benchmarks/map_quality.py --users {rows[0]['users']}`: a predicted map scored against a truth "
        "of growing size (the 6 m × 3 m scene up to a 100 m × 100 m building at 10 cm), radius 0.5 m, "
        f"pinned to one core; the per-search columns time the first users' queries with the compiled A* and "
        "with scipy's Dijkstra on the same graph. "
        + machine_line({"cpu": m.get("cpu"), "cpus": m.get("cores_visible")}, load),
        "",
        table(
            [
                "map [m]",
                "cells",
                "oracle side [s]",
                "user side [s]",
                "total [s]",
                "limit [s]",
                "A* [ms]",
                "Dijkstra [ms]",
            ],
            [
                [
                    x["size_m"].replace("x", " × "),
                    fmt(x["cells"]),
                    fmt(x["oracle_s"], 3),
                    fmt(x["user_s"], 3),
                    fmt(x["total_s"], 3),
                    "-" if x["limit_s"] is None else f"{x['limit_s']:g}",
                    fmt(x["astar_ms"], 2),
                    fmt(x["dijkstra_ms"]),
                ]
                for x in rows
            ],
        ),
        "",
        f"Time grows about as cells^{d['growth_exponent']:.2f} from 10 m × 10 m up. Re-rasterising a 60 s run's "
        f"evidence ({r['discs']} discs, {r['segments']} segments, {r['points']} points) into an EvidenceGrid: "
        f"{fmt(r['median_ms'])} ms (the fusion's budget: {r['budget_ms']:g} ms).",
    ]
    return "\n".join(out)


def render_section(d: dict) -> str:
    """Frames per second of the synthetic scenes' renderer, with a same-run baseline."""
    out = [
        "## Rendering the synthetic scenes (`benchmarks/render.py`)",
        "",
        f"`{PY} benchmarks/render.py --scenes {' '.join(x['scene'] for x in d['results'])}`: frames sampled over "
        "each 60 s run at 640×480, OpenCV single-threaded; stage columns are CPU ms per frame; `× warp` is a "
        "frame's CPU time in full-frame `cv2.warpPerspective` calls measured in the same run; `cache` is "
        "frames/s read back from a render folder (what `SimCamera` pays per frame with `cache: true`). "
        + machine_line({"cpus": d.get("cores")}, d.get("load_before", [None])[0]),
        "",
        table(
            [
                "scene",
                "frames/s (wall)",
                "frames/s (CPU)",
                "static [ms]",
                "people [ms]",
                "effects [ms]",
                "× warp",
                "cache [frames/s]",
            ],
            [
                [
                    x["scene"],
                    fmt(x["fps_wall"]),
                    fmt(x["fps_cpu"]),
                    fmt(x["stages_cpu_ms"]["static"]),
                    fmt(x["stages_cpu_ms"]["people"]),
                    fmt(x["stages_cpu_ms"]["effects"]),
                    fmt(x["cpu_ms_mean"] / d["baseline_warp_ms"]),
                    fmt(x["cache_fps"], 0),
                ]
                for x in d["results"]
            ],
        ),
    ]
    return "\n".join(out)


# in the order docs/results.md shows them: the whole graph first, then its parts
def fuzz_section(d: dict) -> str:
    """Malformed and foreign messages on every input key of the default graph."""
    consumers: dict[str, list[dict]] = {}
    for r in d["rows"]:
        consumers.setdefault(r["key"], []).append(r)
    rows = [
        [
            f"`{key}`",
            ", ".join(r["consumer"] for r in rs),
            str(rs[0]["sent"]),
            " / ".join(str(r["foreign"]) for r in rs),
            " / ".join(str(r["decode_errors"]) for r in rs),
        ]
        for key, rs in consumers.items()
    ]
    verdict = "none" if not d["problems"] else "; ".join(d["problems"])
    return "\n".join(
        [
            "## Fuzzing the default graph (`benchmarks/fuzz.py`)",
            "",
            f"`{PY} benchmarks/fuzz.py --count {d['count_per_key']} --duration {d['duration_s']:.0f}`: "
            f"{d['messages']} messages in {d['fuzz_s']:.1f} s, half from a session that does not speak for the "
            "key's operator, half malformed from one that does. Maps "
            + ("byte-for-byte the clean run's" if d["maps_identical"] else "**not** the clean run's")
            + f" ({', '.join(d['map_files'])}); problems: {verdict}.",
            "",
            table(["key", "consumers", "sent", "foreign", "malformed"], rows),
        ]
    )


def soak_section(d: dict) -> str:
    """Memory of each operator over a long looped run."""
    verdict = "none" if not d["problems"] else "; ".join(d["problems"])
    return "\n".join(
        [
            "## Soak (`benchmarks/soak.py`)",
            "",
            f"`{PY} benchmarks/soak.py --minutes {d['minutes']:.0f} --warmup {d['warmup_min']:.0f}`: the default "
            f"graph on the sim clip played over and over; growth is the median RSS of the last minute over the "
            f"first minute after warm-up (limit {100 * d['limit']:.0f} %). Problems: {verdict}.",
            "",
            table(
                ["operator", "RSS after warm-up [MB]", "RSS at the end [MB]", "growth [%]"],
                [
                    [r["operator"], fmt(r["rss_after_warmup_mb"]), fmt(r["rss_end_mb"]), fmt(100 * r["growth"])]
                    for r in d["rows"]
                ],
            ),
        ]
    )


def slam_loops_section(d: dict) -> str:
    """MonoSlam's map over a clip played lap after lap, with and without keyframe culling."""
    rows = []
    laps = max(len(v["laps"]) for v in d["variants"].values())
    for name, v in d["variants"].items():
        for r in v["laps"]:
            rows.append(
                [name, str(r["lap"]), str(r["keyframes"]), str(r["culled"]), str(r["points_made"]),
                 str(r["points_alive"]), str(r["point_rows"]), fmt(r["rss_mb"])]
            )  # fmt: skip
        rows.append([name, "ATE [m]", fmt(v["ate_se3_m"]), "", "", "", "", ""])
    return "\n".join(
        [
            "## SLAM over laps (`benchmarks/slam_loops.py`)",
            "",
            f"`{PY} benchmarks/slam_loops.py --scene {d['scene']} --seed {d['seed']} --laps {laps}`: "
            "MonoSlam (inline, truth masks, odometry) over the sim clip played again and again, as the soak "
            "plays it; after each lap the keyframes, those culled, points made and alive, point rows held "
            "and the process's RSS; the ATE of the whole trajectory at the end.",
            "",
            table(["variant", "lap", "keyframes", "culled", "points made", "alive", "rows", "RSS [MB]"], rows),
        ]
    )


def table1_rows(d: dict) -> tuple[list[str], list[list[str]]]:
    """Table I's cells under the conservative map user: mean index over seeds (mean failures and
    collisions of 100 users), the lowest of each column in bold."""
    cells = d["policies"]["untraversable"]["cells"]
    scenes = d["scenes"]
    combos = [n for n in cells if n != "_baseline"]
    rows = []
    for name in [*combos, "_baseline"]:
        row = [name if name != "_baseline" else "(every user failing)"]
        for sc in scenes:
            c = cells[name][sc]
            text = f"{c['mean']:.3f}"
            if name != "_baseline":
                if c["mean"] == min(cells[n][sc]["mean"] for n in combos):
                    text = f"**{text}**"
                fails, hits = sum(c["failures"]) / c["n"], sum(c["collisions"]) / c["n"]
                text += f" ({fails:.0f} f, {hits:.0f} c)"
            row.append(text)
        rows.append(row)
    return ["modules", *scenes], rows


def table1_command(d: dict) -> str:
    graph = d.get("graph", "dataflow.yaml")
    parts = [f"{PY} benchmarks/table1.py"]
    if graph != "dataflow.yaml":
        parts.append(f"--graph {graph}")
    parts += [f"--scenes {' '.join(d['scenes'])}", f"--seeds {','.join(map(str, d['seeds']))}"]
    parts += [f"--set {x}" for x in d.get("sets", [])]
    return " ".join(parts)


def table1_section(d: dict, title: str = "Table I on the default graph", name: str = "table1") -> str:
    head, rows = table1_rows(d)
    best = d["policies"]["untraversable"]["full_fusion_strictly_best"]
    return "\n".join(
        [
            f"## {title} (`benchmarks/table1.py`)",
            "",
            f"`{table1_command(d)}` (result `{name}`): one perception run per scene and seed, fused for every module "
            "combination and scored by the graph's MapQuality sink (conservative map users: unknown "
            "floor is an obstacle). Index in metres, mean over seeds "
            f"{', '.join(map(str, d['seeds']))}; lower is better; f: failures, c: collisions, of 100 "
            "users; bold: the lowest of its column.",
            "",
            table(head, rows),
            "",
            "Full fusion strictly lowest: " + ", ".join(f"{s} {'yes' if v else 'no'}" for s, v in best.items()) + ".",
            "",
            machine_line(None, d.get("load_avg_1min")),
        ]
    )


SECTIONS: dict[str, Callable[[dict], str]] = {
    "table1": table1_section,
    "table1_oracle": lambda d: table1_section(
        d, "Table I on the upper reference, dataflow-oracle.yaml", "table1_oracle"
    ),
    "pipeline": pipeline_section,
    "transport": transport_section,
    "reprojection": reprojection_section,
    "map_quality": map_quality_section,
    "detect_track": detect_track_section,
    "tracking": tracking_section,
    "track_speed": track_speed_section,
    "render": render_section,
    "monitor": monitor_section,
    "fuzz": fuzz_section,
    "soak": soak_section,
    "slam_loops": slam_loops_section,
}


def unrendered_section(name: str, d: dict) -> str:
    """A committed result this script has no table for yet: say so rather than drop it."""
    keys = ", ".join(f"`{k}`" for k in list(d)[:12])
    return (
        f"## `{name}`\n\n`benchmarks/results/{name}.json` has no table in scripts/make_results.py yet (keys: {keys})."
    )


# ---- the two outputs ---------------------------------------------------------------------------


def results_doc(results: dict[str, dict]) -> str:
    """docs/results.md: every committed result, each table naming the command that produced it."""
    parts = [
        "# Results",
        "",
        "<!-- generated by scripts/make_results.py from benchmarks/results/*.json; do not edit by hand -->",
        "",
        "Every number here comes from a JSON file a benchmark wrote and that is committed under "
        "`benchmarks/results/`. To refresh one: run the command above its table (each benchmark prints "
        "its table and rewrites its JSON), then `.venv/bin/python scripts/make_results.py`, and commit "
        "the JSON with the two files it rewrites (this one and README's headline table). "
        "`tests/test_results_doc.py` fails when they disagree. The machine is shared and small, so "
        "times and rates are for comparing within one table, not across machines.",
        "",
        "Benchmarks with no committed JSON (their numbers are not claimed here): "
        + ", ".join(f"`{n}`" for n in sorted(_all_benchmarks() - set(results)))
        + ".",
    ]
    order = list(SECTIONS)
    for name in sorted(results, key=lambda n: (order.index(n) if n in order else len(order), n)):
        d = results[name]
        parts += ["", SECTIONS[name](d) if name in SECTIONS else unrendered_section(name, d)]
    return "\n".join(parts) + "\n"


def _all_benchmarks() -> set[str]:
    return {p.stem for p in (ROOT / "benchmarks").glob("*.py") if p.stem != "run_all" and not p.stem.startswith("_")}


def headline(results: dict[str, dict]) -> str:
    """README's one small table: the figures a newcomer asks about first, each naming its source."""
    rows = []
    p = results.get("pipeline")
    if p and p.get("map_quality"):
        maps = {s["source"]: s for s in p["map_quality"]["maps"]}
        fused = maps.get("fused")
        if fused:
            rows.append(
                [
                    f"map-quality index of the fused map, scene {p['scene']} (lower is better)",
                    f"{fmt(fused['index'], 3)} m, {fused['failures']} of {fused['users']} users failing",
                    "pipeline",
                ]
            )
        modules = [s for k, s in maps.items() if k != "fused"]
        if modules:
            best = min(modules, key=lambda s: s["index"])
            rows.append(
                [
                    "best single module's map, same run",
                    f"{best['source']}: {fmt(best['index'], 3)} m, {best['failures']} failing",
                    "pipeline",
                ]
            )
        rows.append(
            [
                "every user failing (what a map that knows nothing scores)",
                f"{fmt(p['map_quality']['baseline'], 3)} m",
                "pipeline",
            ]
        )
    if p:
        c = p["capture_to_map_ms"]
        rows.append(["capture-to-map latency, p50 / p95", f"{fmt(c['p50'], 0)} / {fmt(c['p95'], 0)} ms", "pipeline"])
    t = results.get("transport")
    if t:
        by = {(r["payload"], r["transport"]): r for r in t["rows"]}
        for payload in dict.fromkeys(r["payload"] for r in t["rows"]):
            # the fair baseline: raw zenoh-python with the malloc settings trailflow's hosts get
            ours, raw = by.get((payload, "trailflow")), by.get((payload, "raw zenoh"))
            if ours and raw:
                rows.append(
                    [
                        f"one-way latency p50, {payload}: trailflow / raw Zenoh (same malloc settings)",
                        f"{fmt(ours['latency_p50_us'], 0)} / {fmt(raw['latency_p50_us'], 0)} µs",
                        "transport",
                    ]
                )
    r = results.get("reprojection")
    if r:
        full = next(x for x in r["rows"] if x["run_s"] == max(x["run_s"] for x in r["rows"][:4]))
        rows.append(
            [
                f"re-projection after a loop closure ({full['run_s']:g} s run) / re-running perception",
                f"{fmt(full['median_ms'])} ms / {fmt(r['pipeline_rerun_s'])} s",
                "reprojection",
            ]
        )
    tr = results.get("tracking")
    tud = [r for r in (tr or {}).get("rows", []) if r["clip"] == "TUD-Stadtmitte"]
    ours = next((r for r in tud if r["tracker"] == "trailflow"), None)
    if ours and "mota_margin" in ours:
        rows.append(
            [
                "tracking on TUD-Stadtmitte, YOLOX-Nano detections: MOTA / IDF1 (best of ByteTrack, OC-SORT)",
                f"{fmt(ours['mota'], 3)} / {fmt(ours['idf1'], 3)} "
                f"({fmt(ours['mota'] - ours['mota_margin'], 3)} / {fmt(ours['idf1'] - ours['idf1_margin'], 3)})",
                "tracking",
            ]
        )
    if not rows:
        return "No benchmark results are committed yet."
    body = [[a, b, f"[{c}](docs/results.md)"] for a, b, c in rows]
    return table(["measure", "value", "from"], body)


def demo_block(results: dict[str, dict]) -> str | None:
    """The evaluator's lines as `make demo` prints them, from the pipeline benchmark's run of the same graph."""
    p = results.get("pipeline")
    if not p or not p.get("map_quality"):
        return None
    lines = [
        "[  fusion] TraversabilityFusion: wrote fused map to out/demo/maps/fused.yaml (+ .pgm, .png)",
        "[  fusion] TraversabilityFusion: wrote sfm map to out/demo/maps/sfm.yaml (+ .pgm, .png)",
        "[  fusion] TraversabilityFusion: wrote pfh map to out/demo/maps/pfh.yaml (+ .pgm, .png)",
        "[  fusion] TraversabilityFusion: wrote ho3 map to out/demo/maps/ho3.yaml (+ .pgm, .png)",
    ]
    lines += [f"[evaluate] {line}" for line in table_text(map_scores(p["map_quality"])).splitlines()]
    lines.append("[evaluate] scores, maps and their PNGs (with map users' journeys) written to out/demo/scores/")
    return "```\n" + "\n".join(lines) + "\n```"


def replace_between(text: str, name: str, body: str) -> str:
    """Replace what lies between ``<!-- NAME:begin -->`` and ``<!-- NAME:end -->`` (markers kept)."""
    pattern = re.compile(rf"(<!-- {name}:begin -->\n).*?(<!-- {name}:end -->)", re.S)
    if not pattern.search(text):
        raise ValueError(f"README.md has no <!-- {name}:begin --> ... <!-- {name}:end --> markers")
    return pattern.sub(lambda m: m.group(1) + body + "\n" + m.group(2), text, count=1)


def render(root: Path = ROOT) -> dict[Path, str]:
    """What docs/results.md and README.md should contain, by path relative to ``root``."""
    results = load_results(root)
    readme = replace_between((root / README).read_text(encoding="utf-8"), "results", headline(results))
    demo = demo_block(results)
    if demo is not None:
        readme = replace_between(readme, "demo", demo)
    if "table1" in results:
        head, rows = table1_rows(results["table1"])
        readme = replace_between(readme, "table1", f"`{table1_command(results['table1'])}`\n\n" + table(head, rows))
    return {RESULTS_DOC: results_doc(results), README: readme}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 if a file is out of date")
    args = ap.parse_args(argv)
    stale = []
    for rel, text in render(ROOT).items():
        path = ROOT / rel
        if path.exists() and path.read_text(encoding="utf-8") == text:
            continue
        stale.append(str(rel))
        if not args.check:
            path.write_text(text, encoding="utf-8")
    if args.check and stale:
        print(f"out of date: {', '.join(stale)}; run {PY} scripts/make_results.py")
        return 1
    print(("rewrote " + ", ".join(stale)) if stale else "up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
