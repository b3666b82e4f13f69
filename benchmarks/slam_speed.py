"""MonoSlam's CPU per frame, front end and back end apart, against another commit in the same run.

Each run is a batch run (back end inline, deterministic, truth masks) over the first ``--frames``
frames of a sim clip, held in memory before the clock starts (numba's kernels compiled before it
too), in a process of its own. The front
end is the tracking path (features, tracking, the keyframe decision); the back end is the keyframe
mapping it calls inline (insertion, triangulation, fusion, local BA, culling, place recognition,
floor re-fits), measured by thread CPU around ``Backend._handle`` (wrapped here, so an older
commit is measured the same way). Thread CPU misses OpenCV's worker threads (ORB, the
vocabulary's batch distances), which a commit that leaves OpenCV multi-threaded uses: the process
CPU counts them, and is the column to compare. Frames/s
is frames over wall time, which the machine's load sways; CPU times much less so. ``--base REV``
runs the same clips on that commit (a temporary git worktree) right after each run of this
checkout, and the table gives the ratios; the ATE and keyframes of both show whether the outputs
moved.

    .venv/bin/python benchmarks/slam_speed.py [--scenes I L T] [--seed 0] [--frames 900] [--base REV]
        [--out benchmarks/results/slam_speed.json]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worker(root: str, scene_name: str, seed: int, frames: int) -> dict:
    """One batch run of the checkout at ``root``; prints nothing, returns the measurements."""
    sys.path.insert(0, root)
    from operators.sim import load_scene, render_cached
    from operators.slam import backend
    from operators.slam.operator import compile_kernels
    from operators.slam.run import RunOptions, run_frames, summarise

    backend_cpu: list[float] = []
    handle = backend.Backend._handle

    @functools.wraps(handle)
    def timed(self, request):
        c0 = time.thread_time()
        try:
            return handle(self, request)
        finally:
            backend_cpu.append(time.thread_time() - c0)

    backend.Backend._handle = timed
    scene = load_scene(scene_name, seed=seed, people=4)
    clip = render_cached(scene)
    held = [f for _, f in zip(range(frames), clip.frames())]
    compile_kernels()  # numba compiles in a fresh worktree: not the frames' cost
    c0, w0 = time.process_time(), time.perf_counter()
    result = run_frames(iter(held), clip.fps, RunOptions(masks=True, synchronous=True), world=scene.world)
    process_s, wall_s = time.process_time() - c0, time.perf_counter() - w0
    s = summarise(result)
    n = s["frames"]
    frame_cpu = sum(result.slam.stats.cpu_s)  # the operator's thread per frame, the inline back end included
    tr = s.get("truth", {}).get("trajectory", {})
    return {
        "commit": _commit(Path(root)),
        "frames": n,
        "wall_s": wall_s,
        "frames_per_s": n / wall_s,
        "process_cpu_ms_per_frame": 1000 * process_s / n,
        "front_end_cpu_ms_per_frame": 1000 * (frame_cpu - sum(backend_cpu)) / n,
        "back_end_cpu_ms_per_frame": 1000 * sum(backend_cpu) / n,
        "back_end_cpu_ms_per_keyframe": 1000 * sum(backend_cpu) / max(len(backend_cpu), 1),
        "keyframes": s["keyframes"],
        "tracked": s["states"].get("tracking", 0) + s["states"].get("relocalised", 0),
        "ate_se3_m": tr.get("ate_se3_m"),
        "scale_error": tr.get("scale_error"),
        "load_avg_1min": os.getloadavg()[0],
    }


def run_in_process(root: Path, scene: str, seed: int, frames: int) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(root), scene, str(seed), str(frames)]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=root)
    if done.returncode != 0:
        raise RuntimeError(f"{root} {scene}: {done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _commit(checkout: Path) -> str:
    git = ["git", "-C", str(checkout)]
    head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
    return head + ("+changes" if dirty.stdout.strip() else "")


RATIOS = ("process_cpu_ms_per_frame", "front_end_cpu_ms_per_frame", "back_end_cpu_ms_per_frame", "frames_per_s")


def main(argv: list[str]) -> int:
    if argv and argv[0] == "--worker":
        print(json.dumps(worker(argv[1], argv[2], int(argv[3]), int(argv[4]))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["I"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=900, help="frames per run (the clips have 1800)")
    ap.add_argument("--base", help="a commit to compare with (run from a temporary git worktree)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "slam_speed.json"))
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = None
        if args.base:
            base = Path(tmp) / "base"
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(base), args.base], check=True
            )
        try:
            for scene in args.scenes:
                row = {"scene": scene, "seed": args.seed, "frames": args.frames, "current": None}
                row["current"] = run_in_process(ROOT, scene, args.seed, args.frames)
                if base is not None:
                    row["base"] = run_in_process(base, scene, args.seed, args.frames)
                    row["ratio_current_to_base"] = {k: row["current"][k] / row["base"][k] for k in RATIOS}
                rows.append(row)
                _print(row)
        finally:
            if base is not None:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=True)
    out = {"benchmark": "slam_speed", "cpus": os.cpu_count(), "runs": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


def _print(row: dict) -> None:
    print(f"\n{row['scene']} seed {row['seed']}, {row['frames']} frames, batch (back end inline)")
    print(
        f"{'':8} {'commit':>14} {'fps':>6} {'proc ms/f':>10} {'FE ms/f':>8} {'BE ms/f':>8} {'BE ms/kf':>9} "
        f"{'kfs':>4} {'ATE m':>7} {'load':>5}"
    )
    for label in ("current", "base"):
        r = row.get(label)
        if r is None:
            continue
        print(
            f"{label:8} {r['commit']:>14} {r['frames_per_s']:6.1f} {r['process_cpu_ms_per_frame']:10.1f} "
            f"{r['front_end_cpu_ms_per_frame']:8.1f} {r['back_end_cpu_ms_per_frame']:8.1f} "
            f"{r['back_end_cpu_ms_per_keyframe']:9.0f} {r['keyframes']:4d} {r['ate_se3_m'] or float('nan'):7.3f} "
            f"{r['load_avg_1min']:5.1f}"
        )
    if "ratio_current_to_base" in row:
        q = row["ratio_current_to_base"]
        print(
            f"{'ratio':8} {'':>14} {q['frames_per_s']:6.2f} {q['process_cpu_ms_per_frame']:10.2f} "
            f"{q['front_end_cpu_ms_per_frame']:8.2f} {q['back_end_cpu_ms_per_frame']:8.2f}"
        )


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
